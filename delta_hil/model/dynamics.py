"""Rigid-body Delta mechanics: the paper's (11)-(12) with Tsai's mass lumping.

Shared by the plant (which integrates it) and the controller (whose nominal
model, for the effective b0 and the PD baseline's gravity feed-forward, is the
same rigid-body model); ``plant_emulator.dynamics`` re-exports it.

Reduced to the joint coordinates (docs/model.md, "Rigid-body dynamics")::

    (I 1 + m_t J^T J) theta_ddot = tau - G_a cos(theta) + J^T (f_p - m_t (J_dot theta_dot + g e_z))

with m_t = m_p + 3 m_b, I = (m_a/3 + m_b) a^2 + ``rotor_inertia`` (the drive's
reflected N^2 J_m; 0 here unless the caller adds it), G_a = (m_a/2 + m_b) g a.
Torques are link-side [N m], the external force f_p acts on the platform [N].
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from types import ModuleType

import numpy as np

from delta_hil.model.kinematics import Geometry, _vec3, unreachable
from delta_hil.model.params import DriveParams, RobotParams
from delta_hil.system.compiled import kernel as _kernel

__all__ = ["DeltaDynamics", "friction_torque"]


def friction_torque(p: DriveParams, omega, xp=math):
    """Coulomb + Stribeck + viscous friction torque opposing the link speed omega [N m]: the plant's model
    (:meth:`delta_hil.model.kernel.Motors.friction`, a test holds the two equal) on arrays, ``xp=numpy``, for a
    controller's feed-forward along a reference."""
    x = omega / p.stribeck_velocity
    return (p.coulomb + (p.stribeck_peak - p.coulomb) * xp.exp(-x * x)) * xp.tanh(omega / p.smoothing_velocity) \
        + p.viscous * omega


class DeltaDynamics:
    """Reduced rigid-body model of the Delta robot in (theta, theta_dot): :class:`delta_hil.model.kernel.Body`
    (``kernel`` chooses its build) with tuple arguments and exceptions."""

    def __init__(self, robot_params: RobotParams | None = None, rotor_inertia: float = 0.0,
                 kernel: ModuleType | None = None) -> None:
        self.robot = robot_params or RobotParams()
        if not (math.isfinite(rotor_inertia) and rotor_inertia >= 0.0):
            raise ValueError(f"rotor_inertia must be >= 0 kg m^2, got {rotor_inertia}")
        self.geometry = Geometry(self.robot, kernel)
        self.m_t = self.robot.m_t
        self.inertia = self.robot.I_a + rotor_inertia
        self.G_a = self.robot.G_a
        self.g = self.robot.g
        self.body = (kernel or _kernel).Body(self.geometry.arms, self.m_t, self.inertia, self.G_a, self.g)

    # -- the plant's path: plain floats, p given -----------------------------
    def rhs(self, theta: Sequence[float], theta_dot: Sequence[float], p: Sequence[float],
            tau: Sequence[float], f_ext: Sequence[float] = (0.0, 0.0, 0.0)):
        """(theta_ddot, p_dot, p_ddot) as float tuples, for a pose p consistent with theta."""
        r = self.body.rhs(theta[0], theta[1], theta[2], theta_dot[0], theta_dot[1], theta_dot[2], p[0], p[1], p[2],
                          tau[0], tau[1], tau[2], f_ext[0], f_ext[1], f_ext[2])
        if r[0]:
            raise unreachable(r[0], theta)
        return (r[1], r[2], r[3]), (r[4], r[5], r[6]), (r[7], r[8], r[9])

    def bias(self, theta: Sequence[float], theta_dot: Sequence[float], p: Sequence[float]):
        """(M, tau_bias) at (theta, theta_dot) with p consistent with theta: the mass matrix [kg m^2] and the motor
        torques that cancel gravity and the velocity terms [N m], so that M theta_ddot = tau - tau_bias."""
        J, _, jdw = self.geometry.velocity_terms(theta, theta_dot, p)
        (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = J
        q = self.body.torques(theta[0], theta[1], theta[2], a0, a1, a2, b0, b1, b2, c0, c1, c2, jdw[0], jdw[1], jdw[2],
                              0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        return self._mass(J), (-q[0], -q[1], -q[2])

    def bias_many(self, theta: np.ndarray, theta_dot: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`bias` of n states at once ((n, 3) each): M (n, 3, 3) [kg m^2] and tau_bias (n, 3) [N m]."""
        J, _, jdw = self.geometry.velocity_terms_many(theta, theta_dot, p)
        M = self.inertia * np.eye(3) + self.m_t * np.einsum("nki,nkj->nij", J, J)
        f = jdw + np.array([0.0, 0.0, self.g])  # -(platform force) / m_t
        return M, self.G_a * np.cos(theta) + self.m_t * np.einsum("nki,nk->ni", J, f)

    def _mass(self, J):
        """I 1 + m_t J^T J (rows)."""
        (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = J
        m00, m11, m22, m01, m02, m12 = self.body.mass(a0, a1, a2, b0, b1, b2, c0, c1, c2)
        return (m00, m01, m02), (m01, m11, m12), (m02, m12, m22)

    # -- public, numpy -------------------------------------------------------
    def accelerations(self, theta, theta_dot, tau, f_ext=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
        """Joint accelerations [rad/s^2] and platform acceleration [m/s^2]."""
        th = _vec3(theta, "theta")
        p = self.geometry.fk(th)
        tdd, _, pdd = self.rhs(th, _vec3(theta_dot, "theta_dot"), p, _vec3(tau, "tau"), _vec3(f_ext, "f_ext"))
        return np.array(tdd), np.array(pdd)

    def mass_matrix(self, theta) -> np.ndarray:
        """Joint-space inertia I 1 + m_t J^T J [kg m^2]."""
        th = _vec3(theta, "theta")
        J, _, _ = self.geometry.velocity_terms(th, (0.0, 0.0, 0.0), self.geometry.fk(th))
        return np.array(self._mass(J))

    def gravity_torque(self, theta) -> np.ndarray:
        """Link torques that hold the robot still at theta [N m]."""
        th = _vec3(theta, "theta")
        J, _, _ = self.geometry.velocity_terms(th, (0.0, 0.0, 0.0), self.geometry.fk(th))
        mtg = self.m_t * self.g
        return np.array([self.G_a * math.cos(th[c]) + mtg * J[2][c] for c in range(3)])

    def energy(self, theta, theta_dot) -> float:
        """Kinetic plus potential energy of the lumped masses [J] (zero at theta = 0, z = 0)."""
        th, w = _vec3(theta, "theta"), _vec3(theta_dot, "theta_dot")
        p = self.geometry.fk(th)
        J, pd, _ = self.geometry.velocity_terms(th, w, p)
        kin = 0.5 * self.inertia * sum(v * v for v in w) + 0.5 * self.m_t * sum(v * v for v in pd)
        pot = self.G_a * sum(math.sin(t) for t in th) + self.m_t * self.g * p[2]
        return kin + pot
