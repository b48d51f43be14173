"""The controller's tick as one call: measurement checks, the output integral, the built-in laws, rails, DAC, observer.

One module, kept whole on purpose: its compiled functions and classes call one another
as C, which across modules would take a ``.pxd`` and a cimport for each, and a module is
the unit Cython compiles and the tests compare with its interpreted source.

Written in Cython's pure Python mode, like :mod:`delta_hil.model.kernel`: ``pip install``
compiles this file, the same file runs interpreted where the build is missing or
``DELTA_HIL_COMPILED=0`` (:mod:`delta_hil.system.compiled`), and the tests compare the two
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
PREDICTOR = cython.declare(cython.int, 4)
#: the laws by name
LAWS: dict[str, int] = {"python": PYTHON, "gpi-smith": GPI_SMITH, "adrc": ADRC, "pd": PD, "gpi-predictor": PREDICTOR}

# how a tick went: OK, or the measurement check that failed (the fault latches: 0 V from then on)
OK = cython.declare(cython.int, 0)
NON_FINITE = cython.declare(cython.int, 1)  # a measured angle is not finite
STEP = cython.declare(cython.int, 2)  # an encoder step faster than the safety limit
LIMIT = cython.declare(cython.int, 3)  # a joint measured outside its limits
FAULTED = cython.declare(cython.int, 4)  # a fault latched before this tick, or from outside the loop (trip)
OUTPUT = cython.declare(cython.int, 5)  # the law's command is not finite
STUCK = cython.declare(cython.int, 6)  # a joint's command moved without the motion it implies (set_stuck)
#: the statuses by name
STATUS: dict[str, int] = {"ok": OK, "non_finite": NON_FINITE, "step": STEP, "limit": LIMIT, "faulted": FAULTED,
                          "output": OUTPUT, "stuck": STUCK}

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
SCRATCH = cython.declare(cython.Py_ssize_t, 37)  # a law's reference row (9) and its volts and psi (6), within a tick
AHEAD = cython.declare(cython.Py_ssize_t, 52)  # gpi-predictor: the reference rate where its estimate is
REST = cython.declare(cython.Py_ssize_t, 55)  # gpi-predictor: psi_rest
PRED = cython.declare(cython.Py_ssize_t, 58)  # gpi-predictor: the [theta, w] it expects at tick k + d
START = cython.declare(cython.Py_ssize_t, 64)  # gpi-predictor: [theta_hat, w_hat, psi_rest] (9)
ANCHOR = cython.declare(cython.Py_ssize_t, 73)  # where each joint last moved: its angle (3), then the volts then (3)
PAYLOAD = cython.declare(cython.Py_ssize_t, 79)  # gpi-predictor: the estimated added payload [kg] (1)
FRICTION = cython.declare(cython.Py_ssize_t, 80)  # gpi-predictor: the estimated friction scale error (1)
CLAMP_NOW = cython.declare(cython.Py_ssize_t, 81)  # gpi-predictor: 1.0 when this tick held an estimate at a bound
N_X = cython.declare(cython.Py_ssize_t, 82)
#: the estimate's telemetry (payload, friction scale error, held at a bound this tick) where no estimate is made
NOT_ESTIMATED = cython.declare(cython.double, float("nan"))
# the integer state, by index into Loop.n: DAC codes, unwrapped counter totals, ticks done, the latched fault's
# status, the joint a failed check names, the ticks each joint's command has been away from its anchor's volts
CODES = cython.declare(cython.Py_ssize_t, 0)
TOTALS = cython.declare(cython.Py_ssize_t, 3)
TICK = cython.declare(cython.Py_ssize_t, 6)
FAULT = cython.declare(cython.Py_ssize_t, 7)
BAD_JOINT = cython.declare(cython.Py_ssize_t, 8)
STILL = cython.declare(cython.Py_ssize_t, 9)
CLAMPED = cython.declare(cython.Py_ssize_t, 12)  # gpi-predictor: ticks an estimate of its was held at a bound
N_N = cython.declare(cython.Py_ssize_t, 13)
#: where each part of the state starts in Loop.xs (floats) and Loop.ns (integers)
X_INDEX: dict[str, int] = {"theta_meas": THETA, "theta_prev": PREV, "y0": Y0, "theta_hat": HAT, "omega_hat": OMEGA_HAT,
                           "psi_now": PSI_NOW, "psi_pred": PSI_PRED, "v_cmd": V_CMD, "v_applied": V_APP,
                           "theta_f": TH_F, "omega_f": OM_F, "velocity": VEL, "bad": BAD, "predicted": PRED,
                           "anchor": ANCHOR, "payload": PAYLOAD, "friction": FRICTION,
                           "estimate": PAYLOAD}  # the three floats from PAYLOAD: payload, friction, CLAMP_NOW
N_INDEX: dict[str, int] = {"codes": CODES, "totals": TOTALS, "tick": TICK, "fault": FAULT, "bad_joint": BAD_JOINT,
                           "still": STILL, "estimate_clamped": CLAMPED}
#: gpi-predictor's input-map slot of one tick: M (9), M^-1 (9), offset (3), w* (3), and with the estimation
#: dM/dm (9), d bias/dm (3), the payload estimate it was made with (1), the nominal friction torque (3) and the
#: friction estimate it was made with (1)
SLOT = cython.declare(cython.Py_ssize_t, 41)
#: the reference columns gpi-predictor reads: M, M^-1, offset (21); with the estimation dM/dm, d bias/dm and the
#: nominal friction torque (15)
MAX_COLS = 36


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


@cython.cfunc
def _inverse3(a: cython.double[:], src: cython.Py_ssize_t, dst: cython.Py_ssize_t) -> cython.void:
    """a[dst:dst + 9] = the inverse of the 3 x 3 matrix a[src:src + 9] (by rows), by its adjugate."""
    m00: cython.double = a[src]
    m01: cython.double = a[src + 1]
    m02: cython.double = a[src + 2]
    m10: cython.double = a[src + 3]
    m11: cython.double = a[src + 4]
    m12: cython.double = a[src + 5]
    m20: cython.double = a[src + 6]
    m21: cython.double = a[src + 7]
    m22: cython.double = a[src + 8]
    c00: cython.double = m11 * m22 - m12 * m21
    c01: cython.double = m12 * m20 - m10 * m22
    c02: cython.double = m10 * m21 - m11 * m20
    inv: cython.double = 1.0 / (m00 * c00 + m01 * c01 + m02 * c02)
    a[dst] = c00 * inv
    a[dst + 1] = (m02 * m21 - m01 * m22) * inv
    a[dst + 2] = (m01 * m12 - m02 * m11) * inv
    a[dst + 3] = c01 * inv
    a[dst + 4] = (m00 * m22 - m02 * m20) * inv
    a[dst + 5] = (m02 * m10 - m00 * m12) * inv
    a[dst + 6] = c02 * inv
    a[dst + 7] = (m01 * m20 - m00 * m21) * inv
    a[dst + 8] = (m00 * m11 - m01 * m10) * inv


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
    th0: cython.double[:]  # the start pose [rad]
    cols: cython.double[:]  # the reference columns of the row a law reads (MAX_COLS at most)
    # the reference table's arrays, when the whole run is one chunk of it (attach_reference)
    ref_th: cython.double[:, :]
    ref_w: cython.double[:, :]
    ref_a: cython.double[:, :]
    ref_c: cython.double[:, :]
    ref_rows: cython.Py_ssize_t
    ref_ahead: cython.Py_ssize_t
    ref_rate: cython.Py_ssize_t  # -1: the law reads no rate ahead
    ref_cols: cython.bint
    # gpi-predictor
    pc: cython.double[:]  # its constants (set_predictor)
    m_const: cython.double[:]
    maps: cython.double[:]  # the input map of ticks k .. k + d by tick mod d + 1 (SLOT floats each)
    u_ring: cython.double[:]  # the applied accelerations of ticks k .. k + d
    wbuf: cython.double[:]  # those plus A w*, twice over (the horizon is one slice)
    fwd: cython.double[:]  # the Smith form's forward model of ticks k + 1 .. k + d (6 each)
    work6: cython.double[:]
    const_map: cython.bint
    # on-line payload estimation (recursive least squares with forgetting, projected onto its bounds)
    est_on: cython.bint
    est_lambda: cython.double
    est_lo: cython.double
    est_hi: cython.double
    est_info0: cython.double
    est_start: cython.Py_ssize_t  # the first tick it updates at
    est_friction: cython.bint  # the friction scale too
    est_flo: cython.double
    est_fhi: cython.double
    # the information matrix of (payload, friction scale): [[i_mm, i_mf], [i_mf, i_ff]]
    i_mm: cython.double
    i_mf: cython.double
    i_ff: cython.double
    smith: cython.bint
    H: cython.Py_ssize_t
    kt: cython.double
    pk0: cython.double
    pk1: cython.double
    gains: cython.double[:]  # k0 (3), k1 (3), b0 (3) per joint
    alpha: cython.double
    # the stuck-encoder check (set_stuck; stuck_ticks 0: off)
    stuck_effort: cython.double
    stuck_motion: cython.double
    stuck_ticks: cython.longlong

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
        self.th0 = array.array("d", theta_start)
        self.cols = array.array("d", [0.0] * MAX_COLS)
        self.gains = array.array("d", list(k0) + list(k1) + list(b0))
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
        for i in range(3):
            self.x[PAYLOAD + i] = NOT_ESTIMATED
        for i in range(N_N):
            self.n[i] = 0
        for i in range(3 * (self.d + 1)):
            self.hist_v[i] = 0.0
        th: cython.double[:] = self.th0
        for i in range(3):
            self.x[THETA + i] = th[i]
            self.x[PREV + i] = th[i]
            self.x[HAT + i] = th[i]
            self.x[TH_F + i] = th[i]
            self.x[ANCHOR + i] = th[i]
            self.n[TOTALS + i] = self.preload
        j: cython.Py_ssize_t
        for i in range(self.d + 1):
            for j in range(3):
                self.hist_f[6 * i + j] = th[j]
                self.hist_f[6 * i + 3 + j] = 0.0

    @cython.ccall
    def set_stuck(self, effort: cython.double, motion: cython.double, ticks: cython.longlong) -> cython.void:
        """The stuck-encoder check: a joint whose applied volts have stayed at least ``effort`` [V] away from those
        of the tick it last moved by more than ``motion`` [rad], for ``ticks`` ticks in a row, latches STUCK
        (ticks 0: off)."""
        self.stuck_effort, self.stuck_motion, self.stuck_ticks = effort, motion, ticks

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
        th: cython.double[:] = self.th0
        return (th[0] + (n[TOTALS] - self.preload) * self.scale, th[1] + (n[TOTALS + 1] - self.preload) * self.scale,
                th[2] + (n[TOTALS + 2] - self.preload) * self.scale)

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
        """Why a measurement cannot be trusted (NON_FINITE, STEP, LIMIT, STUCK; the joint and value kept), or OK."""
        x: cython.double[:] = self.x
        if not (_finite(t0) and _finite(t1) and _finite(t2)):
            return NON_FINITE
        x[SCRATCH], x[SCRATCH + 1], x[SCRATCH + 2] = t0, t1, t2
        j: cython.Py_ssize_t
        t: cython.double
        step: cython.double
        for j in range(3):
            t = x[SCRATCH + j]
            step = abs(t - x[PREV + j])
            if k and step > self.max_step:
                self.n[BAD_JOINT], x[BAD] = j, step
                return STEP
            if not self.lo <= t <= self.hi:
                self.n[BAD_JOINT], x[BAD] = j, t
                return LIMIT
        if self.stuck_ticks > 0:
            return self._stuck(k)
        return OK

    @cython.cfunc
    def _stuck(self, k: cython.longlong) -> cython.int:
        """STUCK when a joint's command has moved (the volts applied last tick, against those of the tick the
        joint last moved, or of the first command: what holds the arm where it starts) for stuck_ticks ticks
        without the joint moving; the joint and the volts moved kept."""
        x: cython.double[:] = self.x
        n: cython.longlong[:] = self.n
        j: cython.Py_ssize_t
        for j in range(3):
            if k <= 1 or abs(x[SCRATCH + j] - x[ANCHOR + j]) > self.stuck_motion:
                x[ANCHOR + j], x[ANCHOR + 3 + j], n[STILL + j] = x[SCRATCH + j], x[V_APP + j], 0
            elif abs(x[V_APP + j] - x[ANCHOR + 3 + j]) >= self.stuck_effort:
                n[STILL + j] += 1
                if n[STILL + j] >= self.stuck_ticks:
                    self.n[BAD_JOINT], x[BAD] = j, x[V_APP + j] - x[ANCHOR + 3 + j]
                    return STUCK
            else:
                n[STILL + j] = 0
        return OK

    @cython.ccall
    def trip(self, status: cython.int) -> cython.bint:
        """Latch a fault found outside the loop (status FAULTED); False when one is latched already."""
        if self.n[FAULT] != OK:
            return False
        self.n[FAULT] = status
        return True

    @cython.ccall
    def fail(self, status: cython.int) -> cython.void:
        """Latch ``status`` now, in the middle of a tick (a law in Python that failed): this tick's output is 0 V."""
        self.n[FAULT] = status
        self._zero()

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
            self.fail(OUTPUT)
            x[V_CMD], x[V_CMD + 1], x[V_CMD + 2] = v0, v1, v2  # the command stays on record: telemetry, the reason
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
        elif self.law == PREDICTOR:
            self._predictor_applied()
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
    def tick(self, t0: cython.double, t1: cython.double, t2: cython.double, row: tuple, cols: object,
             ahead: object) -> cython.int:
        """A whole tick of the built-in law: :meth:`measure`, the law, :meth:`output`, :meth:`advance`. ``row``: the
        reference row the law reads ((angle, rate, acceleration, ...) triples; tick k + d for gpi-predictor and for
        gpi-smith with preview, else k); ``cols``: the table's columns of that row (pd's gravity feed-forward [V],
        gpi-predictor's input map), or None; ``ahead``: gpi-predictor's reference rate where its estimate is (tick
        k + 1, k without delay), or None. Returns the status of :meth:`measure` or :meth:`output`."""
        st: cython.int = self.measure(t0, t1, t2)
        if st != OK:
            return st
        self._load(row, cols, ahead)
        return self._law()

    @cython.ccall
    def attach_reference(self, th: cython.double[:, :], w: cython.double[:, :], a: cython.double[:, :], cols: object,
                         rows: cython.Py_ssize_t, ahead: cython.Py_ssize_t, rate: cython.Py_ssize_t) -> cython.void:
        """The reference rows of the whole run as arrays (n, 3) [rad, rad/s, rad/s^2] and their columns (n, m) or None,
        rows past ``rows`` repeating the last: :meth:`tick_table` then reads row k + ``ahead``, the columns of it, and
        the rate of row k + ``rate`` (-1: none), as :meth:`tick` is given them."""
        self.ref_th, self.ref_w, self.ref_a, self.ref_rows = th, w, a, rows
        self.ref_ahead, self.ref_rate, self.ref_cols = ahead, rate, cols is not None
        if cols is not None:
            self.ref_c = cols

    @cython.ccall
    def tick_table(self, t0: cython.double, t1: cython.double, t2: cython.double) -> cython.int:
        """:meth:`tick` with the reference read from the attached arrays (:meth:`attach_reference`)."""
        x: cython.double[:] = self.x
        last: cython.Py_ssize_t = self.ref_rows - 1
        k: cython.Py_ssize_t = self.n[TICK]
        i: cython.Py_ssize_t = min(k + self.ref_ahead, last)
        j: cython.Py_ssize_t
        st: cython.int = self.measure(t0, t1, t2)
        if st != OK:
            return st
        for j in range(3):
            x[SCRATCH + j], x[SCRATCH + 3 + j], x[SCRATCH + 6 + j] = self.ref_th[i, j], self.ref_w[i, j], self.ref_a[i, j]
        if self.ref_cols:
            for j in range(self.ref_c.shape[1]):
                self.cols[j] = self.ref_c[i, j]
        if self.ref_rate >= 0:
            i = min(k + self.ref_rate, last)
            x[AHEAD], x[AHEAD + 1], x[AHEAD + 2] = self.ref_w[i, 0], self.ref_w[i, 1], self.ref_w[i, 2]
        return self._law()

    @cython.ccall
    def tick_counts(self, c0: cython.longlong, c1: cython.longlong, c2: cython.longlong) -> cython.int:
        """:meth:`tick_table` from the raw encoder counters (:meth:`angles`)."""
        t0, t1, t2 = self.angles(c0, c1, c2)
        return self.tick_table(t0, t1, t2)

    @cython.cfunc
    def _law(self) -> cython.int:
        """The built-in law on the loaded reference, then :meth:`advance`."""
        st: cython.int
        if self.law == GPI_SMITH:
            st = self._gpi_smith()
        elif self.law == ADRC:
            st = self._adrc()
        elif self.law == PD:
            st = self._pd()
        else:
            st = self._predictor()
        if st == OK:
            self.advance()
        return st

    @cython.cfunc
    def _load(self, row: tuple, cols: object, ahead: object) -> cython.void:
        """The reference row into the scratch slots (angle, rate, acceleration), its columns into ``cols``."""
        x: cython.double[:] = self.x
        i: cython.Py_ssize_t
        part: tuple
        for i in range(3):
            part = row[i]
            x[SCRATCH + 3 * i], x[SCRATCH + 3 * i + 1], x[SCRATCH + 3 * i + 2] = part[0], part[1], part[2]
        if cols is not None:
            for i in range(len(cols)):
                self.cols[i] = cols[i]
        if ahead is not None:
            x[AHEAD], x[AHEAD + 1], x[AHEAD + 2] = ahead[0], ahead[1], ahead[2]

    @cython.cfunc
    def _joint(self, j: cython.Py_ssize_t, e: cython.double, ed: cython.double, a: cython.double, psi: cython.double) -> cython.double:
        """(a - psi - k1 e' - k0 e) / b0 for joint j."""
        g: cython.double[:] = self.gains
        return (a - psi - g[3 + j] * ed - g[j] * e) / g[6 + j]

    @cython.cfunc
    def _gpi_smith(self) -> cython.int:
        """The paper's law (eqs. 9/23): psi_hat(t + T) by Taylor, e = e_f + e_rr against the forward model."""
        x: cython.double[:] = self.x
        xo: cython.double[:] = self.xo
        s: cython.Py_ssize_t = self.size
        k: cython.Py_ssize_t = self.n[TICK] - 1
        old: cython.Py_ssize_t = 6 * ((k - self.d) % (self.d + 1))
        R: cython.Py_ssize_t = SCRATCH  # the reference row: angle, rate, acceleration
        V: cython.Py_ssize_t = SCRATCH + 9  # the volts and psi_hat of each joint
        j: cython.Py_ssize_t
        i: cython.Py_ssize_t
        p: cython.double
        e: cython.double
        ed: cython.double
        for j in range(3):
            p = 0.0
            for i in range(s - 3):
                p += xo[j * s + 3 + i] * self.weights[i]
            e = x[TH_F + j] - x[R + j] + x[HAT + j] - self.hist_f[old + j]
            ed = x[OM_F + j] - x[R + 3 + j] + x[OMEGA_HAT + j] - self.hist_f[old + 3 + j]
            x[V + j] = self._joint(j, e, ed, x[R + 6 + j], p)
            x[V + 3 + j] = p
        return self.output(x[V], x[V + 1], x[V + 2], x[V + 3], x[V + 4], x[V + 5])

    @cython.cfunc
    def _forward(self, k: cython.Py_ssize_t) -> cython.void:
        """gpi-smith's forward model over [k, k + 1]: exact ZOH of theta_f'' = b0 v_applied + psi_hat(t + T)."""
        x: cython.double[:] = self.x
        Ts: cython.double = self.Ts
        hs: cython.double = 0.5 * Ts * Ts
        g: cython.double[:] = self.gains
        j: cython.Py_ssize_t
        a: cython.double
        for j in range(3):
            a = g[6 + j] * x[V_APP + j] + x[PSI_PRED + j]
            x[TH_F + j] = x[TH_F + j] + (Ts * x[OM_F + j] + hs * a)
            x[OM_F + j] = x[OM_F + j] + Ts * a
        i: cython.Py_ssize_t = 6 * ((k + 1) % (self.d + 1))
        self.hist_f[i], self.hist_f[i + 1], self.hist_f[i + 2] = x[TH_F], x[TH_F + 1], x[TH_F + 2]
        self.hist_f[i + 3], self.hist_f[i + 4], self.hist_f[i + 5] = x[OM_F], x[OM_F + 1], x[OM_F + 2]

    @cython.cfunc
    def _adrc(self) -> cython.int:
        """The same observer and law on the estimated state: no predictor, no Smith structure."""
        x: cython.double[:] = self.x
        R: cython.Py_ssize_t = SCRATCH
        return self.output(self._joint(0, x[HAT] - x[R], x[OMEGA_HAT] - x[R + 3], x[R + 6], x[PSI_NOW]),
                           self._joint(1, x[HAT + 1] - x[R + 1], x[OMEGA_HAT + 1] - x[R + 4], x[R + 7], x[PSI_NOW + 1]),
                           self._joint(2, x[HAT + 2] - x[R + 2], x[OMEGA_HAT + 2] - x[R + 5], x[R + 8], x[PSI_NOW + 2]),
                           x[PSI_NOW], x[PSI_NOW + 1], x[PSI_NOW + 2])

    @cython.cfunc
    def _pd(self) -> cython.int:
        """PD on the measured error, dirty-derivative velocity, plus the gravity feed-forward (the columns) [V]."""
        x: cython.double[:] = self.x
        g: cython.double[:] = self.cols
        R: cython.Py_ssize_t = SCRATCH
        k: cython.longlong = self.n[TICK] - 1
        j: cython.Py_ssize_t
        if k:
            for j in range(3):
                x[VEL + j] = x[VEL + j] + self.alpha * ((x[THETA + j] - x[PREV + j]) / self.Ts - x[VEL + j])
        return self.output(g[0] + self._joint(0, x[THETA] - x[R], x[VEL] - x[R + 3], x[R + 6], 0.0),
                           g[1] + self._joint(1, x[THETA + 1] - x[R + 1], x[VEL + 1] - x[R + 4], x[R + 7], 0.0),
                           g[2] + self._joint(2, x[THETA + 2] - x[R + 2], x[VEL + 2] - x[R + 5], x[R + 8], 0.0),
                           x[PSI_NOW], x[PSI_NOW + 1], x[PSI_NOW + 2])

    # -- gpi-predictor (controller.predictor; the design and its steps are described there) ---------------------
    @cython.ccall
    def set_predictor(self, consts: object, observer: tuple, smith: cython.bint, H: cython.Py_ssize_t,
                      kt: cython.double, k0: cython.double, k1: cython.double, m_const: object,
                      estimate: object = None) -> cython.void:
        """gpi-predictor's constants: ``consts`` = A (9), a (3), A_off (9), Phi (36), Gamma (18), PS (54), K (18 H) by
        rows; its own observer's arrays; the Smith form or the re-anchored one; the horizon H = d - 1; kt [N m/V];
        its gains; ``m_const``: a constant input map (M, M^-1: 18 floats) or None (the reference columns');
        ``estimate``: (forgetting factor per tick, lowest and highest added payload [kg], the prior's information,
        the first tick to update at, whether to estimate the friction scale too, its lowest and highest error) to
        estimate on line (the reference columns then carry dM/dm, d bias/dm and the nominal friction torque), or
        None."""
        self.est_on = estimate is not None
        (self.est_lambda, self.est_lo, self.est_hi, self.est_info0, self.est_start, self.est_friction, self.est_flo,
         self.est_fhi) = estimate if estimate is not None else (1.0, 0.0, 0.0, 0.0, 0, False, 0.0, 0.0)
        self.pc = consts
        self.phi, self.gu, self.gy, self.xo, self.work, self.size = observer
        self.smith, self.H, self.kt, self.pk0, self.pk1 = smith, H, kt, k0, k1
        self.const_map = m_const is not None
        if m_const is not None:
            self.m_const = m_const
        R: cython.Py_ssize_t = self.d + 1
        self.maps = array.array("d", [0.0] * (SLOT * R))
        self.u_ring = array.array("d", [0.0] * (3 * R))
        self.wbuf = array.array("d", [0.0] * (6 * R))
        self.fwd = array.array("d", [0.0] * (6 * R))
        self.work6 = array.array("d", [0.0] * 6)

    @cython.ccall
    def predictor_reset(self) -> cython.void:
        """At rest: no applied accelerations, the forward model at the start pose (then :meth:`predictor_prime`)."""
        i: cython.Py_ssize_t
        R: cython.Py_ssize_t = self.d + 1
        for i in range(3 * R):
            self.u_ring[i] = 0.0
        for i in range(6 * R):
            self.wbuf[i] = 0.0
            self.fwd[i] = self.th0[i % 6] if i % 6 < 3 else 0.0
        for i in range(9):
            self.x[PRED + i] = 0.0
        for i in range(3):
            self.x[PRED + i] = self.th0[i]
        for i in range(3):
            self.x[PAYLOAD + i] = 0.0 if self.est_on else NOT_ESTIMATED
        if not self.est_friction:
            self.x[FRICTION] = NOT_ESTIMATED
        self.n[CLAMPED] = 0
        self.i_mm, self.i_mf, self.i_ff = self.est_info0, 0.0, self.est_info0

    @cython.ccall
    def predictor_prime(self, j: cython.Py_ssize_t, row: tuple, cols: object) -> cython.void:
        """Tick j < d of the start: the FIFO's zero volts act then; their input map from the reference row j and its
        columns, what they do as the nominal model sees it, and the forward model one sample on."""
        self._load(row, cols, None)
        self._map(j)
        self._store(j, 0.0, 0.0, 0.0)
        R: cython.Py_ssize_t = self.d + 1
        self._phi_gam(6 * ((j + 1) % R), 6 * (j % R), 0.0, 0.0, 0.0)

    @cython.cfunc
    def _map(self, k: cython.Py_ssize_t) -> cython.void:
        """The input map of tick k into its ring slot: M, M^-1 (constant or the loaded columns), the volts offset, w*;
        with payload estimation, M + m dM/dm and its inverse, the offset + m d bias/dm / kt for the estimate m now,
        and dM/dm, d bias/dm and m (what the estimate's update at tick k reads)."""
        o: cython.Py_ssize_t = SLOT * (k % (self.d + 1))
        i: cython.Py_ssize_t
        mp: cython.double[:] = self.maps
        c: cython.double[:] = self.cols
        m: cython.double = self.x[PAYLOAD]
        f: cython.double = self.x[FRICTION] if self.est_friction else 0.0
        if self.est_on:
            for i in range(9):
                mp[o + i] = c[i] + m * c[21 + i]
                mp[o + 24 + i] = c[21 + i]
            for i in range(3):
                mp[o + 18 + i] = c[18 + i] + (m * c[30 + i] + f * c[33 + i]) / self.kt
                mp[o + 33 + i] = c[30 + i]
                mp[o + 37 + i] = c[33 + i]
            mp[o + 36] = m
            mp[o + 40] = f
            _inverse3(mp, o, o + 9)
        else:
            for i in range(18):
                mp[o + i] = self.m_const[i] if self.const_map else c[i]
            for i in range(3):
                mp[o + 18 + i] = c[18 + i]
        for i in range(3):
            mp[o + 21 + i] = self.x[SCRATCH + 3 + i]

    @cython.cfunc
    def _estimate(self, k: cython.Py_ssize_t) -> cython.void:
        """The payload (and friction scale) estimate after tick k's observer update. A payload m and a friction scale
        error f that the map of tick k (made with m_k, f_k) lacks give psi_rest = phi_m (m - m_k) + phi_f (f - f_k),
        phi_m = -M^-1 (dM/dm u + d bias/dm) with u tick k's applied acceleration, phi_f = -M^-1 tau_fric(w*); so
        y = psi_rest + phi_m m_k + phi_f f_k = phi_m m + phi_f f, solved by recursive least squares with forgetting
        and a prior of 0 that forgetting never forgets (its information is added back each tick), each estimate held
        inside its bounds (each tick one is held there is counted)."""
        if k < self.est_start:
            return
        o: cython.Py_ssize_t = SLOT * (k % (self.d + 1))
        mp: cython.double[:] = self.maps
        x: cython.double[:] = self.x
        u: cython.Py_ssize_t = 3 * (k % (self.d + 1))
        g0: cython.double = mp[o + 24] * self.u_ring[u] + mp[o + 25] * self.u_ring[u + 1] + mp[o + 26] * self.u_ring[u + 2] + mp[o + 33]
        g1: cython.double = mp[o + 27] * self.u_ring[u] + mp[o + 28] * self.u_ring[u + 1] + mp[o + 29] * self.u_ring[u + 2] + mp[o + 34]
        g2: cython.double = mp[o + 30] * self.u_ring[u] + mp[o + 31] * self.u_ring[u + 1] + mp[o + 32] * self.u_ring[u + 2] + mp[o + 35]
        p0: cython.double = -(mp[o + 9] * g0 + mp[o + 10] * g1 + mp[o + 11] * g2)
        p1: cython.double = -(mp[o + 12] * g0 + mp[o + 13] * g1 + mp[o + 14] * g2)
        p2: cython.double = -(mp[o + 15] * g0 + mp[o + 16] * g1 + mp[o + 17] * g2)
        q0: cython.double = 0.0
        q1: cython.double = 0.0
        q2: cython.double = 0.0
        if self.est_friction:
            q0 = -(mp[o + 9] * mp[o + 37] + mp[o + 10] * mp[o + 38] + mp[o + 11] * mp[o + 39])
            q1 = -(mp[o + 12] * mp[o + 37] + mp[o + 13] * mp[o + 38] + mp[o + 14] * mp[o + 39])
            q2 = -(mp[o + 15] * mp[o + 37] + mp[o + 16] * mp[o + 38] + mp[o + 17] * mp[o + 39])
        m: cython.double = x[PAYLOAD]
        f: cython.double = x[FRICTION] if self.est_friction else 0.0
        dm: cython.double = mp[o + 36] - m
        df: cython.double = mp[o + 40] - f
        lam: cython.double = self.est_lambda
        prior: cython.double = (1.0 - lam) * self.est_info0
        self.i_mm = lam * self.i_mm + p0 * p0 + p1 * p1 + p2 * p2 + prior
        self.i_mf = lam * self.i_mf + p0 * q0 + p1 * q1 + p2 * q2
        self.i_ff = lam * self.i_ff + q0 * q0 + q1 * q1 + q2 * q2 + prior
        # the residual of y against phi_m m + phi_f f, its gradient, less the prior's pull towards 0
        r0: cython.double = x[REST] + p0 * dm + q0 * df
        r1: cython.double = x[REST + 1] + p1 * dm + q1 * df
        r2: cython.double = x[REST + 2] + p2 * dm + q2 * df
        b_m: cython.double = p0 * r0 + p1 * r1 + p2 * r2 - prior * m
        b_f: cython.double = q0 * r0 + q1 * r1 + q2 * r2 - prior * f
        det: cython.double = self.i_mm * self.i_ff - self.i_mf * self.i_mf
        m = m + (self.i_ff * b_m - self.i_mf * b_f) / det
        f = f + (self.i_mm * b_f - self.i_mf * b_m) / det
        if m < self.est_lo or m > self.est_hi or f < self.est_flo or f > self.est_fhi:
            m = min(max(m, self.est_lo), self.est_hi)
            f = min(max(f, self.est_flo), self.est_fhi)
            self.n[CLAMPED] += 1
            x[CLAMP_NOW] = 1.0
        else:
            x[CLAMP_NOW] = 0.0
        x[PAYLOAD] = m
        if self.est_friction:
            x[FRICTION] = f

    @cython.cfunc
    def _store(self, k: cython.Py_ssize_t, v0: cython.double, v1: cython.double, v2: cython.double) -> cython.void:
        """The acceleration the nominal model gives for the volts v applied at tick k, and it plus A w* (twice)."""
        R: cython.Py_ssize_t = self.d + 1
        i: cython.Py_ssize_t = k % R
        m: cython.Py_ssize_t = SLOT * i
        c: cython.double[:] = self.pc
        kt: cython.double = self.kt
        t0: cython.double = kt * (v0 - self.maps[m + 18])
        t1: cython.double = kt * (v1 - self.maps[m + 19])
        t2: cython.double = kt * (v2 - self.maps[m + 20])
        j: cython.Py_ssize_t
        u: cython.double
        w0: cython.double = self.maps[m + 21]
        w1: cython.double = self.maps[m + 22]
        w2: cython.double = self.maps[m + 23]
        for j in range(3):
            u = self.maps[m + 9 + 3 * j] * t0 + self.maps[m + 10 + 3 * j] * t1 + self.maps[m + 11 + 3 * j] * t2
            self.u_ring[3 * i + j] = u
            u = u + c[3 * j] * w0 + c[3 * j + 1] * w1 + c[3 * j + 2] * w2  # + A w*
            self.wbuf[3 * i + j] = u
            self.wbuf[3 * (i + R) + j] = u

    @cython.cfunc
    def _phi_gam(self, to: cython.Py_ssize_t, frm: cython.Py_ssize_t, p0: cython.double, p1: cython.double,
                 p2: cython.double) -> cython.void:
        """fwd[to] = Phi fwd[frm] + Gamma (wbuf of that tick + psi_rest p): the model over one sample."""
        c: cython.double[:] = self.pc
        w: cython.Py_ssize_t = frm // 2  # the slot's index in wbuf (3 a slot, fwd has 6)
        r: cython.Py_ssize_t
        q: cython.Py_ssize_t
        s: cython.double
        g: cython.double
        u0: cython.double = self.wbuf[w] + p0
        u1: cython.double = self.wbuf[w + 1] + p1
        u2: cython.double = self.wbuf[w + 2] + p2
        for r in range(6):
            s = 0.0
            for q in range(6):
                s += c[21 + 6 * r + q] * self.fwd[frm + q]
            g = c[57 + 3 * r] * u0 + c[58 + 3 * r] * u1 + c[59 + 3 * r] * u2
            self.work6[r] = s + g
        for r in range(6):
            self.fwd[to + r] = self.work6[r]

    @cython.cfunc
    def _predictor_observer(self, k: cython.Py_ssize_t) -> cython.void:
        """The law's own observer from tick k to k + 1: the input applied over [k, k + 1] (plus a w*) and y0_k."""
        i: cython.Py_ssize_t = k % (self.d + 1)
        c: cython.double[:] = self.pc
        inp: cython.double[:] = self.obs_in
        j: cython.Py_ssize_t
        for j in range(3):
            inp[j] = self.u_ring[3 * i + j] + c[9 + j] * self.maps[SLOT * i + 21 + j]
            inp[3 + j] = self.x[Y0 + j]
        observer_step(self.phi, self.gu, self.gy, self.xo, inp, self.work, 3, self.size)

    @cython.cfunc
    def _predictor(self) -> cython.int:
        """gpi-predictor's volts for tick k: its observer with the newest measurement, the state predicted to
        k + d, the decoupling input map with model feed-forward."""
        x: cython.double[:] = self.x
        c: cython.double[:] = self.pc
        xo: cython.double[:] = self.xo
        d: cython.Py_ssize_t = self.d
        R: cython.Py_ssize_t = d + 1
        N: cython.Py_ssize_t = self.size
        k: cython.Py_ssize_t = self.n[TICK] - 1
        j: cython.Py_ssize_t
        i: cython.Py_ssize_t
        if d:
            self._predictor_observer(k)  # the newest measurement first; the prediction starts at k + 1
        for j in range(3):  # the estimate, for the telemetry: after its update
            x[HAT + j], x[OMEGA_HAT + j], x[PSI_NOW + j] = xo[j * N + 1], xo[j * N + 2], xo[j * N + 3]
        e0: cython.double = x[OMEGA_HAT] - x[AHEAD]
        e1: cython.double = x[OMEGA_HAT + 1] - x[AHEAD + 1]
        e2: cython.double = x[OMEGA_HAT + 2] - x[AHEAD + 2]
        for j in range(3):  # psi_rest = z1 + (A - diag a)(w_hat - w*)
            x[REST + j] = xo[j * N + 3] + c[12 + 3 * j] * e0 + c[13 + 3 * j] * e1 + c[14 + 3 * j] * e2
        if self.est_on:
            self._estimate(k)
        s: cython.double
        q: cython.Py_ssize_t
        if self.smith and d:  # the forward model at k + d, plus the estimate's error against it at k + 1
            now: cython.Py_ssize_t = 6 * ((k + 1) % R)
            far: cython.Py_ssize_t = 6 * ((k + d) % R)
            for i in range(6):
                x[PRED + i] = self.fwd[far + i] + (x[HAT + i] if i < 3 else x[OMEGA_HAT + i - 3]) - self.fwd[now + i]
        elif self.H:  # [Phi^H | sum of the kernels] [theta_hat, w_hat, psi_rest] + K (the inputs already sent)
            for i in range(3):
                x[START + i], x[START + 3 + i], x[START + 6 + i] = x[HAT + i], x[OMEGA_HAT + i], x[REST + i]
            w: cython.Py_ssize_t = 3 * ((k + 1) % R)
            for i in range(6):
                s = 0.0
                for q in range(9):
                    s += c[75 + 9 * i + q] * x[START + q]
                g: cython.double = 0.0
                for q in range(3 * self.H):
                    g += c[129 + 3 * self.H * i + q] * self.wbuf[w + q]
                x[PRED + i] = s + g
        else:
            for i in range(3):
                x[PRED + i], x[PRED + 3 + i] = x[HAT + i], x[OMEGA_HAT + i]
        self._map(k + d)
        m: cython.Py_ssize_t = SLOT * ((k + d) % R)
        Rw: cython.Py_ssize_t = SCRATCH  # the reference row of k + d: angle, rate, acceleration
        f0: cython.double = x[PRED + 3] - x[Rw + 3]
        f1: cython.double = x[PRED + 4] - x[Rw + 4]
        f2: cython.double = x[PRED + 5] - x[Rw + 5]
        U: cython.Py_ssize_t = SCRATCH + 9  # u (3), psi_p (3)
        for j in range(3):
            x[U + 3 + j] = x[REST + j] - (c[3 * j] * f0 + c[3 * j + 1] * f1 + c[3 * j + 2] * f2)
            x[U + j] = (x[Rw + 6 + j] - x[U + 3 + j] - self.pk1 * (x[PRED + 3 + j] - x[Rw + 3 + j])
                        - self.pk0 * (x[PRED + j] - x[Rw + j]))
        kt: cython.double = self.kt
        v0: cython.double = self.maps[m + 18] + (self.maps[m] * x[U] + self.maps[m + 1] * x[U + 1] + self.maps[m + 2] * x[U + 2]) / kt
        v1: cython.double = self.maps[m + 19] + (self.maps[m + 3] * x[U] + self.maps[m + 4] * x[U + 1] + self.maps[m + 5] * x[U + 2]) / kt
        v2: cython.double = self.maps[m + 20] + (self.maps[m + 6] * x[U] + self.maps[m + 7] * x[U + 1] + self.maps[m + 8] * x[U + 2]) / kt
        return self.output(v0, v1, v2, x[U + 3], x[U + 4], x[U + 5])

    @cython.cfunc
    def _predictor_applied(self) -> cython.void:
        """After tick k's command: what it will do at k + d, the forward model one sample on (Smith form), and
        without delay the observer over [k, k + 1]."""
        x: cython.double[:] = self.x
        d: cython.Py_ssize_t = self.d
        k: cython.Py_ssize_t = self.n[TICK] - 1
        R: cython.Py_ssize_t = d + 1
        self._store(k + d, x[V_APP], x[V_APP + 1], x[V_APP + 2])
        if self.smith and d:
            self._phi_gam(6 * ((k + d + 1) % R), 6 * ((k + d) % R), x[REST], x[REST + 1], x[REST + 2])
        if not d:
            self._predictor_observer(k)

    @cython.ccall
    def vec(self, i: cython.Py_ssize_t) -> tuple[cython.double, cython.double, cython.double]:
        """The three floats of the state from index i of x (:data:`X_INDEX`)."""
        return self.x[i], self.x[i + 1], self.x[i + 2]

    @cython.ccall
    def codes(self) -> tuple[cython.longlong, cython.longlong, cython.longlong]:
        """The last tick's DAC codes."""
        return self.n[CODES], self.n[CODES + 1], self.n[CODES + 2]
