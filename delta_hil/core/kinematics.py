"""Delta kinematics: closed-form IK, sphere-intersection FK, Jacobian and J_dot theta_dot.

Conventions (``../shared/notes/model.md``): world frame z up, origin at the base
centre; arm i at azimuth phi_i with u_i = (cos phi_i, sin phi_i, 0); theta_i from
the horizontal, positive upward. Lengths in m, angles in rad.

The :class:`Geometry` methods work on plain float tuples (this is the 1 ms path
of the plant); the module functions take and return numpy arrays.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from functools import lru_cache

import numpy as np

from .params import RobotParams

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
]

Vec3 = tuple[float, float, float]


class UnreachablePoseError(ValueError):
    """The pose (IK) or the joint angles (FK) have no assembly of the robot."""


def solve3(m: Sequence[Sequence[float]], rhs: Vector) -> Vec3:
    """Solve the 3x3 system m x = rhs by Cramer's rule (plain floats, no allocation of arrays)."""
    (a, b, c), (d, e, f), (g, h, i) = m
    A = e * i - f * h
    B = f * g - d * i
    C = d * h - e * g
    det = a * A + b * B + c * C
    if det == 0.0 or not math.isfinite(det):
        raise UnreachablePoseError("singular configuration (the 3x3 system has no unique solution)")
    x, y, z = rhs
    return (
        (x * A + y * (c * h - b * i) + z * (b * f - c * e)) / det,
        (x * B + y * (a * i - c * g) + z * (c * d - a * f)) / det,
        (x * C + y * (b * g - a * h) + z * (a * e - b * d)) / det,
    )


class Geometry:
    """Precomputed geometry of one robot; scalar-tuple kinematics."""

    def __init__(self, robot: RobotParams | None = None) -> None:
        self.robot = robot or RobotParams()
        rp = self.robot
        self.a, self.b, self.r, self.h = rp.a, rp.b, rp.r, rp.h
        self.cphi = tuple(math.cos(v) for v in rp.phi)
        self.sphi = tuple(math.sin(v) for v in rp.phi)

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
        a, b, rh = self.a, self.b, self.r - self.h
        S = []
        for i in range(3):
            c, s = math.cos(theta[i]), math.sin(theta[i])
            k = rh + a * c
            S.append((k * self.cphi[i], k * self.sphi[i], a * s))
        (x1, y1, z1), (x2, y2, z2), (x3, y3, z3) = S
        n2 = (x2 - x1, y2 - y1, z2 - z1)
        n3 = (x3 - x1, y3 - y1, z3 - z1)
        q1 = x1 * x1 + y1 * y1 + z1 * z1
        c2 = 0.5 * (x2 * x2 + y2 * y2 + z2 * z2 - q1)
        c3 = 0.5 * (x3 * x3 + y3 * y3 + z3 * z3 - q1)
        d = _cross(n2, n3)
        dd = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
        if dd < 1e-18:
            raise UnreachablePoseError(f"joint angles {tuple(round(math.degrees(t), 3) for t in theta)} deg: sphere centres are collinear")
        u = _cross(n3, d)
        v = _cross(d, n2)
        p0 = tuple((c2 * u[j] + c3 * v[j]) / dd for j in range(3))
        w = (p0[0] - x1, p0[1] - y1, p0[2] - z1)
        bq = d[0] * w[0] + d[1] * w[1] + d[2] * w[2]
        cq = w[0] * w[0] + w[1] * w[1] + w[2] * w[2] - b * b
        disc = bq * bq - dd * cq
        if disc < 0.0:
            raise UnreachablePoseError(f"joint angles {tuple(round(math.degrees(t), 3) for t in theta)} deg have no assembly")
        sq = math.sqrt(disc)
        t1, t2 = (-bq - sq) / dd, (-bq + sq) / dd
        t = t1 if p0[2] + t1 * d[2] <= p0[2] + t2 * d[2] else t2
        return (p0[0] + t * d[0], p0[1] + t * d[1], p0[2] + t * d[2])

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
    def arm_vectors(self, theta: Vector, p: Vector):
        """Lower-arm vectors s_i, elbow tangents B_i' and curvatures B_i'' (rows, m)."""
        a, hr = self.a, self.h - self.r
        px, py, pz = p
        s_rows, bp_rows, bpp_rows = [], [], []
        for i in range(3):
            c, s = math.cos(theta[i]), math.sin(theta[i])
            ux, uy = self.cphi[i], self.sphi[i]
            k = hr - a * c
            s_rows.append((px + k * ux, py + k * uy, pz - a * s))
            bp_rows.append((-a * s * ux, -a * s * uy, a * c))
            bpp_rows.append((-a * c * ux, -a * c * uy, -a * s))
        return s_rows, bp_rows, bpp_rows

    def velocity_terms(self, theta: Vector, theta_dot: Vector, p: Vector):
        """J (rows), p_dot and J_dot theta_dot for the pose (theta, p).

        J = J_x^-1 J_theta with J_x = [s_i^T], J_theta = diag(s_i . B_i'),
        J_dot theta_dot = J_x^-1 [s_i . B_i'' theta_dot_i^2 - |s_i_dot|^2].
        Unrolled over the three arms: this runs four times per plant sample.
        """
        (s0, s1, s2), (b0, b1, b2), (c0, c1, c2) = self.arm_vectors(theta, p)
        w0, w1, w2 = theta_dot
        j0 = s0[0] * b0[0] + s0[1] * b0[1] + s0[2] * b0[2]
        j1 = s1[0] * b1[0] + s1[1] * b1[1] + s1[2] * b1[2]
        j2 = s2[0] * b2[0] + s2[1] * b2[1] + s2[2] * b2[2]
        (i00, i01, i02), (i10, i11, i12), (i20, i21, i22) = _inverse3((s0, s1, s2))
        J = ((i00 * j0, i01 * j1, i02 * j2), (i10 * j0, i11 * j1, i12 * j2), (i20 * j0, i21 * j1, i22 * j2))
        u0, u1, u2 = j0 * w0, j1 * w1, j2 * w2
        px = i00 * u0 + i01 * u1 + i02 * u2
        py = i10 * u0 + i11 * u1 + i12 * u2
        pz = i20 * u0 + i21 * u1 + i22 * u2
        dx, dy, dz = px - b0[0] * w0, py - b0[1] * w0, pz - b0[2] * w0
        q0 = (s0[0] * c0[0] + s0[1] * c0[1] + s0[2] * c0[2]) * w0 * w0 - (dx * dx + dy * dy + dz * dz)
        dx, dy, dz = px - b1[0] * w1, py - b1[1] * w1, pz - b1[2] * w1
        q1 = (s1[0] * c1[0] + s1[1] * c1[1] + s1[2] * c1[2]) * w1 * w1 - (dx * dx + dy * dy + dz * dz)
        dx, dy, dz = px - b2[0] * w2, py - b2[1] * w2, pz - b2[2] * w2
        q2 = (s2[0] * c2[0] + s2[1] * c2[1] + s2[2] * c2[2]) * w2 * w2 - (dx * dx + dy * dy + dz * dz)
        jdw = (i00 * q0 + i01 * q1 + i02 * q2, i10 * q0 + i11 * q1 + i12 * q2, i20 * q0 + i21 * q1 + i22 * q2)
        return J, (px, py, pz), jdw


def _cross(u: Sequence[float], v: Sequence[float]) -> Vec3:
    return (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])


def _inverse3(m):
    (a, b, c), (d, e, f), (g, h, i) = m
    A, B, C = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * A + b * B + c * C
    if abs(det) < 1e-15:
        raise UnreachablePoseError("singular configuration: the lower arms cannot carry the platform (J_x singular)")
    return (
        (A / det, (c * h - b * i) / det, (b * f - c * e) / det),
        (B / det, (a * i - c * g) / det, (c * d - a * f) / det),
        (C / det, (b * g - a * h) / det, (a * e - b * d) / det),
    )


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
