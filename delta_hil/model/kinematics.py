"""Delta kinematics: closed-form IK, sphere-intersection FK, Jacobian and J_dot theta_dot.

Conventions (docs/model.md, "Frames and geometry"): world frame z up, origin at the base
centre; arm i at azimuth phi_i with u_i = (cos phi_i, sin phi_i, 0); theta_i from
the horizontal, positive upward. Lengths in m, angles in rad.

The :class:`Geometry` methods work on plain float tuples (this is the 1 ms path
of the plant); the module functions take and return numpy arrays.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from functools import lru_cache
from types import ModuleType

import numpy as np

from delta_hil.errors import InputError
from delta_hil.model.params import RobotParams
from delta_hil.system.compiled import kernel as _kernel

#: a 3-vector: a tuple, a list or a numpy array
Vector = Sequence[float] | np.ndarray

__all__ = [
    "UnreachablePoseError",
    "Geometry",
    "inverse_kinematics",
    "forward_kinematics",
    "jacobian",
    "jacobian_dot_theta_dot",
    "solve3",
    "unreachable",
]

Vec3 = tuple[float, float, float]


class UnreachablePoseError(InputError):
    """The pose (IK) or the joint angles (FK) have no assembly of the robot."""


def solve3(m: Sequence[Sequence[float]], rhs: Vector) -> Vec3:
    """Solve the 3x3 system m x = rhs by Cramer's rule (plain floats, no allocation of arrays)."""
    (a, b, c), (d, e, f), (g, h, i) = m
    st, x, y, z = _kernel.solve3(a, b, c, d, e, f, g, h, i, rhs[0], rhs[1], rhs[2])
    if st:
        raise UnreachablePoseError(_STATUS_TEXT[st])
    return x, y, z


_STATUS_TEXT = {
    _kernel.STATUS["singular"]: "singular configuration: the lower arms cannot carry the platform (J_x singular)",
    _kernel.STATUS["not_solvable"]: "singular configuration (the 3x3 system has no unique solution)",
    _kernel.STATUS["collinear"]: "sphere centres are collinear",
    _kernel.STATUS["no_assembly"]: "have no assembly",
}


def unreachable(status: int, theta: Vector) -> UnreachablePoseError:
    """The error for a kernel status that says the joint angles theta [rad] have no assembly."""
    text = _STATUS_TEXT[status]
    deg = tuple(round(math.degrees(t), 3) for t in theta)
    if status == _kernel.STATUS["collinear"]:
        return UnreachablePoseError(f"joint angles {deg} deg: {text}")
    if status == _kernel.STATUS["no_assembly"]:
        return UnreachablePoseError(f"joint angles {deg} deg {text}")
    return UnreachablePoseError(text)


class Geometry:
    """Precomputed geometry of one robot; scalar-tuple kinematics (FK and the velocity terms are the kernel's,
    :class:`delta_hil.model.kernel.Arms`; ``kernel`` chooses its build, default :data:`delta_hil.system.compiled.kernel`)."""

    def __init__(self, robot: RobotParams | None = None, kernel: ModuleType | None = None) -> None:
        self.robot = robot or RobotParams()
        rp = self.robot
        self.a, self.b, self.r, self.h = rp.a, rp.b, rp.r, rp.h
        self.cphi = tuple(math.cos(v) for v in rp.phi)
        self.sphi = tuple(math.sin(v) for v in rp.phi)
        self.arms = (kernel or _kernel).Arms(rp.a, rp.b, rp.r, rp.h, self.cphi, self.sphi)

    # -- positions -----------------------------------------------------------
    def ik(self, p: Vector) -> Vec3:
        """Joint angles [rad] of the elbow-out branch for platform centre p [m]."""
        px, py, pz = (float(v) for v in p)
        a, b = self.a, self.b
        out = []
        for i in range(3):
            cx = px * self.cphi[i] + py * self.sphi[i] + self.h - self.r
            cy = -px * self.sphi[i] + py * self.cphi[i]
            rho = math.hypot(cx, pz)
            k = (cx * cx + cy * cy + pz * pz + a * a - b * b) / (2.0 * a)
            if not (rho > 0.0 and abs(k) <= rho):
                raise UnreachablePoseError(f"pose ({px:.4f}, {py:.4f}, {pz:.4f}) m is outside the workspace (arm {i + 1})")
            out.append(math.atan2(pz, cx) + math.acos(k / rho))
        return tuple(out)  # type: ignore[return-value]

    def fk(self, theta: Vector) -> Vec3:
        """Platform centre [m], the lower-z intersection of the three spheres."""
        st, x, y, z = self.arms.fk(theta[0], theta[1], theta[2])
        if st:
            raise unreachable(st, theta)
        return x, y, z

    # -- many poses at once (a reference table) ---------------------------------
    def ik_many(self, p: np.ndarray) -> np.ndarray:
        """:meth:`ik` of n poses at once: p (n, 3) [m] -> theta (n, 3) [rad]."""
        p = np.asarray(p, dtype=float)
        px, py, pz = p[:, 0], p[:, 1], p[:, 2]
        a, b = self.a, self.b
        out = np.empty_like(p)
        for i in range(3):
            cx = px * self.cphi[i] + py * self.sphi[i] + self.h - self.r
            cy = -px * self.sphi[i] + py * self.cphi[i]
            rho = np.hypot(cx, pz)
            k = (cx * cx + cy * cy + pz * pz + a * a - b * b) / (2.0 * a)
            bad = ~((rho > 0.0) & (np.abs(k) <= rho))
            if bad.any():
                j = int(np.argmax(bad))
                raise UnreachablePoseError(f"pose ({px[j]:.4f}, {py[j]:.4f}, {pz[j]:.4f}) m is outside the workspace (arm {i + 1})")
            out[:, i] = np.arctan2(pz, cx) + np.arccos(k / rho)
        return out

    def _arms_many(self, theta: np.ndarray, p: np.ndarray):
        """The lower arms s_i, elbow tangents B_i' and curvatures B_i'' of n poses (n, 3, 3 each), J_x^-1 and J."""
        a, hr = self.a, self.h - self.r
        c, s = np.cos(theta), np.sin(theta)  # (n, 3)
        u = np.array([self.cphi, self.sphi, (0.0, 0.0, 0.0)]).T  # (3 arms, xyz)
        ez = np.array([0.0, 0.0, 1.0])
        S = p[:, None, :] + (hr - a * c)[:, :, None] * u[None] - (a * s)[:, :, None] * ez
        Bp = -(a * s)[:, :, None] * u[None] + (a * c)[:, :, None] * ez
        Bpp = -(a * c)[:, :, None] * u[None] - (a * s)[:, :, None] * ez
        Sinv = np.linalg.inv(S)
        J = Sinv * np.einsum("nij,nij->ni", S, Bp)[:, None, :]  # J_x^-1 J_theta
        return S, Bp, Bpp, Sinv, J

    @staticmethod
    def _jdw_many(arms, theta_dot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """p_dot and J_dot theta_dot (n, 3) of the poses ``arms`` (:meth:`_arms_many`) at the joint rates theta_dot."""
        S, Bp, Bpp, Sinv, J = arms
        pd = np.einsum("nij,nj->ni", J, theta_dot)
        sd = pd[:, None, :] - Bp * theta_dot[:, :, None]  # s_i_dot
        q = np.einsum("nij,nij->ni", S, Bpp) * theta_dot**2 - np.einsum("nij,nij->ni", sd, sd)
        return pd, np.einsum("nij,nj->ni", Sinv, q)

    def velocity_terms_many(self, theta: np.ndarray, theta_dot: np.ndarray, p: np.ndarray):
        """:meth:`velocity_terms` of n poses at once ((n, 3) each): J (n, 3, 3), p_dot and J_dot theta_dot (n, 3)."""
        arms = self._arms_many(theta, p)
        return (arms[4], *self._jdw_many(arms, theta_dot))

    def joint_rates_many(self, theta: np.ndarray, p: np.ndarray, p_dot: np.ndarray,
                         p_ddot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """theta_dot = J^-1 p_dot and theta_ddot = J^-1 (p_ddot - J_dot theta_dot) for n poses at once ((n, 3) each),
        the formulation of :meth:`velocity_terms` on arrays."""
        arms = self._arms_many(theta, p)
        J = arms[4]
        th_d = np.linalg.solve(J, p_dot[:, :, None])[:, :, 0]
        _, jdw = self._jdw_many(arms, th_d)
        th_dd = np.linalg.solve(J, (p_ddot - jdw)[:, :, None])[:, :, 0]
        return th_d, th_dd

    # -- velocities ----------------------------------------------------------
    def velocity_terms(self, theta: Vector, theta_dot: Vector, p: Vector):
        """J (rows), p_dot and J_dot theta_dot for the pose (theta, p).

        J = J_x^-1 J_theta with J_x = [s_i^T], J_theta = diag(s_i . B_i'),
        J_dot theta_dot = J_x^-1 [s_i . B_i'' theta_dot_i^2 - |s_i_dot|^2].
        """
        r = self.arms.velocity_terms(theta[0], theta[1], theta[2], theta_dot[0], theta_dot[1], theta_dot[2], p[0], p[1], p[2])
        if r[0]:
            raise unreachable(r[0], theta)
        return ((r[1], r[2], r[3]), (r[4], r[5], r[6]), (r[7], r[8], r[9])), (r[10], r[11], r[12]), (r[13], r[14], r[15])


@lru_cache(maxsize=16)
def _geometry(robot: RobotParams) -> Geometry:
    return Geometry(robot)


def _geo(robot: RobotParams | None) -> Geometry:
    return _geometry(robot or RobotParams())


def _vec3(x, name: str) -> tuple[float, float, float]:
    arr = np.asarray(x, dtype=float)
    if arr.shape != (3,):
        raise ValueError(f"{name} must have 3 components, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    return tuple(float(v) for v in arr)  # type: ignore[return-value]


def inverse_kinematics(p, robot: RobotParams | None = None) -> np.ndarray:
    """Joint angles theta [rad] (elbow-out) for platform centre p [m]."""
    return np.array(_geo(robot).ik(_vec3(p, "p")))


def forward_kinematics(theta, robot: RobotParams | None = None) -> np.ndarray:
    """Platform centre p [m] (lower-z assembly) for joint angles theta [rad]."""
    return np.array(_geo(robot).fk(_vec3(theta, "theta")))


def jacobian(theta, robot: RobotParams | None = None) -> np.ndarray:
    """J(theta) with p_dot = J theta_dot [m/rad]."""
    g = _geo(robot)
    th = _vec3(theta, "theta")
    J, _, _ = g.velocity_terms(th, (0.0, 0.0, 0.0), g.fk(th))
    return np.array(J)


def jacobian_dot_theta_dot(theta, theta_dot, robot: RobotParams | None = None) -> np.ndarray:
    """J_dot theta_dot [m/s^2], so that p_ddot = J theta_ddot + J_dot theta_dot."""
    g = _geo(robot)
    th = _vec3(theta, "theta")
    _, _, jdw = g.velocity_terms(th, _vec3(theta_dot, "theta_dot"), g.fk(th))
    return np.array(jdw)
