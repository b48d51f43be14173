"""The virtual rig: delay FIFO, DAC, amplifier, three geared drives, Delta mechanics, encoders.

One call of :meth:`Plant.step_codes` is one sample of the Sensoray loop: the
three DAC codes written at the sample boundary enter the input-delay FIFO, the
codes leaving it drive the amplifiers during the sample, and the encoder
counters at the end of the sample are returned.

Integration: the state is (theta, omega, i, p) per joint. The armature current
is stiff (L/Ra = 0.34 ms) but linear, so each (sub)step uses the exponential
time-differencing RK4 of Cox and Matthews: exact for the linear part
di/dt = -(Ra/L) i, classical RK4 for the mechanics. p is integrated with
p_dot = J theta_dot and then reset to FK(theta) after every sample; the
difference is the constraint drift, which is checked.
"""
from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

from delta_hil.core.daq import DAC, Encoder
from delta_hil.core.dynamics import DeltaDynamics
from delta_hil.core.kinematics import Geometry, UnreachablePoseError
from delta_hil.core.params import Config
from delta_hil.core.run import RunStatus

from .drive import Amplifier, Drive

__all__ = ["Plant", "PlantState", "PlantDiverged"]


class PlantDiverged(RuntimeError):
    """The rig left every physical assembly (singularity, constraint drift or non-finite state)."""


@dataclass(frozen=True)
class PlantState:
    """Snapshot of the true state (SI units)."""

    t: float
    tick: int
    theta: tuple[float, float, float]
    theta_dot: tuple[float, float, float]
    current: tuple[float, float, float]
    p: tuple[float, float, float]
    p_dot: tuple[float, float, float]
    v_applied: tuple[float, float, float]
    codes_applied: tuple[int, int, int]
    fifo: tuple[tuple[int, int, int], ...]
    counts: tuple[int, int, int]
    constraint_drift_m: float


def _etd_coefficients(c: float, h: float) -> tuple[float, float, float, float, float, float]:
    """ETDRK4 scalars (E, E2, Q, f1, f2, f3) for the linear rate c [1/s] and step h [s]."""
    x = c * h
    E, E2 = math.exp(x), math.exp(x / 2)
    Q = (E2 - 1.0) / c
    den = h * h * c**3
    f1 = (-4.0 - x + E * (4.0 - 3.0 * x + x * x)) / den
    f2 = (2.0 + x + E * (-2.0 + x)) / den
    f3 = (-4.0 - 3.0 * x - x * x + E * (4.0 - x)) / den
    return E, E2, Q, f1, f2, f3


def _axpy(a: float, x, b: float, y) -> tuple[float, float, float]:
    """a x + b y for 3-tuples."""
    return (a * x[0] + b * y[0], a * x[1] + b * y[1], a * x[2] + b * y[2])


def _rk4_sum(x, s: float, k1, k2, k3, k4) -> tuple[float, float, float]:
    """x + s (k1 + 2 k2 + 2 k3 + k4) for 3-tuples."""
    return (x[0] + s * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0]), x[1] + s * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1]),
            x[2] + s * (k1[2] + 2.0 * (k2[2] + k3[2]) + k4[2]))


class Plant:
    """The full rig, advanced one sample per call."""

    DRIFT_LIMIT_M = 1e-6  # constraint drift per sample beyond which the state is not trusted

    def __init__(self, config: Config | None = None, start_m: Sequence[float] | None = None) -> None:
        self.config = cfg = config or Config()
        self.drive = Drive(cfg.drive)
        self.amplifier = Amplifier(cfg.amplifier)
        self.dac = DAC(cfg.daq)
        self.encoder = Encoder(cfg.daq, cfg.drive.N)
        self.dynamics = DeltaDynamics(cfg.robot, rotor_inertia=self.drive.rotor_inertia)
        self.geometry: Geometry = self.dynamics.geometry
        self.dt = cfg.timing.sample_time_s
        self.substeps = cfg.timing.substeps
        self.delay_samples = cfg.timing.delay_samples
        self._h = self.dt / self.substeps
        self._etd = _etd_coefficients(self.drive.electrical_pole, self._h)
        self.limits = (math.radians(cfg.safety.joint_min_deg), math.radians(cfg.safety.joint_max_deg))
        self.reset(start_m if start_m is not None else cfg.trajectory.start_m)

    def reset(self, start_m: Sequence[float]) -> None:
        """At rest at pose start_m [m], zero current, FIFO full of zero codes, counters preloaded."""
        self.theta0 = self.geometry.ik(start_m)
        self.theta = self.theta0
        self.omega = (0.0, 0.0, 0.0)
        self.current = (0.0, 0.0, 0.0)
        self.p = self.geometry.fk(self.theta)
        self.p_dot = (0.0, 0.0, 0.0)
        self.tick = 0
        self.fifo: deque[tuple[int, int, int]] = deque([(0, 0, 0)] * self.delay_samples)
        self.codes_applied = (0, 0, 0)
        self.v_applied = (0.0, 0.0, 0.0)
        self.max_drift_m = 0.0
        self.last_drift_m = 0.0
        self.enabled = True
        self.stop_hit = ""
        self.counts = self._read_counters()
        self._ahead: tuple[tuple, tuple] | None = None  # (inputs, result) of integrate_ahead

    def disable(self) -> None:
        """Safe state: the amplifiers' enable line drops, 0 V from now on, the delay FIFO is flushed."""
        self.enabled = False
        self.fifo = deque([(0, 0, 0)] * self.delay_samples)

    def enable(self) -> None:
        """Leave the safe state: codes written from now on reach the motors (after the delay)."""
        self.enabled = True

    @property
    def t(self) -> float:
        """Simulated time [s]."""
        return self.tick * self.dt

    # -- one sample --------------------------------------------------------
    def step_codes(self, codes: Sequence[int]) -> tuple[int, int, int]:
        """Write three DAC codes at the sample boundary, advance one sample, return the counters."""
        if len(codes) != 3:
            raise ValueError(f"expected 3 DAC codes, got {len(codes)}")
        codes = (self.dac.check(codes[0]), self.dac.check(codes[1]), self.dac.check(codes[2]))
        if not self.enabled:
            codes = (0, 0, 0)
        if self.delay_samples:
            self.fifo.append(codes)
            codes = self.fifo.popleft()
        self.codes_applied = codes
        self.v_applied = self._armature_volts(codes)
        inputs = (self.theta, self.omega, self.current, self.p, codes)
        ahead, self._ahead = self._ahead, None
        result, error = ahead[1] if ahead is not None and ahead[0] == inputs else self._sample(inputs)
        self.tick += 1
        self.theta, self.omega, self.current, self.p, p_dot, self.stop_hit, drift = result
        if p_dot is not None:
            self.p_dot = p_dot
        if drift is not None:
            self.last_drift_m = drift
            self.max_drift_m = max(self.max_drift_m, drift)
        if error is not None:
            raise error
        self.counts = self._read_counters()
        return self.counts

    def integrate_ahead(self) -> None:
        """Compute the coming sample now, with the code at the head of the delay FIFO, and keep the result for
        :meth:`step_codes`, which takes it only when its inputs (state and applied code) are still the same.

        With an input delay of at least one sample the command written at a sample boundary does not act in that
        sample, so the plant node computes the sample while it waits for the command (lockstep: the plant's
        integration overlaps the controller's tick instead of following it). It is the same computation on the
        same inputs, so the result is bit for bit what :meth:`step_codes` computes by itself; a disable in between
        (the FIFO flushed) changes the applied code and the sample is computed anew. Without delay the command
        acts at once and there is nothing to compute ahead."""
        if not self.delay_samples:
            return
        inputs = (self.theta, self.omega, self.current, self.p, self.fifo[0])
        self._ahead = (inputs, self._sample(inputs))

    def _armature_volts(self, codes: tuple[int, int, int]) -> tuple[float, float, float]:
        amp, dac = self.amplifier, self.dac
        return amp(dac.volts(codes[0])), amp(dac.volts(codes[1])), amp(dac.volts(codes[2]))

    def _sample(self, inputs: tuple) -> tuple[tuple, PlantDiverged | None]:
        """One sample from (theta, omega, i, p, applied codes), without touching the plant: the new
        (theta, omega, i, p, p_dot, stops hit, constraint drift) and the divergence, if the sample diverged
        (p_dot and drift None where they could not be computed)."""
        th, w, i, p, codes = inputs
        v = self._armature_volts(codes)
        for _ in range(self.substeps):
            th, w, i, p = self._integrate(th, w, i, p, v)
        th, w, hit = self._stops(th, w)
        t = (self.tick + 1) * self.dt
        if not all(math.isfinite(x) for x in th + w + i):
            return (th, w, i, p, None, hit, None), PlantDiverged(f"non-finite state at t = {t:.3f} s")
        try:  # reset p to FK(theta), check the drift (not after a stop moved theta), refresh p_dot
            p_fk = self.geometry.fk(th)
            _, p_dot, _ = self.geometry.velocity_terms(th, w, p_fk)
        except UnreachablePoseError as exc:
            return (th, w, i, p, None, hit, None), PlantDiverged(f"no assembly at t = {t:.3f} s: {exc}")
        drift = max(abs(p_fk[j] - p[j]) for j in range(3)) if not hit else 0.0
        if drift > self.DRIFT_LIMIT_M:
            return (th, w, i, p, p_dot, hit, drift), PlantDiverged(
                f"constraint drift {drift:.2e} m at t = {t:.3f} s (assembly branch lost)")
        return (th, w, i, p_fk, p_dot, hit, drift), None

    def step_checked(self, codes: Sequence[int]) -> tuple[RunStatus, str] | None:
        """:meth:`step_codes`, and how the run ends if this sample ends it: the one rule ``delta-hil sim`` and the
        plant node share. ``diverged``: the integration left every physical assembly; ``limit``: an arm at a
        mechanical stop while the amplifiers are on and the command is not 0 V (an arm that falls onto its stop at
        0 V, after a watchdog trip or a controller fault, is the safe state, not a limit)."""
        try:
            self.step_codes(codes)
        except PlantDiverged as exc:
            return RunStatus.DIVERGED, str(exc)
        if self.stop_hit and self.enabled and any(codes):
            return RunStatus.LIMIT, f"driven into a mechanical stop at t = {self.t:.3f} s: {self.stop_hit}"
        return None

    def _stops(self, th: tuple[float, float, float], w: tuple[float, float, float]) -> tuple[tuple, tuple, str]:
        """Mechanical stops at safety.joint_min_deg / joint_max_deg: inelastic, the joint rests there.

        Returns (theta, omega, what hit: empty when nothing did)."""
        lo, hi = self.limits
        if lo <= th[0] <= hi and lo <= th[1] <= hi and lo <= th[2] <= hi:
            return th, w, ""
        tl, wl = list(th), list(w)
        hit = []
        for j in range(3):
            if tl[j] < lo or tl[j] > hi:
                tl[j] = min(hi, max(lo, tl[j]))
                if (tl[j] == lo and wl[j] < 0) or (tl[j] == hi and wl[j] > 0):
                    hit.append(f"joint {j + 1} at {math.degrees(tl[j]):g} deg ({wl[j]:+.2f} rad/s)")
                    wl[j] = 0.0
        if not hit:
            return th, w, ""
        return (tl[0], tl[1], tl[2]), (wl[0], wl[1], wl[2]), ", ".join(hit)

    def step_volts(self, volts: Sequence[float]) -> tuple[int, int, int]:
        """As :meth:`step_codes` with DAC output volts rounded to the nearest code (out of range raises)."""
        if len(volts) != 3:
            raise ValueError(f"expected 3 voltages, got {len(volts)}")
        return self.step_codes([self.dac.code(float(v)) for v in volts])

    def _deriv(self, th, w, i, p, v):
        drive = self.drive
        tdd, pd, _ = self.dynamics.rhs(th, w, p, drive.torques(i, th, w))
        di = (drive.current_forcing(v[0], w[0]), drive.current_forcing(v[1], w[1]), drive.current_forcing(v[2], w[2]))
        return w, tdd, di, pd

    def _integrate(self, th, w, i, p, v) -> tuple:
        """One ETDRK4 step of length h from (theta, omega, i, p): exact for di/dt = -(Ra/L) i, classical RK4
        elsewhere; returns the new (theta, omega, i, p)."""
        h = self._h
        hh = 0.5 * h
        E, E2, Q, f1, f2, f3 = self._etd
        k1 = self._deriv(th, w, i, p, v)
        a_i = _axpy(E2, i, Q, k1[2])
        k2 = self._deriv(_axpy(1.0, th, hh, k1[0]), _axpy(1.0, w, hh, k1[1]), a_i, _axpy(1.0, p, hh, k1[3]), v)
        k3 = self._deriv(_axpy(1.0, th, hh, k2[0]), _axpy(1.0, w, hh, k2[1]), _axpy(E2, i, Q, k2[2]),
                         _axpy(1.0, p, hh, k2[3]), v)
        c_i = _axpy(E2, a_i, Q, _axpy(2.0, k3[2], -1.0, k1[2]))
        k4 = self._deriv(_axpy(1.0, th, h, k3[0]), _axpy(1.0, w, h, k3[1]), c_i, _axpy(1.0, p, h, k3[3]), v)
        s = h / 6.0
        a, b, c, d = k1[2], k2[2], k3[2], k4[2]
        f2 *= 2.0
        return (_rk4_sum(th, s, k1[0], k2[0], k3[0], k4[0]), _rk4_sum(w, s, k1[1], k2[1], k3[1], k4[1]),
                (E * i[0] + f1 * a[0] + f2 * (b[0] + c[0]) + f3 * d[0],
                 E * i[1] + f1 * a[1] + f2 * (b[1] + c[1]) + f3 * d[1],
                 E * i[2] + f1 * a[2] + f2 * (b[2] + c[2]) + f3 * d[2]),
                _rk4_sum(p, s, k1[3], k2[3], k3[3], k4[3]))

    def _read_counters(self) -> tuple[int, int, int]:
        enc, th, t0 = self.encoder, self.theta, self.theta0
        return (enc.count(th[0], t0[0]), enc.count(th[1], t0[1]), enc.count(th[2], t0[2]))

    # -- logging -----------------------------------------------------------
    def state(self) -> PlantState:
        """The true state after the last sample."""
        return PlantState(
            t=self.t, tick=self.tick, theta=self.theta, theta_dot=self.omega, current=self.current,
            p=self.p, p_dot=self.p_dot, v_applied=self.v_applied, codes_applied=self.codes_applied,
            fifo=tuple(self.fifo), counts=self.counts, constraint_drift_m=self.last_drift_m,
        )
