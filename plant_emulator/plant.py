"""The virtual rig: delay FIFO, DAC, amplifier, three geared drives, Delta mechanics, encoders.

One call of :meth:`Plant.step_codes` is one sample of the Sensoray loop: the
three DAC codes written at the sample boundary enter the input-delay FIFO, the
codes leaving it drive the amplifiers during the sample, and the encoder
counters at the end of the sample are returned. The sample itself is one call
of the numeric kernel (:class:`delta_hil.model.kernel.Rig`, compiled at install;
:mod:`delta_hil.system.compiled`); this class checks the inputs, names what went
wrong and presents the state as float tuples. :func:`step_plants` advances many
rigs, each with its own parameters, in one call.

Integration: the state is (theta, omega, i, p) per joint. The armature current
is stiff (L/Ra = 0.34 ms) but linear, so each (sub)step uses the exponential
time-differencing RK4 of Cox and Matthews: exact for the linear part
di/dt = -(Ra/L) i, classical RK4 for the mechanics. p is integrated with
p_dot = J theta_dot and then reset to FK(theta) after every sample; the
difference is the constraint drift, which is checked.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from types import ModuleType

import numpy as np

from delta_hil.errors import DeltaHilError
from delta_hil.model.daq import DAC, Encoder
from delta_hil.model.dynamics import DeltaDynamics
from delta_hil.model.kinematics import Geometry, unreachable
from delta_hil.model.params import Config
from delta_hil.runtime.spec import RunStatus
from delta_hil.system.compiled import kernel as _kernel

from .drive import Amplifier, Drive

__all__ = ["Plant", "PlantState", "PlantDiverged", "step_plants"]


class PlantDiverged(DeltaHilError, RuntimeError):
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


class Plant:
    """The full rig, advanced one sample per call."""

    DRIFT_LIMIT_M = 1e-6  # constraint drift per sample beyond which the state is not trusted

    def __init__(self, config: Config | None = None, start_m: Sequence[float] | None = None,
                 kernel: ModuleType | None = None) -> None:
        self.config = cfg = config or Config()
        self.kernel = k = kernel or _kernel
        self.drive = Drive(cfg.drive, k)
        self.amplifier = Amplifier(cfg.amplifier)
        self.dac = DAC(cfg.daq)
        self.encoder = Encoder(cfg.daq, cfg.drive.N)
        self.dynamics = DeltaDynamics(cfg.robot, rotor_inertia=self.drive.rotor_inertia, kernel=k)
        self.geometry: Geometry = self.dynamics.geometry
        self.dt = cfg.timing.sample_time_s
        self.substeps = cfg.timing.substeps
        self.delay_samples = cfg.timing.delay_samples
        h = self.dt / self.substeps
        self.limits = (math.radians(cfg.safety.joint_min_deg), math.radians(cfg.safety.joint_max_deg))
        self.rig = k.Rig(self.dynamics.body, self.drive.motors, self.delay_samples, h, self.substeps,
                         _etd_coefficients(self.drive.electrical_pole, h), self.dac.lsb, cfg.amplifier.gain,
                         cfg.amplifier.rail_v, self.limits, self.encoder.counts_per_rad, cfg.daq.counter_preload,
                         self.encoder.modulus, self.DRIFT_LIMIT_M)
        schedule = cfg.robot.payload()  # the payload steps, each from the sample that starts at or after its time
        self.rig.set_payload(tuple(math.ceil(t / self.dt - 1e-9) for t, _ in schedule), tuple(m for _, m in schedule))
        self._x, self._n = self.rig.xs, self.rig.ns  # the kernel's state arrays (shared, not copies)
        X, N = k.X_INDEX, k.N_INDEX
        self._th, self._w, self._i, self._p, self._pd, self._va = (X[name] for name in (
            "theta", "omega", "current", "p", "p_dot", "v_applied"))
        self._last, self._max, self._hw = X["last_drift"], X["max_drift"], X["hit_omega"]
        self._counts, self._codes, self._hit, self._tick, self._enabled, self._head = (N[name] for name in (
            "counts", "codes", "hit", "tick", "enabled", "head"))
        # whether the amplifiers were on at each of the last delay samples (a code written then was kept), and the
        # sample before which the FIFO was last flushed: what :meth:`write_late` needs to write as the kernel did
        self._enabled_at = bytearray(max(1, self.delay_samples))
        self.flushed_at = 0
        self._status_drift, self._status_non_finite = k.STATUS["drift"], k.STATUS["non_finite"]
        self.reset(start_m if start_m is not None else cfg.trajectory.start_m)

    def reset(self, start_m: Sequence[float]) -> None:
        """At rest at pose start_m [m], zero current, FIFO full of zero codes, counters preloaded, enabled."""
        self.theta0 = self.geometry.ik(start_m)
        status = self.rig.reset(self.theta0)
        if status:
            raise unreachable(status, self.theta0)

    def preset(self, codes: Sequence[int] | None = None, current: Sequence[float] | None = None,
               omega: Sequence[float] | None = None) -> None:
        """Start from another state than rest: the whole delay FIFO holding the DAC codes ``codes`` (as if they had
        been written for the last delay samples), the armature currents ``current`` [A], the joint rates ``omega``
        [rad/s] (p_dot follows at the next sample)."""
        if codes is not None:
            c = [self.dac.check(v) for v in codes]
            if len(c) != 3:
                raise ValueError(f"expected 3 DAC codes, got {len(c)}")
            self.rig.fifo[:] = type(self.rig.fifo)("q", c * self.delay_samples)
        for name, values in (("current", current), ("omega", omega)):
            if values is not None:
                v = [float(x) for x in values]
                if len(v) != 3 or not all(math.isfinite(x) for x in v):
                    raise ValueError(f"{name} must be 3 finite numbers, got {values!r}")
                i = self.kernel.X_INDEX[name]
                self._x[i:i + 3] = type(self._x)("d", v)

    def disable(self) -> None:
        """Safe state: the amplifiers' enable line drops, 0 V from now on, the delay FIFO is flushed."""
        self._n[self._enabled] = 0
        self.rig.flush()
        self.flushed_at = self.tick

    def enable(self) -> None:
        """Leave the safe state: codes written from now on reach the motors (after the delay)."""
        self._n[self._enabled] = 1

    # -- the state as float tuples (SI) ------------------------------------------
    @property
    def theta(self) -> tuple[float, float, float]:
        """True joint angles [rad]."""
        return self.rig.vec(self._th)

    @property
    def omega(self) -> tuple[float, float, float]:
        """True joint rates [rad/s]."""
        return self.rig.vec(self._w)

    @property
    def current(self) -> tuple[float, float, float]:
        """Armature currents [A]."""
        return self.rig.vec(self._i)

    @property
    def p(self) -> tuple[float, float, float]:
        """Platform centre [m]."""
        return self.rig.vec(self._p)

    @property
    def p_dot(self) -> tuple[float, float, float]:
        """Platform velocity [m/s]."""
        return self.rig.vec(self._pd)

    @property
    def v_applied(self) -> tuple[float, float, float]:
        """Armature volts applied during the last sample [V]."""
        return self.rig.vec(self._va)

    @property
    def codes_applied(self) -> tuple[int, int, int]:
        """DAC codes that left the FIFO and drove the last sample."""
        return self.rig.ivec(self._codes)

    @property
    def counts(self) -> tuple[int, int, int]:
        """Encoder counters after the last sample (wrapped, as the Sensoray 626 reads them)."""
        return self.rig.ivec(self._counts)

    @property
    def tick(self) -> int:
        """Samples done."""
        return self._n[self._tick]

    @property
    def enabled(self) -> bool:
        """The amplifiers' enable line."""
        return bool(self._n[self._enabled])

    @property
    def last_drift_m(self) -> float:
        """Constraint drift of the last sample [m] (0 after a stop moved theta)."""
        return self._x[self._last]

    @property
    def max_drift_m(self) -> float:
        """Largest constraint drift of the run [m]."""
        return self._x[self._max]

    @property
    def stop_hit(self) -> str:
        """Which joints hit a mechanical stop in the last sample (speed before the stop), or ""."""
        n, h = self._n, self._hit
        if not (n[h] or n[h + 1] or n[h + 2]):
            return ""
        th, w = self.theta, self.rig.vec(self._hw)
        return ", ".join(f"joint {j + 1} at {math.degrees(th[j]):g} deg ({w[j]:+.2f} rad/s)" for j in range(3) if n[h + j])

    @property
    def t(self) -> float:
        """Simulated time [s]."""
        return self.tick * self.dt

    # -- one sample --------------------------------------------------------
    def step_codes(self, codes: Sequence[int]) -> tuple[int, int, int]:
        """Write three DAC codes at the sample boundary, advance one sample, return the counters."""
        if len(codes) != 3:
            raise ValueError(f"expected 3 DAC codes, got {len(codes)}")
        c0, c1, c2 = codes
        lo, hi = self.dac.lo, self.dac.hi
        if not (type(c0) is int and type(c1) is int and type(c2) is int and lo <= c0 <= hi and lo <= c1 <= hi and lo <= c2 <= hi):
            check = self.dac.check  # the slow path names what is wrong, and takes other integer types
            c0, c1, c2 = check(c0), check(c1), check(c2)
        n = self._n
        self._enabled_at[n[self._tick] % len(self._enabled_at)] = n[self._enabled]
        status = self.rig.step(c0, c1, c2)
        if status:
            raise self.diverged(status)
        return self.rig.ivec(self._counts)

    def diverged(self, status: int) -> PlantDiverged:
        """The error for a sample that ended with the kernel's ``status`` (not OK)."""
        t = self.t
        if status == self._status_non_finite:
            return PlantDiverged(f"non-finite state at t = {t:.3f} s")
        if status == self._status_drift:
            return PlantDiverged(f"constraint drift {self.last_drift_m:.2e} m at t = {t:.3f} s (assembly branch lost)")
        return PlantDiverged(f"no assembly at t = {t:.3f} s: {unreachable(status, self.theta)}")

    def write_late(self, tick: int, codes: Sequence[int]) -> None:
        """Write the DAC codes of sample ``tick``, which was already advanced with zeros in their place, where the
        FIFO holds them, as :meth:`step_codes` would have written them: nothing where zeros are right (the
        amplifiers were off at that sample, or the FIFO was flushed since). A pipelined lockstep plant advances the
        samples that the FIFO's delay makes independent of codes not yet received. ValueError for a sample not yet
        advanced or whose codes would already have left the FIFO."""
        D = self.delay_samples
        if not self.tick - D <= tick < self.tick:
            raise ValueError(f"the codes of sample {tick} are not in the FIFO after sample {self.tick - 1} (delay {D})")
        c = [self.dac.check(x) for x in codes]
        if len(c) != 3:
            raise ValueError(f"expected 3 DAC codes, got {len(c)}")
        if tick < self.flushed_at or not self._enabled_at[tick % D]:
            return
        slot = (self._n[self._head] - (self.tick - tick)) % D
        self.rig.fifo[3 * slot:3 * slot + 3] = type(self.rig.fifo)("q", c)

    def at_stop(self) -> str:
        """Why a run ends after the last sample if its command was not 0 V ("" when it does not): an arm at a
        mechanical stop while the amplifiers are on (an arm that falls onto its stop at 0 V, after a watchdog trip
        or a controller fault, is the safe state, not a limit)."""
        if (self._n[self._hit] or self._n[self._hit + 1] or self._n[self._hit + 2]) and self.enabled:
            return f"driven into a mechanical stop at t = {self.t:.3f} s: {self.stop_hit}"
        return ""

    def ended(self, codes: Sequence[int]) -> tuple[RunStatus, str] | None:
        """How the run ends after a sample that went fine with the DAC codes written, if it does: ``limit``, see
        :meth:`at_stop`."""
        why = self.at_stop() if any(codes) else ""
        return (RunStatus.LIMIT, why) if why else None

    def step_checked(self, codes: Sequence[int]) -> tuple[RunStatus, str] | None:
        """:meth:`step_codes`, and how the run ends if this sample ends it: the one rule ``delta-hil sim`` and the
        plant node share. ``diverged``: the integration left every physical assembly; ``limit``: see :meth:`ended`."""
        try:
            self.step_codes(codes)
        except PlantDiverged as exc:
            return RunStatus.DIVERGED, str(exc)
        return self.ended(codes)

    def step_volts(self, volts: Sequence[float]) -> tuple[int, int, int]:
        """As :meth:`step_codes` with DAC output volts rounded to the nearest code (out of range raises)."""
        if len(volts) != 3:
            raise ValueError(f"expected 3 voltages, got {len(volts)}")
        return self.step_codes([self.dac.code(float(v)) for v in volts])

    # -- logging -----------------------------------------------------------
    def state(self) -> PlantState:
        """The true state after the last sample."""
        return PlantState(
            t=self.t, tick=self.tick, theta=self.theta, theta_dot=self.omega, current=self.current,
            p=self.p, p_dot=self.p_dot, v_applied=self.v_applied, codes_applied=self.codes_applied,
            fifo=self.rig.fifo_rows(), counts=self.counts, constraint_drift_m=self.last_drift_m,
        )


def step_plants(plants: Sequence[Plant], codes: np.ndarray, status: np.ndarray) -> int:
    """One sample of every plant in one kernel call: plant r takes the DAC codes ``codes[r]`` ((n, 3) int64, valid
    codes: nothing is checked here); ``status`` (n, int32) holds each plant's kernel status, and a plant whose status
    is not 0 already is not advanced (a diverged rig stays as it ended, the others go on). Returns how many plants are
    not fine; :meth:`Plant.diverged` names a status, :meth:`Plant.ended` the stops. All plants must share one kernel."""
    return plants[0].kernel.step_many([p.rig for p in plants], codes.reshape(-1), status)
