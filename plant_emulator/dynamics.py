"""Rigid-body Delta mechanics: the paper's (11)-(12) with Tsai's mass lumping.

Reduced to the joint coordinates (``../shared/notes/model.md``)::

    (I 1 + m_t J^T J) theta_ddot = tau - G_a cos(theta) + J^T (f_p - m_t (J_dot theta_dot + g e_z))

with m_t = m_p + 3 m_b, I = (m_a/3 + m_b) a^2 + ``rotor_inertia`` (the drive's
reflected N^2 J_m; 0 here unless the caller adds it), G_a = (m_a/2 + m_b) g a.
Torques are link-side [N m], the external force f_p acts on the platform [N].
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from delta_hil.kinematics import Geometry, _vec3, solve3
from delta_hil.params import RobotParams

__all__ = ["DeltaDynamics"]


class DeltaDynamics:
    """Reduced rigid-body model of the Delta robot in (theta, theta_dot)."""

    def __init__(self, robot_params: RobotParams | None = None, rotor_inertia: float = 0.0) -> None:
        self.robot = robot_params or RobotParams()
        if not (math.isfinite(rotor_inertia) and rotor_inertia >= 0.0):
            raise ValueError(f"rotor_inertia must be >= 0 kg m^2, got {rotor_inertia}")
        self.geometry = Geometry(self.robot)
        self.m_t = self.robot.m_t
        self.inertia = self.robot.I_a + rotor_inertia
        self.G_a = self.robot.G_a
        self.g = self.robot.g

    # -- the plant's path: plain floats, p given -----------------------------
    def rhs(self, theta: Sequence[float], theta_dot: Sequence[float], p: Sequence[float],
            tau: Sequence[float], f_ext: Sequence[float] = (0.0, 0.0, 0.0)):
        """(theta_ddot, p_dot, p_ddot) as float tuples, for a pose p consistent with theta."""
        J, pd, jdw = self.geometry.velocity_terms(theta, theta_dot, p)
        mt = self.m_t
        f = (f_ext[0] - mt * jdw[0], f_ext[1] - mt * jdw[1], f_ext[2] - mt * (jdw[2] + self.g))
        rhs = tuple(
            tau[c] - self.G_a * math.cos(theta[c]) + J[0][c] * f[0] + J[1][c] * f[1] + J[2][c] * f[2]
            for c in range(3)
        )
        M = self._mass(J)
        tdd = solve3(M, rhs)
        pdd = tuple(J[r][0] * tdd[0] + J[r][1] * tdd[1] + J[r][2] * tdd[2] + jdw[r] for r in range(3))
        return tdd, pd, pdd

    def _mass(self, J):
        mt, I = self.m_t, self.inertia
        return tuple(
            tuple((I if a == b else 0.0) + mt * (J[0][a] * J[0][b] + J[1][a] * J[1][b] + J[2][a] * J[2][b]) for b in range(3))
            for a in range(3)
        )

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
