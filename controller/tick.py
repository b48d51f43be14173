"""The controller's tick as one call: measurement checks, the output integral, the built-in laws, rails, DAC, observer.

Written in Cython's pure Python mode, like :mod:`delta_hil.core.kernel`: ``pip install``
compiles this file, the same file runs interpreted where the build is missing or
``DELTA_HIL_COMPILED=0`` (:mod:`delta_hil.core.compiled`), and the tests compare the two
tick for tick. :class:`controller.loop.Controller` is the Python face of :class:`Loop`.

A tick of a built-in law that uses the shared GPI observer (``gpi-smith``, ``adrc``,
``pd``) is one call of :meth:`Loop.tick`. Any other law (a user's, or one with an
observer of its own) is called from Python between :meth:`Loop.measure` and
:meth:`Loop.output`, so the same checks, rails, quantisation and observer input serve it.

Exactness: the operations of the laws' equations in the order they are written,
Python's rounding (ties to even) for the DAC, no fused multiply-adds (the build's
``-ffp-contract=off``). Units: rad, rad/s, rad/s^2, V.
"""
from __future__ import annotations

import array

import cython

if cython.compiled:
    from cython.cimports.libc.math import floor
else:
    from math import floor

#: True in the extension module, False where this source is interpreted
COMPILED: bool = cython.compiled

# the law Loop.tick runs (PYTHON: none, the caller runs it between measure and output)
PYTHON = cython.declare(cython.int, 0)
GPI_SMITH = cython.declare(cython.int, 1)
ADRC = cython.declare(cython.int, 2)
PD = cython.declare(cython.int, 3)
#: the laws by name
LAWS: dict[str, int] = {"python": PYTHON, "gpi-smith": GPI_SMITH, "adrc": ADRC, "pd": PD}

# how a tick went: OK, or the measurement check that failed (the fault latches: 0 V from then on)
OK = cython.declare(cython.int, 0)
NON_FINITE = cython.declare(cython.int, 1)  # a measured angle is not finite
STEP = cython.declare(cython.int, 2)  # an encoder step faster than the safety limit
LIMIT = cython.declare(cython.int, 3)  # a joint measured outside its limits
FAULTED = cython.declare(cython.int, 4)  # a fault latched before this tick, or from outside the loop (trip)
OUTPUT = cython.declare(cython.int, 5)  # the law's command is not finite
#: the statuses by name
STATUS: dict[str, int] = {"ok": OK, "non_finite": NON_FINITE, "step": STEP, "limit": LIMIT, "faulted": FAULTED,
                          "output": OUTPUT}

# the float state, by index into Loop.x (3 each): measured angles, the previous tick's, the output integral y0, the
# estimate (angle, rate, psi_hat) at the start of the tick, psi_hat used, commanded and applied volts, the
# gpi-smith forward model (angle, rate), the pd dirty-derivative velocity; the value a failed check saw
THETA = cython.declare(cython.Py_ssize_t, 0)
PREV = cython.declare(cython.Py_ssize_t, 3)
Y0 = cython.declare(cython.Py_ssize_t, 6)
HAT = cython.declare(cython.Py_ssize_t, 9)
OMEGA_HAT = cython.declare(cython.Py_ssize_t, 12)
PSI_NOW = cython.declare(cython.Py_ssize_t, 15)
PSI_PRED = cython.declare(cython.Py_ssize_t, 18)
V_CMD = cython.declare(cython.Py_ssize_t, 21)
V_APP = cython.declare(cython.Py_ssize_t, 24)
TH_F = cython.declare(cython.Py_ssize_t, 27)
OM_F = cython.declare(cython.Py_ssize_t, 30)
VEL = cython.declare(cython.Py_ssize_t, 33)
BAD = cython.declare(cython.Py_ssize_t, 36)
N_X = cython.declare(cython.Py_ssize_t, 37)
# the integer state, by index into Loop.n: DAC codes, unwrapped counter totals, ticks done, the latched fault's
# status, the joint a failed check names
CODES = cython.declare(cython.Py_ssize_t, 0)
TOTALS = cython.declare(cython.Py_ssize_t, 3)
TICK = cython.declare(cython.Py_ssize_t, 6)
FAULT = cython.declare(cython.Py_ssize_t, 7)
BAD_JOINT = cython.declare(cython.Py_ssize_t, 8)
N_N = cython.declare(cython.Py_ssize_t, 9)
#: where each part of the state starts in Loop.xs (floats) and Loop.ns (integers)
X_INDEX: dict[str, int] = {"theta_meas": THETA, "theta_prev": PREV, "y0": Y0, "theta_hat": HAT, "omega_hat": OMEGA_HAT,
                           "psi_now": PSI_NOW, "psi_pred": PSI_PRED, "v_cmd": V_CMD, "v_applied": V_APP,
                           "theta_f": TH_F, "omega_f": OM_F, "velocity": VEL, "bad": BAD}
N_INDEX: dict[str, int] = {"codes": CODES, "totals": TOTALS, "tick": TICK, "fault": FAULT, "bad_joint": BAD_JOINT}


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
    return cython.cast(cython.longlong, r)


@cython.ccall
def observer_step(phi: cython.double[:], gu: cython.double[:], gy: cython.double[:], x: cython.double[:],
                  inputs: cython.double[:], work: cython.double[:], m: cython.Py_ssize_t, size: cython.Py_ssize_t) -> cython.void:
    """One sample of a bank of m independent discrete observers of ``size`` states each, in place:
    x_j <- Phi_j x_j + Gamma_u,j u_j + Gamma_y,j y_j, with ``inputs`` = [u_0 .. u_m-1, y_0 .. y_m-1] and the blocks
    stored by rows (phi: m size x size blocks, gu and gy: m columns of size). ``work`` holds size floats."""
    j: cython.Py_ssize_t
    r: cython.Py_ssize_t
    c: cython.Py_ssize_t
    o: cython.Py_ssize_t
    b: cython.Py_ssize_t
    s: cython.double
    for j in range(m):
        o = j * size
        b = j * size * size
        for r in range(size):
            s = 0.0
            for c in range(size):
                s += phi[b + r * size + c] * x[o + c]
            work[r] = s + gu[o + r] * inputs[j] + gy[o + r] * inputs[m + j]
        for r in range(size):
            x[o + r] = work[r]


@cython.cclass
class Loop:
    """The controller's per-tick state and arithmetic for three joints (see the module's docstring).

    ``observer``: the shared GPI observer's arrays (phi, gu, gy, x, work) and its size, or None for a law that runs
    its own; ``weights``: the Taylor weights of the prediction over T (gpi-smith)."""

    xs = cython.declare(object, visibility="readonly")  # array('d') behind x
    ns = cython.declare(object, visibility="readonly")  # array('q') behind n
    law = cython.declare(cython.int, visibility="readonly")
    inputs = cython.declare(object, visibility="readonly")  # array('d') behind obs_in: the shared observer's last input
    x: cython.double[:]
    n: cython.longlong[:]
    hist_v: cython.double[:]  # applied volts of ticks k-d .. k (by tick mod d + 1)
    hist_f: cython.double[:]  # gpi-smith: the forward model (angle, rate) of ticks k-d .. k
    phi: cython.double[:]
    gu: cython.double[:]
    gy: cython.double[:]
    xo: cython.double[:]
    work: cython.double[:]
    obs_in: cython.double[:]
    weights: cython.double[:]
    size: cython.Py_ssize_t
    has_observer: cython.bint
    d: cython.Py_ssize_t
    Ts: cython.double
    lo: cython.double
    hi: cython.double
    max_step: cython.double
    gain: cython.double
    rail: cython.double
    lsb: cython.double
    code_lo: cython.longlong
    code_hi: cython.longlong
    scale: cython.double  # rad per count
    preload: cython.longlong
    modulus: cython.longlong
    th0_0: cython.double
    th0_1: cython.double
    th0_2: cython.double
    k0_0: cython.double
    k0_1: cython.double
    k0_2: cython.double
    k1_0: cython.double
    k1_1: cython.double
    k1_2: cython.double
    b0_0: cython.double
    b0_1: cython.double
    b0_2: cython.double
    alpha: cython.double

    def __init__(self, law: cython.int, d: cython.Py_ssize_t, Ts: cython.double, limits: tuple[float, float],
                 max_step: cython.double, gain: cython.double, rail: cython.double, lsb: cython.double,
                 code_range: tuple[int, int], counts_per_rad: cython.double, preload: cython.longlong,
                 modulus: cython.longlong, theta_start: tuple[float, float, float], k0: tuple[float, float, float],
                 k1: tuple[float, float, float], b0: tuple[float, float, float], alpha: cython.double,
                 observer: tuple | None, weights: object) -> None:
        self.law, self.d, self.Ts, self.max_step = law, d, Ts, max_step
        self.lo, self.hi = limits
        self.gain, self.rail, self.lsb = gain, rail, lsb
        self.code_lo, self.code_hi = code_range
        self.scale, self.preload, self.modulus = 1.0 / counts_per_rad, preload, modulus
        self.th0_0, self.th0_1, self.th0_2 = theta_start
        self.k0_0, self.k0_1, self.k0_2 = k0
        self.k1_0, self.k1_1, self.k1_2 = k1
        self.b0_0, self.b0_1, self.b0_2 = b0
        self.alpha = alpha
        self.xs = array.array("d", [0.0] * N_X)
        self.ns = array.array("q", [0] * N_N)
        self.x, self.n = self.xs, self.ns
        self.hist_v = array.array("d", [0.0] * (3 * (d + 1)))
        self.hist_f = array.array("d", [0.0] * (6 * (d + 1)))
        self.inputs = array.array("d", [0.0] * 6)
        self.obs_in = self.inputs
        self.weights = weights if weights is not None else array.array("d")
        self.has_observer = observer is not None
        if observer is not None:
            self.phi, self.gu, self.gy, self.xo, self.work, self.size = observer

    @cython.ccall
    def reset(self) -> cython.void:
        """At rest at the start pose: no fault, counters at their preload, histories and integral zero."""
        i: cython.Py_ssize_t
        for i in range(N_X):
            self.x[i] = 0.0
        for i in range(N_N):
            self.n[i] = 0
        for i in range(3 * (self.d + 1)):
            self.hist_v[i] = 0.0
        th = cython.declare(cython.double[3])
        th[0], th[1], th[2] = self.th0_0, self.th0_1, self.th0_2
        for i in range(3):
            self.x[THETA + i] = th[i]
            self.x[PREV + i] = th[i]
            self.x[HAT + i] = th[i]
            self.x[TH_F + i] = th[i]
            self.n[TOTALS + i] = self.preload
        j: cython.Py_ssize_t
        for i in range(self.d + 1):
            for j in range(3):
                self.hist_f[6 * i + j] = th[j]
                self.hist_f[6 * i + 3 + j] = 0.0

    # -- measurement ---------------------------------------------------------
    @cython.ccall
    def angles(self, c0: cython.longlong, c1: cython.longlong, c2: cython.longlong) -> tuple[cython.double, cython.double, cython.double]:
        """Unwrap the raw counters against the previous tick's totals and convert them to link angles [rad]."""
        n: cython.longlong[:] = self.n
        half: cython.longlong = self.modulus // 2
        delta: cython.longlong = (c0 - n[TOTALS]) % self.modulus
        n[TOTALS] += delta - self.modulus if delta >= half else delta
        delta = (c1 - n[TOTALS + 1]) % self.modulus
        n[TOTALS + 1] += delta - self.modulus if delta >= half else delta
        delta = (c2 - n[TOTALS + 2]) % self.modulus
        n[TOTALS + 2] += delta - self.modulus if delta >= half else delta
        return (self.th0_0 + (n[TOTALS] - self.preload) * self.scale, self.th0_1 + (n[TOTALS + 1] - self.preload) * self.scale,
                self.th0_2 + (n[TOTALS + 2] - self.preload) * self.scale)

    @cython.ccall
    def measure(self, t0: cython.double, t1: cython.double, t2: cython.double) -> cython.int:
        """Start tick k with the measured angles: the checks (a failure latches the fault), the output integral and
        the estimate at the start of the tick. Returns the status; on anything but OK the tick's output is 0 V."""
        x: cython.double[:] = self.x
        n: cython.longlong[:] = self.n
        k: cython.longlong = n[TICK]
        n[TICK] = k + 1
        st: cython.int = n[FAULT]
        if st == OK:
            st = self._check(k, t0, t1, t2)
            n[FAULT] = st
        elif st != OK:
            st = FAULTED
        if st != OK:
            self._zero()
            return st
        x[THETA], x[THETA + 1], x[THETA + 2] = t0, t1, t2
        if k:  # output integral (Remark 1), trapezoidal
            half: cython.double = 0.5 * self.Ts
            x[Y0] = x[Y0] + half * (t0 + x[PREV])
            x[Y0 + 1] = x[Y0 + 1] + half * (t1 + x[PREV + 1])
            x[Y0 + 2] = x[Y0 + 2] + half * (t2 + x[PREV + 2])
        if self.has_observer:
            s: cython.Py_ssize_t = self.size
            xo: cython.double[:] = self.xo
            x[HAT], x[HAT + 1], x[HAT + 2] = xo[1], xo[s + 1], xo[2 * s + 1]
            x[OMEGA_HAT], x[OMEGA_HAT + 1], x[OMEGA_HAT + 2] = xo[2], xo[s + 2], xo[2 * s + 2]
            x[PSI_NOW], x[PSI_NOW + 1], x[PSI_NOW + 2] = xo[3], xo[s + 3], xo[2 * s + 3]
        return OK

    @cython.cfunc
    def _check(self, k: cython.longlong, t0: cython.double, t1: cython.double, t2: cython.double) -> cython.int:
        """Why a measurement cannot be trusted (NON_FINITE, STEP, LIMIT; the joint and value kept), or OK."""
        x: cython.double[:] = self.x
        if not (_finite(t0) and _finite(t1) and _finite(t2)):
            return NON_FINITE
        th = cython.declare(cython.double[3])
        th[0], th[1], th[2] = t0, t1, t2
        j: cython.Py_ssize_t
        t: cython.double
        step: cython.double
        for j in range(3):
            t = th[j]
            step = abs(t - x[PREV + j])
            if k and step > self.max_step:
                self.n[BAD_JOINT], x[BAD] = j, step
                return STEP
            if not self.lo <= t <= self.hi:
                self.n[BAD_JOINT], x[BAD] = j, t
                return LIMIT
        return OK

    @cython.ccall
    def trip(self, status: cython.int) -> cython.bint:
        """Latch a fault found outside the loop (status FAULTED); False when one is latched already."""
        if self.n[FAULT] != OK:
            return False
        self.n[FAULT] = status
        return True

    @cython.cfunc
    def _zero(self) -> cython.void:
        i: cython.Py_ssize_t
        for i in range(3):
            self.x[V_CMD + i] = 0.0
            self.x[V_APP + i] = 0.0
            self.n[CODES + i] = 0

    # -- output ----------------------------------------------------------------
    @cython.cfunc
    @cython.inline
    def _rails(self, v: cython.double) -> cython.double:
        return self.rail if v > self.rail else -self.rail if v < -self.rail else v

    @cython.cfunc
    def _code(self, j: cython.Py_ssize_t, v: cython.double) -> cython.void:
        """Joint j's command v [V] through the rails and the DAC: its code and the volts the plant will apply."""
        c: cython.longlong = _round(self._rails(v) / self.gain / self.lsb)
        c = self.code_hi if c > self.code_hi else self.code_lo if c < self.code_lo else c
        self.n[CODES + j] = c
        self.x[V_APP + j] = self._rails(self.gain * (c * self.lsb))

    @cython.ccall
    def output(self, v0: cython.double, v1: cython.double, v2: cython.double, p0: cython.double, p1: cython.double,
               p2: cython.double) -> cython.int:
        """Tick k's command: the law's volts v (before the rails) and the psi_hat it used, through the rails and the
        DAC. A command that is not finite latches the fault OUTPUT (0 V; returned). Then :meth:`advance`."""
        x: cython.double[:] = self.x
        x[V_CMD], x[V_CMD + 1], x[V_CMD + 2] = v0, v1, v2
        x[PSI_PRED], x[PSI_PRED + 1], x[PSI_PRED + 2] = p0, p1, p2
        x[PREV], x[PREV + 1], x[PREV + 2] = x[THETA], x[THETA + 1], x[THETA + 2]
        if not (_finite(v0) and _finite(v1) and _finite(v2)):
            self.n[FAULT] = OUTPUT
            self.n[CODES], self.n[CODES + 1], self.n[CODES + 2] = 0, 0, 0
            x[V_APP], x[V_APP + 1], x[V_APP + 2] = 0.0, 0.0, 0.0
            return OUTPUT
        self._code(0, v0)
        self._code(1, v1)
        self._code(2, v2)
        return OK

    @cython.ccall
    def advance(self) -> cython.void:
        """After tick k's command: gpi-smith's forward model, the applied-volts history and the shared observer one
        sample on (its input: the volts applied d ticks ago, and y0)."""
        x: cython.double[:] = self.x
        k: cython.Py_ssize_t = self.n[TICK] - 1
        R: cython.Py_ssize_t = self.d + 1
        if self.law == GPI_SMITH:
            self._forward(k)
        i: cython.Py_ssize_t = 3 * (k % R)
        self.hist_v[i], self.hist_v[i + 1], self.hist_v[i + 2] = x[V_APP], x[V_APP + 1], x[V_APP + 2]
        if self.has_observer:
            i = 3 * ((k - self.d) % R)
            inp: cython.double[:] = self.obs_in
            inp[0], inp[1], inp[2] = self.hist_v[i], self.hist_v[i + 1], self.hist_v[i + 2]
            inp[3], inp[4], inp[5] = x[Y0], x[Y0 + 1], x[Y0 + 2]
            observer_step(self.phi, self.gu, self.gy, self.xo, inp, self.work, 3, self.size)

    # -- the built-in laws -----------------------------------------------------
    @cython.ccall
    def tick(self, t0: cython.double, t1: cython.double, t2: cython.double,
             r0: cython.double, r1: cython.double, r2: cython.double, w0: cython.double, w1: cython.double,
             w2: cython.double, a0: cython.double, a1: cython.double, a2: cython.double,
             g0: cython.double, g1: cython.double, g2: cython.double) -> cython.int:
        """A whole tick of the built-in law: :meth:`measure`, the law, :meth:`output`, :meth:`advance`. The reference
        row (angle r, rate w, acceleration a) is the one the law reads (tick k + d with preview for gpi-smith, else
        k); g is pd's gravity feed-forward at tick k [V]. Returns the status of :meth:`measure` or :meth:`output`."""
        st: cython.int = self.measure(t0, t1, t2)
        if st != OK:
            return st
        if self.law == GPI_SMITH:
            st = self._gpi_smith(r0, r1, r2, w0, w1, w2, a0, a1, a2)
        elif self.law == ADRC:
            st = self._adrc(r0, r1, r2, w0, w1, w2, a0, a1, a2)
        else:
            st = self._pd(r0, r1, r2, w0, w1, w2, a0, a1, a2, g0, g1, g2)
        if st == OK:
            self.advance()
        return st

    @cython.cfunc
    def _joint(self, j: cython.Py_ssize_t, e: cython.double, ed: cython.double, a: cython.double, psi: cython.double) -> cython.double:
        """(a - psi - k1 e' - k0 e) / b0 for joint j."""
        k0: cython.double = self.k0_0 if j == 0 else self.k0_1 if j == 1 else self.k0_2
        k1: cython.double = self.k1_0 if j == 0 else self.k1_1 if j == 1 else self.k1_2
        b0: cython.double = self.b0_0 if j == 0 else self.b0_1 if j == 1 else self.b0_2
        return (a - psi - k1 * ed - k0 * e) / b0

    @cython.cfunc
    def _gpi_smith(self, r0: cython.double, r1: cython.double, r2: cython.double, w0: cython.double,
                   w1: cython.double, w2: cython.double, a0: cython.double, a1: cython.double, a2: cython.double) -> cython.int:
        """The paper's law (eqs. 9/23): psi_hat(t + T) by Taylor, e = e_f + e_rr against the forward model."""
        x: cython.double[:] = self.x
        xo: cython.double[:] = self.xo
        s: cython.Py_ssize_t = self.size
        k: cython.Py_ssize_t = self.n[TICK] - 1
        old: cython.Py_ssize_t = 6 * ((k - self.d) % (self.d + 1))
        ref_r = cython.declare(cython.double[3])
        ref_w = cython.declare(cython.double[3])
        ref_a = cython.declare(cython.double[3])
        v = cython.declare(cython.double[3])
        pp = cython.declare(cython.double[3])
        ref_r[0], ref_r[1], ref_r[2] = r0, r1, r2
        ref_w[0], ref_w[1], ref_w[2] = w0, w1, w2
        ref_a[0], ref_a[1], ref_a[2] = a0, a1, a2
        j: cython.Py_ssize_t
        i: cython.Py_ssize_t
        p: cython.double
        e: cython.double
        ed: cython.double
        for j in range(3):
            p = 0.0
            for i in range(s - 3):
                p += xo[j * s + 3 + i] * self.weights[i]
            e = x[TH_F + j] - ref_r[j] + x[HAT + j] - self.hist_f[old + j]
            ed = x[OM_F + j] - ref_w[j] + x[OMEGA_HAT + j] - self.hist_f[old + 3 + j]
            v[j] = self._joint(j, e, ed, ref_a[j], p)
            pp[j] = p
        return self.output(v[0], v[1], v[2], pp[0], pp[1], pp[2])

    @cython.cfunc
    def _forward(self, k: cython.Py_ssize_t) -> cython.void:
        """gpi-smith's forward model over [k, k + 1]: exact ZOH of theta_f'' = b0 v_applied + psi_hat(t + T)."""
        x: cython.double[:] = self.x
        Ts: cython.double = self.Ts
        hs: cython.double = 0.5 * Ts * Ts
        b0 = cython.declare(cython.double[3])
        b0[0], b0[1], b0[2] = self.b0_0, self.b0_1, self.b0_2
        j: cython.Py_ssize_t
        a: cython.double
        for j in range(3):
            a = b0[j] * x[V_APP + j] + x[PSI_PRED + j]
            x[TH_F + j] = x[TH_F + j] + (Ts * x[OM_F + j] + hs * a)
            x[OM_F + j] = x[OM_F + j] + Ts * a
        i: cython.Py_ssize_t = 6 * ((k + 1) % (self.d + 1))
        self.hist_f[i], self.hist_f[i + 1], self.hist_f[i + 2] = x[TH_F], x[TH_F + 1], x[TH_F + 2]
        self.hist_f[i + 3], self.hist_f[i + 4], self.hist_f[i + 5] = x[OM_F], x[OM_F + 1], x[OM_F + 2]

    @cython.cfunc
    def _adrc(self, r0: cython.double, r1: cython.double, r2: cython.double, w0: cython.double,
              w1: cython.double, w2: cython.double, a0: cython.double, a1: cython.double, a2: cython.double) -> cython.int:
        """The same observer and law on the estimated state: no predictor, no Smith structure."""
        x: cython.double[:] = self.x
        return self.output(self._joint(0, x[HAT] - r0, x[OMEGA_HAT] - w0, a0, x[PSI_NOW]),
                    self._joint(1, x[HAT + 1] - r1, x[OMEGA_HAT + 1] - w1, a1, x[PSI_NOW + 1]),
                    self._joint(2, x[HAT + 2] - r2, x[OMEGA_HAT + 2] - w2, a2, x[PSI_NOW + 2]),
                    x[PSI_NOW], x[PSI_NOW + 1], x[PSI_NOW + 2])

    @cython.cfunc
    def _pd(self, r0: cython.double, r1: cython.double, r2: cython.double, w0: cython.double, w1: cython.double,
            w2: cython.double, a0: cython.double, a1: cython.double, a2: cython.double,
            g0: cython.double, g1: cython.double, g2: cython.double) -> cython.int:
        """PD on the measured error, dirty-derivative velocity, plus the gravity feed-forward g [V]."""
        x: cython.double[:] = self.x
        k: cython.longlong = self.n[TICK] - 1
        j: cython.Py_ssize_t
        if k:
            for j in range(3):
                x[VEL + j] = x[VEL + j] + self.alpha * ((x[THETA + j] - x[PREV + j]) / self.Ts - x[VEL + j])
        return self.output(g0 + self._joint(0, x[THETA] - r0, x[VEL] - w0, a0, 0.0),
                    g1 + self._joint(1, x[THETA + 1] - r1, x[VEL + 1] - w1, a1, 0.0),
                    g2 + self._joint(2, x[THETA + 2] - r2, x[VEL + 2] - w2, a2, 0.0),
                    x[PSI_NOW], x[PSI_NOW + 1], x[PSI_NOW + 2])

    @cython.ccall
    def vec(self, i: cython.Py_ssize_t) -> tuple[cython.double, cython.double, cython.double]:
        """The three floats of the state from index i of x (:data:`X_INDEX`)."""
        return self.x[i], self.x[i + 1], self.x[i + 2]

    @cython.ccall
    def codes(self) -> tuple[cython.longlong, cython.longlong, cython.longlong]:
        """The last tick's DAC codes."""
        return self.n[CODES], self.n[CODES + 1], self.n[CODES + 2]
