"""The protocol and the buses: the DBC and the codec generated from cantools' database, the bus choice, the
``udp_loopback`` interface and the emulated CAN bus (:mod:`delta_hil.bus.emulated`). Imports nothing of
:mod:`delta_hil.model` or :mod:`delta_hil.runtime`."""
