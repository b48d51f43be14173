"""What both nodes share: parameters, kinematics, dynamics, DAQ model, protocol, buses, tick clock,
node runtime, telemetry schema and fault injection. Imports nothing from the nodes or the application."""
