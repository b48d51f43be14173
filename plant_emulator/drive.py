"""Geared DC drive: armature electrics, gearbox, friction, gear-mesh ripple, amplifier.

Per joint, link side (theta, omega = theta_dot in rad, rad/s)::

    L di/dt = v - Ra i - K2 N omega
    tau     = eta N K1 i - tau_friction(omega) - tau_ripple(theta)
    tau_friction = (Fc + (Fs - Fc) exp(-(omega/ws)^2)) tanh(omega/we) + b omega
    tau_ripple   = A sin(cycles * theta)

The gear efficiency eta scales the motor torque in both directions (assumed;
a real gear train is less efficient when back-driven). The reflected rotor
inertia N^2 J_m belongs to the mechanics' joint inertia, see ``rotor_inertia``.
"""
from __future__ import annotations

from types import ModuleType

from delta_hil.model.params import AmplifierParams, DriveParams
from delta_hil.system.compiled import kernel as _kernel

__all__ = ["Drive", "Amplifier"]


class Drive:
    """Motor + gearbox + friction model of one joint (all joints share the parameters): the kernel's
    :class:`delta_hil.model.kernel.Motors` (``kernel`` chooses its build) and the closed forms around it."""

    def __init__(self, params: DriveParams | None = None, kernel: ModuleType | None = None) -> None:
        self.params = p = params or DriveParams()
        self.electrical_pole = -p.Ra / p.L
        self.emf_per_rad_s = p.K2 * p.N
        self.torque_per_amp = p.eta * p.N * p.K1
        self.rotor_inertia = p.N**2 * p.J_m
        self.motors = (kernel or _kernel).Motors(self.torque_per_amp, self.emf_per_rad_s, p.L, p.coulomb, p.stribeck_peak,
                                                 p.stribeck_velocity, p.smoothing_velocity, p.viscous,
                                                 p.ripple_amplitude, p.ripple_cycles_per_rev)

    def current_forcing(self, v: float, omega: float) -> float:
        """Non-stiff part of di/dt, (v - K2 N omega)/L [A/s]; the stiff part is electrical_pole * i."""
        return self.motors.current_forcing(v, omega)

    def friction(self, omega: float) -> float:
        """Coulomb + Stribeck + viscous friction torque opposing omega [N m]."""
        return self.motors.friction(omega)

    def torques(self, i, theta, omega) -> tuple[float, float, float]:
        """Link-side torques delivered to the mechanics by the three joints [N m]: eta N K1 i minus friction and the
        gear-mesh ripple A sin(cycles theta)."""
        m = self.motors
        return m.torque(i[0], theta[0], omega[0]), m.torque(i[1], theta[1], omega[1]), m.torque(i[2], theta[2], omega[2])

    # closed forms used for checks and for feed-forward
    def holding_voltage(self, tau: float) -> float:
        """Steady armature voltage that holds link torque tau at standstill [V]."""
        return tau * self.params.Ra / self.torque_per_amp

    def no_load_speed(self, v: float) -> float:
        """Steady link speed at voltage v with only viscous friction as load [rad/s]."""
        p = self.params
        return self.torque_per_amp * v / (p.Ra * p.viscous + self.torque_per_amp * self.emf_per_rad_s)


class Amplifier:
    """Voltage amplifier with symmetric output rails (the rails clip, as the real one does)."""

    def __init__(self, params: AmplifierParams | None = None) -> None:
        self.params = params or AmplifierParams()

    def __call__(self, v_in: float) -> float:
        """Armature voltage [V] for DAC output v_in [V]."""
        rail = self.params.rail_v
        v = self.params.gain * v_in
        return rail if v > rail else -rail if v < -rail else v
