"""The numeric kernel: Delta arms, rigid body, geared drives and the rig's sample, on plain floats.

One module, kept whole on purpose: its compiled functions and classes call one another
as C, which across modules would take a ``.pxd`` and a cimport for each, and a module is
the unit Cython compiles and the tests compare with its interpreted source.

Written in Cython's pure Python mode. ``pip install`` compiles this file into an
extension module (C doubles, no interpreter inside a sample); the very same file
runs as ordinary Python where the compiled module is missing, for debugging, and
as the tests' reference. :mod:`delta_hil.system.compiled` says which one runs.
There is one copy of each model: :class:`~delta_hil.model.kinematics.Geometry`,
:class:`~delta_hil.model.dynamics.DeltaDynamics`, ``plant_emulator.drive.Drive``
and ``plant_emulator.plant.Plant`` call into this module.

Compiled and interpreted give the same floats: the same operations in the same
order, the C library's exp, sin, cos, tanh and sqrt (the functions CPython's
``math`` calls), no contraction into fused multiply-adds (built with
``-ffp-contract=off``), Python's rounding (to nearest, ties to even) written
out, and Python's modulo (Cython's ``cdivision`` stays off).

Units are SI throughout: m, rad, s, A, V, N m. A status code, not an exception,
says why a computation has no answer (the callers raise with the words).
"""
from __future__ import annotations

import array

import cython

if cython.compiled:
    from cython.cimports.libc.math import cos, exp, floor, sin, sqrt, tanh
else:
    from math import cos, exp, floor, sin, sqrt, tanh

#: True in the extension module, False where this source is interpreted
COMPILED: bool = cython.compiled

# status codes (0: fine); C constants in the compiled module, :data:`STATUS` names them for Python
OK = cython.declare(cython.int, 0)
SINGULAR = cython.declare(cython.int, 1)  # J_x singular: the lower arms cannot carry the platform
COLLINEAR = cython.declare(cython.int, 2)  # FK: the sphere centres are collinear
NO_ASSEMBLY = cython.declare(cython.int, 3)  # FK: the three spheres have no common point
NOT_SOLVABLE = cython.declare(cython.int, 4)  # a 3x3 system with a zero or non-finite determinant
NON_FINITE = cython.declare(cython.int, 5)  # the rig's state is not finite
DRIFT = cython.declare(cython.int, 6)  # the constraint drift of a sample exceeds the limit

#: the status codes by name
STATUS: dict[str, int] = {"ok": OK, "singular": SINGULAR, "collinear": COLLINEAR, "no_assembly": NO_ASSEMBLY,
                          "not_solvable": NOT_SOLVABLE, "non_finite": NON_FINITE, "drift": DRIFT}

Vec3 = cython.typedef(tuple[cython.double, cython.double, cython.double])
Solved = cython.typedef(tuple[cython.int, cython.double, cython.double, cython.double])  # status, and a 3-vector
Mass = cython.typedef(tuple[cython.double, cython.double, cython.double, cython.double, cython.double, cython.double])
# status, theta'', the current's forcing and p' (the plant's stage), or theta'', p', p'' (rhs)
Stage = cython.typedef(tuple[cython.int, cython.double, cython.double, cython.double, cython.double, cython.double,
                             cython.double, cython.double, cython.double, cython.double])
# one arm: lower-arm vector s (3), elbow tangent B' (3), s . B', s . B''
ArmTerms = cython.typedef(tuple[cython.double, cython.double, cython.double, cython.double, cython.double, cython.double,
                                cython.double, cython.double])
# status, J (rows), p_dot, J_dot theta_dot
VelocityTerms = cython.typedef(tuple[cython.int, cython.double, cython.double, cython.double, cython.double, cython.double,
                                     cython.double, cython.double, cython.double, cython.double, cython.double, cython.double,
                                     cython.double, cython.double, cython.double, cython.double])


@cython.cfunc
@cython.inline
def _finite(x: cython.double) -> cython.bint:
    return x - x == 0.0  # NaN and +-inf give NaN


@cython.cfunc
@cython.inline
def _round(x: cython.double) -> cython.longlong:
    """Python's round(x): to nearest, ties to even (|x| < 2^52)."""
    r: cython.double = floor(x)
    d: cython.double = x - r
    if d > 0.5 or (d == 0.5 and r - 2.0 * floor(0.5 * r) != 0.0):
        r += 1.0
    return int(r)


@cython.ccall
def solve3(a: cython.double, b: cython.double, c: cython.double, d: cython.double, e: cython.double, f: cython.double,
           g: cython.double, h: cython.double, i: cython.double,
           x: cython.double, y: cython.double, z: cython.double) -> Solved:
    """(status, solution) of [[a, b, c], [d, e, f], [g, h, i]] u = (x, y, z) by Cramer's rule."""
    A: cython.double = e * i - f * h
    B: cython.double = f * g - d * i
    C: cython.double = d * h - e * g
    det: cython.double = a * A + b * B + c * C
    if det == 0.0 or not _finite(det):
        return NOT_SOLVABLE, 0.0, 0.0, 0.0
    return (OK, (x * A + y * (c * h - b * i) + z * (b * f - c * e)) / det,
            (x * B + y * (a * i - c * g) + z * (c * d - a * f)) / det,
            (x * C + y * (b * g - a * h) + z * (a * e - b * d)) / det)


@cython.cclass
class Arms:
    """The Delta geometry: upper arm a, lower arm b [m], base minus platform radius r - h [m], arm azimuths."""

    a = cython.declare(cython.double, visibility="readonly")
    b = cython.declare(cython.double, visibility="readonly")
    rh = cython.declare(cython.double, visibility="readonly")
    c0: cython.double
    c1: cython.double
    c2: cython.double
    s0: cython.double
    s1: cython.double
    s2: cython.double

    def __init__(self, a: cython.double, b: cython.double, r: cython.double, h: cython.double,
                 cphi: tuple[float, float, float], sphi: tuple[float, float, float]) -> None:
        self.a, self.b, self.rh = a, b, r - h
        self.c0, self.c1, self.c2 = cphi
        self.s0, self.s1, self.s2 = sphi

    @cython.ccall
    def fk(self, t0: cython.double, t1: cython.double, t2: cython.double) -> Solved:
        """(status, platform centre [m]): the lower-z intersection of the three spheres of radius b around the
        elbows moved in by the platform radius."""
        a: cython.double = self.a
        k: cython.double = self.rh + a * cos(t0)
        x1: cython.double = k * self.c0
        y1: cython.double = k * self.s0
        z1: cython.double = a * sin(t0)
        k = self.rh + a * cos(t1)
        x2: cython.double = k * self.c1
        y2: cython.double = k * self.s1
        z2: cython.double = a * sin(t1)
        k = self.rh + a * cos(t2)
        x3: cython.double = k * self.c2
        y3: cython.double = k * self.s2
        z3: cython.double = a * sin(t2)
        n2x: cython.double = x2 - x1
        n2y: cython.double = y2 - y1
        n2z: cython.double = z2 - z1
        n3x: cython.double = x3 - x1
        n3y: cython.double = y3 - y1
        n3z: cython.double = z3 - z1
        q1: cython.double = x1 * x1 + y1 * y1 + z1 * z1
        c2: cython.double = 0.5 * (x2 * x2 + y2 * y2 + z2 * z2 - q1)
        c3: cython.double = 0.5 * (x3 * x3 + y3 * y3 + z3 * z3 - q1)
        dx: cython.double = n2y * n3z - n2z * n3y  # d = n2 x n3
        dy: cython.double = n2z * n3x - n2x * n3z
        dz: cython.double = n2x * n3y - n2y * n3x
        dd: cython.double = dx * dx + dy * dy + dz * dz
        if dd < 1e-18:
            return COLLINEAR, 0.0, 0.0, 0.0
        ux: cython.double = n3y * dz - n3z * dy  # u = n3 x d
        uy: cython.double = n3z * dx - n3x * dz
        uz: cython.double = n3x * dy - n3y * dx
        vx: cython.double = dy * n2z - dz * n2y  # v = d x n2
        vy: cython.double = dz * n2x - dx * n2z
        vz: cython.double = dx * n2y - dy * n2x
        p0x: cython.double = (c2 * ux + c3 * vx) / dd
        p0y: cython.double = (c2 * uy + c3 * vy) / dd
        p0z: cython.double = (c2 * uz + c3 * vz) / dd
        wx: cython.double = p0x - x1
        wy: cython.double = p0y - y1
        wz: cython.double = p0z - z1
        bq: cython.double = dx * wx + dy * wy + dz * wz
        cq: cython.double = wx * wx + wy * wy + wz * wz - self.b * self.b
        disc: cython.double = bq * bq - dd * cq
        if disc < 0.0:
            return NO_ASSEMBLY, 0.0, 0.0, 0.0
        sq: cython.double = sqrt(disc)
        ta: cython.double = (-bq - sq) / dd
        tb: cython.double = (-bq + sq) / dd
        t: cython.double = ta if p0z + ta * dz <= p0z + tb * dz else tb
        return OK, p0x + t * dx, p0y + t * dy, p0z + t * dz

    @cython.cfunc
    @cython.inline
    def _arm(self, t: cython.double, cu: cython.double, su: cython.double, px: cython.double, py: cython.double,
             pz: cython.double) -> ArmTerms:
        """One arm at angle t and azimuth (cu, su) = (cos, sin) phi: its lower-arm vector s, elbow tangent B', s . B'
        and s . B'' (the curvature)."""
        a: cython.double = self.a
        c: cython.double = cos(t)
        s: cython.double = sin(t)
        k: cython.double = -self.rh - a * c
        sx: cython.double = px + k * cu
        sy: cython.double = py + k * su
        sz: cython.double = pz - a * s
        bx: cython.double = -a * s * cu
        by: cython.double = -a * s * su
        bz: cython.double = a * c
        return (sx, sy, sz, bx, by, bz, sx * bx + sy * by + sz * bz,
                sx * (-a * c * cu) + sy * (-a * c * su) + sz * (-a * s))

    @cython.ccall
    def velocity_terms(self, t0: cython.double, t1: cython.double, t2: cython.double,
                       w0: cython.double, w1: cython.double, w2: cython.double,
                       px: cython.double, py: cython.double, pz: cython.double) -> VelocityTerms:
        """(status, J row by row, p_dot, J_dot theta_dot) at the pose (theta, p) and joint rates w.

        J = J_x^-1 J_theta with J_x = [s_i^T] (lower-arm vectors s_i), J_theta = diag(s_i . B_i'),
        J_dot theta_dot = J_x^-1 [s_i . B_i'' w_i^2 - |s_i_dot|^2], s_i_dot = p_dot - B_i' w_i."""
        r0: ArmTerms = self._arm(t0, self.c0, self.s0, px, py, pz)
        r1: ArmTerms = self._arm(t1, self.c1, self.s1, px, py, pz)
        r2: ArmTerms = self._arm(t2, self.c2, self.s2, px, py, pz)
        s0x: cython.double = r0[0]
        s0y: cython.double = r0[1]
        s0z: cython.double = r0[2]
        b0x: cython.double = r0[3]
        b0y: cython.double = r0[4]
        b0z: cython.double = r0[5]
        j0: cython.double = r0[6]
        s1x: cython.double = r1[0]
        s1y: cython.double = r1[1]
        s1z: cython.double = r1[2]
        b1x: cython.double = r1[3]
        b1y: cython.double = r1[4]
        b1z: cython.double = r1[5]
        j1: cython.double = r1[6]
        s2x: cython.double = r2[0]
        s2y: cython.double = r2[1]
        s2z: cython.double = r2[2]
        b2x: cython.double = r2[3]
        b2y: cython.double = r2[4]
        b2z: cython.double = r2[5]
        j2: cython.double = r2[6]
        # J_x^-1 by cofactors
        A: cython.double = s1y * s2z - s1z * s2y
        B: cython.double = s1z * s2x - s1x * s2z
        C: cython.double = s1x * s2y - s1y * s2x
        det: cython.double = s0x * A + s0y * B + s0z * C
        if abs(det) < 1e-15:
            return SINGULAR, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        i00: cython.double = A / det
        i01: cython.double = (s0z * s2y - s0y * s2z) / det
        i02: cython.double = (s0y * s1z - s0z * s1y) / det
        i10: cython.double = B / det
        i11: cython.double = (s0x * s2z - s0z * s2x) / det
        i12: cython.double = (s0z * s1x - s0x * s1z) / det
        i20: cython.double = C / det
        i21: cython.double = (s0y * s2x - s0x * s2y) / det
        i22: cython.double = (s0x * s1y - s0y * s1x) / det
        u0: cython.double = j0 * w0
        u1: cython.double = j1 * w1
        u2: cython.double = j2 * w2
        vx: cython.double = i00 * u0 + i01 * u1 + i02 * u2
        vy: cython.double = i10 * u0 + i11 * u1 + i12 * u2
        vz: cython.double = i20 * u0 + i21 * u1 + i22 * u2
        dx: cython.double = vx - b0x * w0
        dy: cython.double = vy - b0y * w0
        dz: cython.double = vz - b0z * w0
        q0: cython.double = r0[7] * w0 * w0 - (dx * dx + dy * dy + dz * dz)
        dx, dy, dz = vx - b1x * w1, vy - b1y * w1, vz - b1z * w1
        q1: cython.double = r1[7] * w1 * w1 - (dx * dx + dy * dy + dz * dz)
        dx, dy, dz = vx - b2x * w2, vy - b2y * w2, vz - b2z * w2
        q2: cython.double = r2[7] * w2 * w2 - (dx * dx + dy * dy + dz * dz)
        return (OK, i00 * j0, i01 * j1, i02 * j2, i10 * j0, i11 * j1, i12 * j2, i20 * j0, i21 * j1, i22 * j2, vx, vy, vz,
                i00 * q0 + i01 * q1 + i02 * q2, i10 * q0 + i11 * q1 + i12 * q2, i20 * q0 + i21 * q1 + i22 * q2)


@cython.cclass
class Body:
    """The reduced rigid-body model (Tsai's lumping): (I 1 + m_t J^T J) theta'' = tau - G_a cos theta + J^T (f - m_t (J' theta' + g e_z))."""

    arms = cython.declare(Arms, visibility="readonly")
    m_t = cython.declare(cython.double, visibility="readonly")
    inertia = cython.declare(cython.double, visibility="readonly")
    G_a = cython.declare(cython.double, visibility="readonly")
    g = cython.declare(cython.double, visibility="readonly")

    def __init__(self, arms: Arms, m_t: cython.double, inertia: cython.double, G_a: cython.double, g: cython.double) -> None:
        self.arms, self.m_t, self.inertia, self.G_a, self.g = arms, m_t, inertia, G_a, g

    @cython.ccall
    def mass(self, a0: cython.double, a1: cython.double, a2: cython.double, b0: cython.double, b1: cython.double,
             b2: cython.double, c0: cython.double, c1: cython.double, c2: cython.double) -> Mass:
        """I 1 + m_t J^T J for J = [[a0, a1, a2], [b0, b1, b2], [c0, c1, c2]]: (m00, m11, m22, m01, m02, m12) [kg m^2]."""
        mt: cython.double = self.m_t
        I: cython.double = self.inertia
        return (I + mt * (a0 * a0 + b0 * b0 + c0 * c0), I + mt * (a1 * a1 + b1 * b1 + c1 * c1),
                I + mt * (a2 * a2 + b2 * b2 + c2 * c2), mt * (a0 * a1 + b0 * b1 + c0 * c1),
                mt * (a0 * a2 + b0 * b2 + c0 * c2), mt * (a1 * a2 + b1 * b2 + c1 * c2))

    @cython.ccall
    def torques(self, t0: cython.double, t1: cython.double, t2: cython.double, a0: cython.double, a1: cython.double,
                a2: cython.double, b0: cython.double, b1: cython.double, b2: cython.double, c0: cython.double,
                c1: cython.double, c2: cython.double, jx: cython.double, jy: cython.double, jz: cython.double,
                tau0: cython.double, tau1: cython.double, tau2: cython.double,
                f0: cython.double, f1: cython.double, f2: cython.double) -> Vec3:
        """M theta'' [N m]: the motors' tau, the arms' gravity, and through J^T the platform's gravity, its inertial
        force of J_dot theta_dot (jx, jy, jz) and the external force f [N]."""
        mt: cython.double = self.m_t
        G: cython.double = self.G_a
        fx: cython.double = f0 - mt * jx
        fy: cython.double = f1 - mt * jy
        fz: cython.double = f2 - mt * (jz + self.g)
        return (tau0 - G * cos(t0) + a0 * fx + b0 * fy + c0 * fz, tau1 - G * cos(t1) + a1 * fx + b1 * fy + c1 * fz,
                tau2 - G * cos(t2) + a2 * fx + b2 * fy + c2 * fz)

    @cython.ccall
    def rhs(self, t0: cython.double, t1: cython.double, t2: cython.double, w0: cython.double, w1: cython.double,
            w2: cython.double, px: cython.double, py: cython.double, pz: cython.double,
            tau0: cython.double, tau1: cython.double, tau2: cython.double,
            f0: cython.double, f1: cython.double, f2: cython.double) -> Stage:
        """(status, theta'' [rad/s^2], p' [m/s], p'' [m/s^2]) for link torques tau [N m] and a platform force f [N]."""
        vt: VelocityTerms = self.arms.velocity_terms(t0, t1, t2, w0, w1, w2, px, py, pz)
        if vt[0] != OK:
            return vt[0], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        a0: cython.double = vt[1]
        a1: cython.double = vt[2]
        a2: cython.double = vt[3]
        b0: cython.double = vt[4]
        b1: cython.double = vt[5]
        b2: cython.double = vt[6]
        c0: cython.double = vt[7]
        c1: cython.double = vt[8]
        c2: cython.double = vt[9]
        m: Mass = self.mass(a0, a1, a2, b0, b1, b2, c0, c1, c2)
        q: Vec3 = self.torques(t0, t1, t2, a0, a1, a2, b0, b1, b2, c0, c1, c2, vt[13], vt[14], vt[15], tau0, tau1, tau2, f0, f1, f2)
        x: Solved = solve3(m[0], m[3], m[4], m[3], m[1], m[5], m[4], m[5], m[2], q[0], q[1], q[2])
        if x[0] != OK:
            return x[0], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        return (OK, x[1], x[2], x[3], vt[10], vt[11], vt[12], a0 * x[1] + a1 * x[2] + a2 * x[3] + vt[13],
                b0 * x[1] + b1 * x[2] + b2 * x[3] + vt[14], c0 * x[1] + c1 * x[2] + c2 * x[3] + vt[15])


@cython.cclass
class Motors:
    """Three identical geared DC drives, link side: L di/dt = v - Ra i - K2 N omega,
    tau = eta N K1 i - friction(omega) - A sin(cycles theta)."""

    kt = cython.declare(cython.double, visibility="readonly")  # eta N K1 [N m/A]
    emf = cython.declare(cython.double, visibility="readonly")  # K2 N [V s/rad]
    L = cython.declare(cython.double, visibility="readonly")  # [H]
    coulomb: cython.double
    stribeck_peak: cython.double
    stribeck_velocity: cython.double
    smoothing_velocity: cython.double
    viscous: cython.double
    ripple: cython.double
    cycles: cython.double

    def __init__(self, kt: cython.double, emf: cython.double, L: cython.double, coulomb: cython.double,
                 stribeck_peak: cython.double, stribeck_velocity: cython.double, smoothing_velocity: cython.double,
                 viscous: cython.double, ripple: cython.double, cycles: cython.double) -> None:
        self.kt, self.emf, self.L = kt, emf, L
        self.coulomb, self.stribeck_peak, self.stribeck_velocity = coulomb, stribeck_peak, stribeck_velocity
        self.smoothing_velocity, self.viscous, self.ripple, self.cycles = smoothing_velocity, viscous, ripple, cycles

    @cython.ccall
    def friction(self, omega: cython.double) -> cython.double:
        """Coulomb + Stribeck + viscous friction torque opposing the link speed omega [N m]."""
        x: cython.double = omega / self.stribeck_velocity
        return (self.coulomb + (self.stribeck_peak - self.coulomb) * exp(-x * x)) * tanh(omega / self.smoothing_velocity) \
            + self.viscous * omega

    @cython.ccall
    def torque(self, i: cython.double, theta: cython.double, omega: cython.double) -> cython.double:
        """Link-side torque of one joint [N m]: the motor's, minus friction and the gear-mesh ripple."""
        return self.kt * i - self.friction(omega) - self.ripple * sin(self.cycles * theta)

    @cython.ccall
    def current_forcing(self, v: cython.double, omega: cython.double) -> cython.double:
        """Non-stiff part of di/dt, (v - K2 N omega) / L [A/s]."""
        return (v - self.emf * omega) / self.L


# the rig's float state, by index into Rig.x: theta, omega, current, p, p_dot, applied armature volts (3 each);
# the constraint drift of the last sample and the largest [m]; the speed of each joint that hit a stop [rad/s]
TH = cython.declare(cython.Py_ssize_t, 0)
W = cython.declare(cython.Py_ssize_t, 3)
CUR = cython.declare(cython.Py_ssize_t, 6)
P = cython.declare(cython.Py_ssize_t, 9)
PD = cython.declare(cython.Py_ssize_t, 12)
VAPP = cython.declare(cython.Py_ssize_t, 15)
LAST_DRIFT = cython.declare(cython.Py_ssize_t, 18)
MAX_DRIFT = cython.declare(cython.Py_ssize_t, 19)
HIT_W = cython.declare(cython.Py_ssize_t, 20)
N_X = cython.declare(cython.Py_ssize_t, 23)
# the rig's integer state, by index into Rig.n: encoder counters, applied DAC codes, stop hit per joint (-1 at the
# lower stop, +1 at the upper, 0), samples done, amplifiers enabled, FIFO head
COUNTS = cython.declare(cython.Py_ssize_t, 0)
CODES = cython.declare(cython.Py_ssize_t, 3)
HIT = cython.declare(cython.Py_ssize_t, 6)
TICK = cython.declare(cython.Py_ssize_t, 9)
ENABLED = cython.declare(cython.Py_ssize_t, 10)
HEAD = cython.declare(cython.Py_ssize_t, 11)
N_N = cython.declare(cython.Py_ssize_t, 12)

#: where each part of the state starts in Rig.xs (floats) and Rig.ns (integers)
X_INDEX: dict[str, int] = {"theta": TH, "omega": W, "current": CUR, "p": P, "p_dot": PD, "v_applied": VAPP,
                           "last_drift": LAST_DRIFT, "max_drift": MAX_DRIFT, "hit_omega": HIT_W}
N_INDEX: dict[str, int] = {"counts": COUNTS, "codes": CODES, "hit": HIT, "tick": TICK, "enabled": ENABLED, "head": HEAD}


@cython.cclass
class Rig:
    """One virtual rig's state and its sample: the input-delay FIFO of DAC codes, DAC, amplifiers, three drives and
    the Delta mechanics (ETDRK4: exact for the stiff armature current, RK4 for the rest), mechanical stops,
    constraint-drift check and encoder counters. ``x`` (floats) and ``n`` (integers) hold the state by the
    indices above; the FIFO holds ``delay`` samples of three codes."""

    body = cython.declare(Body, visibility="readonly")
    motors = cython.declare(Motors, visibility="readonly")
    xs = cython.declare(object, visibility="readonly")  # array('d') behind x
    ns = cython.declare(object, visibility="readonly")  # array('q') behind n
    fifo = cython.declare(object, visibility="readonly")  # array('q'), 3 codes a sample
    delay = cython.declare(cython.Py_ssize_t, visibility="readonly")
    payload_ticks = cython.declare(object, visibility="readonly")  # array('q'): the samples the payload changes at
    payload_mass = cython.declare(object, visibility="readonly")  # array('d'): the body's m_t from each on [kg]
    x: cython.double[:]
    n: cython.longlong[:]
    q: cython.longlong[:]
    pt: cython.longlong[:]
    pm: cython.double[:]
    m_t0: cython.double  # the body's m_t at the start of a run [kg]
    next_payload: cython.Py_ssize_t  # the next payload step to apply
    # the sample
    h: cython.double
    substeps: cython.int
    E: cython.double
    E2: cython.double
    Q: cython.double
    f1: cython.double
    f2: cython.double
    f3: cython.double
    # DAC, amplifier, stops, encoders, drift
    lsb: cython.double
    gain: cython.double
    rail: cython.double
    lo: cython.double
    hi: cython.double
    counts_per_rad: cython.double
    preload: cython.longlong
    modulus: cython.longlong
    theta0_0: cython.double
    theta0_1: cython.double
    theta0_2: cython.double
    drift_limit: cython.double

    def __init__(self, body: Body, motors: Motors, delay: cython.Py_ssize_t, h: cython.double, substeps: cython.int,
                 etd: tuple[float, float, float, float, float, float], lsb: cython.double, gain: cython.double,
                 rail: cython.double, limits: tuple[float, float], counts_per_rad: cython.double,
                 preload: cython.longlong, modulus: cython.longlong, drift_limit: cython.double) -> None:
        self.body, self.motors, self.delay, self.h, self.substeps = body, motors, delay, h, substeps
        self.E, self.E2, self.Q, self.f1, self.f2, self.f3 = etd
        self.lsb, self.gain, self.rail = lsb, gain, rail
        self.lo, self.hi = limits
        self.counts_per_rad, self.preload, self.modulus, self.drift_limit = counts_per_rad, preload, modulus, drift_limit
        self.xs = array.array("d", [0.0] * N_X)
        self.ns = array.array("q", [0] * N_N)
        self.fifo = array.array("q", [0] * (3 * delay))
        self.x, self.n, self.q = self.xs, self.ns, self.fifo
        self.m_t0 = body.m_t
        self.set_payload((), ())

    def set_payload(self, ticks: tuple[int, ...], masses: tuple[float, ...]) -> None:
        """A payload schedule: from sample ``ticks[i]`` on (0 is the first sample of a run), the body's lumped moving
        mass is ``masses[i]`` [kg]; ticks in increasing order. Back to the start's mass at :meth:`reset`."""
        if len(ticks) != len(masses) or list(ticks) != sorted(ticks):
            raise ValueError(f"payload steps need as many masses as increasing ticks, got {ticks!r} and {masses!r}")
        self.payload_ticks = array.array("q", [0] + list(ticks))  # a sentinel first: a memoryview needs an item
        self.payload_mass = array.array("d", [self.m_t0] + list(masses))
        self.pt, self.pm = self.payload_ticks, self.payload_mass
        self.next_payload = 1
    def reset(self, theta0: tuple[float, float, float]) -> cython.int:
        """At rest at the joint angles theta0 [rad]: zero current, p = FK(theta0), FIFO of zero codes, enabled,
        counters at their preload. Returns the status of FK."""
        i: cython.Py_ssize_t
        for i in range(N_X):
            self.x[i] = 0.0
        for i in range(N_N):
            self.n[i] = 0
        for i in range(3 * self.delay):
            self.q[i] = 0
        self.theta0_0, self.theta0_1, self.theta0_2 = theta0
        self.body.m_t = self.m_t0
        self.next_payload = 1
        self.x[TH], self.x[TH + 1], self.x[TH + 2] = theta0
        st, px, py, pz = self.body.arms.fk(self.theta0_0, self.theta0_1, self.theta0_2)
        self.x[P], self.x[P + 1], self.x[P + 2] = px, py, pz
        self.n[ENABLED] = 1
        self._read_counters()
        return st

    @cython.ccall
    def flush(self) -> cython.void:
        """Zero codes in the whole FIFO (the amplifiers' enable line dropped)."""
        i: cython.Py_ssize_t
        for i in range(3 * self.delay):
            self.q[i] = 0

    @cython.cfunc
    def _read_counters(self) -> cython.void:
        x: cython.double[:] = self.x
        n: cython.longlong[:] = self.n
        n[COUNTS] = (_round((x[TH] - self.theta0_0) * self.counts_per_rad) + self.preload) % self.modulus
        n[COUNTS + 1] = (_round((x[TH + 1] - self.theta0_1) * self.counts_per_rad) + self.preload) % self.modulus
        n[COUNTS + 2] = (_round((x[TH + 2] - self.theta0_2) * self.counts_per_rad) + self.preload) % self.modulus

    @cython.cfunc
    @cython.inline
    def _volts(self, code: cython.longlong) -> cython.double:
        """Armature volts of a DAC code: DAC, amplifier gain, rails."""
        v: cython.double = self.gain * (code * self.lsb)
        return self.rail if v > self.rail else -self.rail if v < -self.rail else v

    @cython.cfunc
    def _deriv(self, t0: cython.double, t1: cython.double, t2: cython.double, w0: cython.double, w1: cython.double,
               w2: cython.double, i0: cython.double, i1: cython.double, i2: cython.double, px: cython.double,
               py: cython.double, pz: cython.double, v0: cython.double, v1: cython.double, v2: cython.double) -> Stage:
        """(status, theta'', the current's forcing, p') of the state."""
        m: Motors = self.motors
        r: Stage = self.body.rhs(t0, t1, t2, w0, w1, w2, px, py, pz, m.torque(i0, t0, w0), m.torque(i1, t1, w1),
                          m.torque(i2, t2, w2), 0.0, 0.0, 0.0)
        return (r[0], r[1], r[2], r[3], m.current_forcing(v0, w0), m.current_forcing(v1, w1), m.current_forcing(v2, w2),
                r[4], r[5], r[6])

    @cython.cfunc
    def _integrate(self, v0: cython.double, v1: cython.double, v2: cython.double) -> cython.int:
        """One ETDRK4 step of length h on x: exact for di/dt = -(Ra/L) i, classical RK4 for the rest."""
        x: cython.double[:] = self.x
        h: cython.double = self.h
        hh: cython.double = 0.5 * h
        E2: cython.double = self.E2
        Q: cython.double = self.Q
        t0: cython.double = x[TH]
        t1: cython.double = x[TH + 1]
        t2: cython.double = x[TH + 2]
        w0: cython.double = x[W]
        w1: cython.double = x[W + 1]
        w2: cython.double = x[W + 2]
        i0: cython.double = x[CUR]
        i1: cython.double = x[CUR + 1]
        i2: cython.double = x[CUR + 2]
        px: cython.double = x[P]
        py: cython.double = x[P + 1]
        pz: cython.double = x[P + 2]
        k1: Stage = self._deriv(t0, t1, t2, w0, w1, w2, i0, i1, i2, px, py, pz, v0, v1, v2)
        if k1[0] != OK:
            return k1[0]
        ai0: cython.double = E2 * i0 + Q * k1[4]
        ai1: cython.double = E2 * i1 + Q * k1[5]
        ai2: cython.double = E2 * i2 + Q * k1[6]
        k2: Stage = self._deriv(t0 + hh * w0, t1 + hh * w1, t2 + hh * w2, w0 + hh * k1[1], w1 + hh * k1[2], w2 + hh * k1[3],
                         ai0, ai1, ai2, px + hh * k1[7], py + hh * k1[8], pz + hh * k1[9], v0, v1, v2)
        if k2[0] != OK:
            return k2[0]
        # the stage velocities: k1's are w, k2's are w + hh k1''
        k2w0: cython.double = w0 + hh * k1[1]
        k2w1: cython.double = w1 + hh * k1[2]
        k2w2: cython.double = w2 + hh * k1[3]
        k3: Stage = self._deriv(t0 + hh * k2w0, t1 + hh * k2w1, t2 + hh * k2w2, w0 + hh * k2[1], w1 + hh * k2[2], w2 + hh * k2[3],
                         E2 * i0 + Q * k2[4], E2 * i1 + Q * k2[5], E2 * i2 + Q * k2[6],
                         px + hh * k2[7], py + hh * k2[8], pz + hh * k2[9], v0, v1, v2)
        if k3[0] != OK:
            return k3[0]
        k3w0: cython.double = w0 + hh * k2[1]
        k3w1: cython.double = w1 + hh * k2[2]
        k3w2: cython.double = w2 + hh * k2[3]
        k4: Stage = self._deriv(t0 + h * k3w0, t1 + h * k3w1, t2 + h * k3w2, w0 + h * k3[1], w1 + h * k3[2], w2 + h * k3[3],
                         E2 * ai0 + Q * (2.0 * k3[4] + -1.0 * k1[4]), E2 * ai1 + Q * (2.0 * k3[5] + -1.0 * k1[5]),
                         E2 * ai2 + Q * (2.0 * k3[6] + -1.0 * k1[6]), px + h * k3[7], py + h * k3[8], pz + h * k3[9],
                         v0, v1, v2)
        if k4[0] != OK:
            return k4[0]
        k4w0: cython.double = w0 + h * k3[1]
        k4w1: cython.double = w1 + h * k3[2]
        k4w2: cython.double = w2 + h * k3[3]
        s: cython.double = h / 6.0
        E: cython.double = self.E
        f1: cython.double = self.f1
        f2: cython.double = self.f2 * 2.0
        f3: cython.double = self.f3
        x[TH] = t0 + s * (w0 + 2.0 * (k2w0 + k3w0) + k4w0)
        x[TH + 1] = t1 + s * (w1 + 2.0 * (k2w1 + k3w1) + k4w1)
        x[TH + 2] = t2 + s * (w2 + 2.0 * (k2w2 + k3w2) + k4w2)
        x[W] = w0 + s * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1])
        x[W + 1] = w1 + s * (k1[2] + 2.0 * (k2[2] + k3[2]) + k4[2])
        x[W + 2] = w2 + s * (k1[3] + 2.0 * (k2[3] + k3[3]) + k4[3])
        x[CUR] = E * i0 + f1 * k1[4] + f2 * (k2[4] + k3[4]) + f3 * k4[4]
        x[CUR + 1] = E * i1 + f1 * k1[5] + f2 * (k2[5] + k3[5]) + f3 * k4[5]
        x[CUR + 2] = E * i2 + f1 * k1[6] + f2 * (k2[6] + k3[6]) + f3 * k4[6]
        x[P] = px + s * (k1[7] + 2.0 * (k2[7] + k3[7]) + k4[7])
        x[P + 1] = py + s * (k1[8] + 2.0 * (k2[8] + k3[8]) + k4[8])
        x[P + 2] = pz + s * (k1[9] + 2.0 * (k2[9] + k3[9]) + k4[9])
        return OK

    @cython.cfunc
    def _stops(self) -> cython.bint:
        """Mechanical stops (inelastic: a joint that hits one rests there). When a joint past its limits moves further
        out, every joint past its limits is put back on its stop and the ones moving out stop; otherwise the state is
        left as integrated (a joint moving back in is not moved, so the drift check sees the integrated state).
        Returns whether a joint hit a stop."""
        x: cython.double[:] = self.x
        n: cython.longlong[:] = self.n
        lo: cython.double = self.lo
        hi: cython.double = self.hi
        n[HIT], n[HIT + 1], n[HIT + 2] = 0, 0, 0
        if lo <= x[TH] <= hi and lo <= x[TH + 1] <= hi and lo <= x[TH + 2] <= hi:
            return False
        hit: cython.bint = False
        j: cython.Py_ssize_t
        t: cython.double
        for j in range(3):
            t = min(hi, max(lo, x[TH + j]))
            if (t == lo and x[W + j] < 0.0) or (t == hi and x[W + j] > 0.0):
                n[HIT + j] = -1 if t == lo else 1
                hit = True
        if not hit:
            return False
        for j in range(3):
            x[TH + j] = min(hi, max(lo, x[TH + j]))
            if n[HIT + j]:
                x[HIT_W + j] = x[W + j]
                x[W + j] = 0.0
        return True

    @cython.ccall
    def step(self, c0: cython.longlong, c1: cython.longlong, c2: cython.longlong) -> cython.int:
        """One sample: three (valid) DAC codes written at the sample boundary; returns the status.

        The codes enter the FIFO (zeros while disabled), the codes leaving it drive the amplifiers, the state is
        integrated over the sample, the stops act, and the position is reset to FK(theta) with its drift checked
        (not after a stop moved theta). On NON_FINITE and on no assembly the state is kept as integrated (p not
        reset, p_dot and the drift as they were); on DRIFT, p_dot and the drift are the new ones."""
        x: cython.double[:] = self.x
        n: cython.longlong[:] = self.n
        q: cython.longlong[:] = self.q
        if not n[ENABLED]:
            c0 = c1 = c2 = 0
        if self.delay:
            head: cython.Py_ssize_t = n[HEAD]
            q[3 * head], c0 = c0, q[3 * head]
            q[3 * head + 1], c1 = c1, q[3 * head + 1]
            q[3 * head + 2], c2 = c2, q[3 * head + 2]
            n[HEAD] = head + 1 if head + 1 < self.delay else 0
        n[CODES], n[CODES + 1], n[CODES + 2] = c0, c1, c2
        while self.next_payload < len(self.pt) and n[TICK] >= self.pt[self.next_payload]:  # from this sample on
            self.body.m_t = self.pm[self.next_payload]
            self.next_payload += 1
        v0: cython.double = self._volts(c0)
        v1: cython.double = self._volts(c1)
        v2: cython.double = self._volts(c2)
        x[VAPP], x[VAPP + 1], x[VAPP + 2] = v0, v1, v2
        n[TICK] += 1
        sub: cython.int
        st: cython.int
        for sub in range(self.substeps):  # noqa: B007 - the count alone matters
            st = self._integrate(v0, v1, v2)
            if st != OK:
                return st
        hit: cython.bint = self._stops()
        j: cython.Py_ssize_t
        for j in range(9):
            if not _finite(x[j]):
                return NON_FINITE
        f: Solved = self.body.arms.fk(x[TH], x[TH + 1], x[TH + 2])
        if f[0] != OK:
            return f[0]
        vt: VelocityTerms = self.body.arms.velocity_terms(x[TH], x[TH + 1], x[TH + 2], x[W], x[W + 1], x[W + 2], f[1], f[2], f[3])
        if vt[0] != OK:
            return vt[0]
        x[PD], x[PD + 1], x[PD + 2] = vt[10], vt[11], vt[12]
        drift: cython.double = 0.0
        if not hit:
            drift = max(abs(f[1] - x[P]), abs(f[2] - x[P + 1]), abs(f[3] - x[P + 2]))
        x[LAST_DRIFT] = drift
        x[MAX_DRIFT] = max(x[MAX_DRIFT], drift)
        if drift > self.drift_limit:
            return DRIFT
        x[P], x[P + 1], x[P + 2] = f[1], f[2], f[3]
        self._read_counters()
        return OK

    @cython.ccall
    def vec(self, i: cython.Py_ssize_t) -> Vec3:
        """The three floats of the state from index i of x (:data:`X_INDEX`)."""
        return self.x[i], self.x[i + 1], self.x[i + 2]

    @cython.ccall
    def ivec(self, i: cython.Py_ssize_t) -> tuple[cython.longlong, cython.longlong, cython.longlong]:
        """The three integers of the state from index i of n (:data:`N_INDEX`)."""
        return self.n[i], self.n[i + 1], self.n[i + 2]

    def fifo_rows(self) -> tuple[tuple[int, int, int], ...]:
        """The codes in the FIFO, oldest first."""
        head, q = self.n[HEAD], self.fifo
        return tuple((q[3 * r], q[3 * r + 1], q[3 * r + 2]) for r in [(head + k) % self.delay for k in range(self.delay)])


@cython.ccall
def step_many(rigs: list, codes: cython.longlong[:], status: cython.int[:]) -> cython.int:
    """One sample of every rig of ``rigs`` (rig r takes codes[3 r : 3 r + 3]); a rig whose status is not OK
    already is left alone. Writes each status; returns how many rigs are not OK."""
    bad: cython.int = 0
    r: cython.Py_ssize_t
    rig: Rig
    for r in range(len(rigs)):
        if status[r] == OK:
            rig = rigs[r]
            status[r] = rig.step(codes[3 * r], codes[3 * r + 1], codes[3 * r + 2])
        bad += status[r] != OK
    return bad
