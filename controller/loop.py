"""The controller's per-tick loop, shared by every control law.

It sees only what a rig gives it: encoder counter values once per tick
(:meth:`Controller.step_counts`) or joint angles (:meth:`Controller.step`), and
returns DAC codes. Per tick it checks the measurement (missing, non-finite,
implausible step, joint limits, and a joint whose command moved by
``safety.stuck_effort_v`` without moving it for ``safety.stuck_time_s`` beyond the
input delay: a stuck or disconnected encoder; a fault latches 0 V until :meth:`Controller.reset`),
integrates the output for the GPI observer (Remark 1), asks its
:class:`~controller.laws.ControlLaw` for three armature voltages, limits them
to the amplifier rails, quantises them to DAC codes and feeds the observer the
voltage the plant really receives (after rails and DAC, delayed by T from its
own history), so saturation cannot wind it up. Internally it works in volts.

The arithmetic is the tick kernel's (:class:`controller.tick.Loop`, compiled at
install): a built-in law that uses the shared observer runs inside it, one call
a tick; any other law is called here between the kernel's measurement and output.
A law that raises, or commands volts that are not three finite numbers, is the
controller's fault (``law_error``: 0 V, the reason names the law and the tick).
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from delta_hil.model.daq import DAC, Encoder
from delta_hil.model.dynamics import DeltaDynamics
from delta_hil.model.kinematics import inverse_kinematics
from delta_hil.model.params import Config, ConfigError

from .fast import tick
from .laws import ControlLaw, Estimate, LawContext, estimate_of
from .observer import GPIObserver, poles_from_coefficients, poles_pairs, poles_real, taylor_weights
from .registry import check_settings, resolve_law
from .trajectory import CartesianPath, JointReference, ReferenceTable

__all__ = ["Controller", "input_gain", "FAULT_CODES"]

#: the DBC's ControllerStatus.FaultCode choices a fault is reported with
FAULT_CODES = ("feedback_missing", "measurement_invalid", "e2e", "plant_lost", "id_conflict", "bus_error", "law_error",
               "encoder_stuck")
_X, _N, _ST = tick.X_INDEX, tick.N_INDEX, tick.STATUS
_OK, _FAULTED, _OUTPUT, _TICK = _ST["ok"], _ST["faulted"], _ST["output"], _N["tick"]


def input_gain(cfg: Config, kind: str) -> np.ndarray:
    """b0 per joint [rad/s^2 per V]: "paper" (eq. 16) or "effective" (full model at the start pose).

    "paper": N K1 / (Ra (m_a/3 + m_b) a^2), the simplified inertia of eq. (16).
    "effective": the direct gain of the full model, eta N K1 / Ra * (M^-1)_ii with
    M the rigid-body inertia at the start pose plus the reflected rotor inertia
    N^2 J_m: the joint acceleration one volt on that joint produces while the
    other joints' voltages stay unchanged, which is what b0 means in
    theta_i_ddot = b0 v_i + psi_i (everything else is in psi_i). At home this is
    4.6; 1 / M_ii would give 4.05, an underestimate of the real gain that
    destabilises the Smith loop.
    """
    d = cfg.drive
    if kind == "paper":
        return np.full(3, d.N * d.K1 / (d.Ra * cfg.robot.I_a))
    if kind == "effective":
        dyn = DeltaDynamics(cfg.robot, rotor_inertia=d.N**2 * d.J_m)
        M = dyn.mass_matrix(inverse_kinematics(cfg.trajectory.start_m, cfg.robot))
        return d.eta * d.N * d.K1 / d.Ra * np.diag(np.linalg.inv(M))
    raise ValueError(f"b0 must be 'paper' or 'effective', got {kind!r}")


class Controller:
    """One controller for the three joints, advanced once per tick; the law is a :class:`ControlLaw`."""

    def __init__(self, config: Config | None = None, duration_s: float | None = None) -> None:
        self.config = cfg = config or Config()
        cp = cfg.controller
        law_class = resolve_law(cp.law)
        check_settings(law_class, cfg)
        self.law_name = cp.law  # as configured: a registered name or package.module:Class
        self.Ts = Ts = cfg.timing.sample_time_s
        self.d = cfg.timing.delay_samples
        self.T = self.d * Ts
        self.preview = cp.preview
        self.b0 = input_gain(cfg, cp.b0).tolist()
        self.k1 = [2.0 * z * w for z, w in zip(cp.zeta_c, cp.omega_c)]
        self.k0 = [w * w for w in cp.omega_c]
        self.dac = DAC(cfg.daq)
        self.encoder = Encoder(cfg.daq, cfg.drive.N)
        self.gain = cfg.amplifier.gain
        self.rail = cfg.amplifier.rail_v
        # the shared observer (none for a law that runs its own)
        n, p = 2, cp.model_order
        self.observer: GPIObserver | None = None if law_class.own_observer else \
            GPIObserver(n, p, self.b0, [r.tolist() for r in self._poles(n + 1 + p)], Ts, cp.discretisation)
        self.weights_list = (taylor_weights(p, 0.0).tolist(), taylor_weights(p, self.T).tolist())
        # reference, sampled ahead in chunks (+ the preview horizon)
        self.path = CartesianPath(cfg.trajectory)
        self.duration_s = duration_s if duration_s is not None else self.path.default_duration_s
        ticks = int(round(self.duration_s / Ts)) + self.d + 2
        self.reference = ReferenceTable(JointReference(self.path, cfg.robot), Ts, ticks,
                                        columns=law_class.reference_columns(cfg), keep=self.d + 3,
                                        columns_key=(law_class.reference_columns, cfg))
        self.theta_start = self.reference.row(0)[0]
        sp = cfg.safety
        self.limits = (math.radians(sp.joint_min_deg), math.radians(sp.joint_max_deg))
        self.max_step = sp.max_joint_speed_rad_s * Ts
        self._check_reference(ticks)
        # the law runs inside the tick kernel when it is a built-in one the kernel has and not overridden in Python
        self._kernel_law = tick.LAWS[law_class.kernel] if law_class.volts is ControlLaw.volts else tick.LAWS["python"]
        # what a kernel law reads per tick: the reference row k + ahead, the columns of it (pd's feed-forward,
        # gpi-predictor's input map), gpi-predictor's reference rate where its estimate is
        predictor = self._kernel_law == tick.LAWS["gpi-predictor"]
        self._row_ahead = self.d if predictor or (self._kernel_law == tick.LAWS["gpi-smith"] and self.preview) else 0
        self._cols = predictor or self._kernel_law == tick.LAWS["pd"]
        self._rate_ahead = (1 if self.d else 0) if predictor else None
        alpha = 1.0 - math.exp(-2.0 * math.pi * cp.velocity_filter_hz * Ts)  # pd's dirty derivative
        #: the Taylor weights of psi_hat(t + T) that gpi-smith's kernel reads (shared with it, not copied)
        self.prediction_weights = np.array(self.weights_list[1], dtype=float)
        self.loop = tick.Loop(self._kernel_law, self.d, Ts, self.limits, self.max_step, self.gain, self.rail,
                              self.dac.lsb, (self.dac.lo, self.dac.hi), self.encoder.counts_per_rad,
                              cfg.daq.counter_preload, self.encoder.modulus, self.theta_start, tuple(self.k0),
                              tuple(self.k1), tuple(self.b0), alpha,
                              None if self.observer is None else self.observer.kernel_arrays, self.prediction_weights)
        stuck_ticks = round(sp.stuck_time_s / Ts)
        self.loop.set_stuck(sp.stuck_effort_v, sp.stuck_motion_rad, self.d + stuck_ticks if stuck_ticks else 0)
        self._xs, self._ns = self.loop.xs, self.loop.ns
        #: the reference rows of the whole run, when the table is one chunk: the kernel then reads them itself
        self.table = self.reference.whole() if self._kernel_law else None
        if self.table is not None:
            t = self.table
            self.loop.attach_reference(t.theta, t.rate, t.accel, t.columns if self._cols else None, self.reference.ticks, self._row_ahead,
                                       -1 if self._rate_ahead is None else self._rate_ahead)
        self.law: ControlLaw = law_class(LawContext(tuple(self.k0), tuple(self.k1), tuple(self.b0), self.d, Ts,
                                                    self.theta_start, self.reference, cfg))
        self.law.bind(self.loop)
        self.reset()

    def _check_reference(self, ticks: int) -> None:
        """ConfigError when the reference leaves the joint limits anywhere in the run: checked up to where the path
        starts repeating itself plus one period (:attr:`CartesianPath.repeats_s`), which covers a run of any length."""
        t0, period = self.path.repeats_s
        theta = self.reference.sample(0, min(ticks, int(math.ceil((t0 + period) / self.Ts)) + 2))[0]
        lo, hi = self.limits
        bad = np.argwhere((theta < lo) | (theta > hi))
        if bad.size:
            k, j = bad[0]
            sp = self.config.safety
            raise ConfigError(f"the reference leaves the joint limits: joint {j + 1} at {math.degrees(theta[k, j]):.1f} deg "
                              f"at t = {k * self.Ts:.3f} s (safety.joint_min_deg / joint_max_deg = "
                              f"{sp.joint_min_deg:g} / {sp.joint_max_deg:g})")

    def _poles(self, degree: int) -> list[np.ndarray]:
        """Designed observer poles per joint from the configuration."""
        cp = self.config.controller
        if cp.observer_coefficients:
            return [poles_from_coefficients([1.0, *cp.observer_coefficients])] * 3
        if cp.observer_poly == "real":
            return [poles_real(w, degree) for w in cp.omega_o]
        if degree % 2:
            raise ConfigError(f"controller.observer_poly = 'pairs' needs an even degree n + 1 + p, got {degree}")
        return [poles_pairs(z, w, degree // 2) for z, w in zip(cp.zeta_o, cp.omega_o)]

    def reset(self) -> None:
        """At rest at the start pose; clears the fault, histories and the output integral."""
        self.fault: str | None = None
        self.fault_code = "none"
        if self.observer is not None:
            self.observer.reset(self.theta_start)
        self.loop.reset()
        self.law.reset()

    def trip(self, code: str, text: str) -> None:
        """Latch a fault (0 V from now on) with its DBC FaultCode and its text; the first one stays."""
        if self.fault is None:
            if code not in FAULT_CODES:
                raise ValueError(f"fault code must be one of {', '.join(FAULT_CODES)}, got {code!r}")
            self.fault, self.fault_code = text, code
            self.loop.trip(_ST["faulted"])

    # -- the loop's state (SI units) ----------------------------------------------
    @property
    def tick(self) -> int:
        """Ticks done."""
        return self._ns[_N["tick"]]

    def _vec(self, name: str) -> tuple[float, float, float]:
        return self.loop.vec(_X[name])

    theta_meas = property(lambda self: self._vec("theta_meas"), doc="the last valid measured joint angles [rad]")
    theta_prev = property(lambda self: self._vec("theta_prev"), doc="the previous tick's measured angles [rad] (during a law's volts)")
    y0 = property(lambda self: self._vec("y0"), doc="the output integral of Remark 1 [rad s]")
    theta_hat = property(lambda self: self._vec("theta_hat"), doc="the estimated joint angles at the start of the tick [rad]")
    omega_hat = property(lambda self: self._vec("omega_hat"), doc="the estimated joint rates [rad/s]")
    psi_now = property(lambda self: self._vec("psi_now"), doc="psi_hat, the estimated lumped disturbance [rad/s^2]")
    psi_pred = property(lambda self: self._vec("psi_pred"), doc="the psi_hat the law used [rad/s^2]")
    v_cmd = property(lambda self: self._vec("v_cmd"), doc="the law's volts, before the rails [V]")
    v_applied = property(lambda self: self._vec("v_applied"), doc="the volts the plant will apply (rails, DAC) [V]")
    estimate = property(lambda self: self._vec("estimate"),
                        doc="gpi-predictor's on-line estimates: payload beyond robot.m_p [kg], friction scale error, "
                            "1.0 when this tick held one at a bound (NaN where none is made)")
    codes = property(lambda self: self.loop.codes(), doc="the last tick's DAC codes")
    observer_input = property(lambda self: tuple(self.loop.inputs),
                              doc="the shared observer's last input: the volts applied d ticks before, and y0")

    # -- measurement ---------------------------------------------------------
    def angles_from_counts(self, counts: Sequence[int]) -> tuple[float, float, float]:
        """Unwrap the counters against the previous tick and convert to link angles [rad]."""
        return self.loop.angles(counts[0], counts[1], counts[2])

    def step_counts(self, counts: Sequence[int] | None) -> tuple[int, int, int]:
        """One tick from raw encoder counters (None: feedback missing)."""
        if counts is None:
            return self.step(None)
        t0, t1, t2 = self.loop.angles(counts[0], counts[1], counts[2])
        return self._step(t0, t1, t2)

    # -- one tick -----------------------------------------------------------
    def step(self, theta: Sequence[float] | None) -> tuple[int, int, int]:
        """One tick from measured joint angles [rad]; returns the three DAC codes."""
        if theta is None or len(theta) != 3:
            k = self.tick
            if theta is None:
                self.trip("feedback_missing", f"feedback missing at tick {k}")
            else:
                self.trip("measurement_invalid", f"non-finite or malformed measurement at tick {k}: {tuple(theta)!r}")
            self.loop.measure(0.0, 0.0, 0.0)  # the tick passes at 0 V
            return self.loop.codes()
        return self._step(float(theta[0]), float(theta[1]), float(theta[2]))

    def _step(self, t0: float, t1: float, t2: float) -> tuple[int, int, int]:
        k, loop = self._ns[_TICK], self.loop
        if self.table is not None:
            status = loop.tick_table(t0, t1, t2)
        elif self._kernel_law:
            ref, i = self.reference, k + self._row_ahead
            status = loop.tick(t0, t1, t2, ref.row(i), ref.columns(i) if self._cols else None,
                               None if self._rate_ahead is None else ref.row(k + self._rate_ahead)[1])
        else:
            status = loop.measure(t0, t1, t2)
            if status == _OK:
                status = self._python_law(k, (t0, t1, t2))
        if status != _OK and status != _FAULTED:
            self._latched(k, status, (t0, t1, t2))
        return loop.codes()

    def _python_law(self, k: int, theta: tuple[float, float, float]) -> int:
        """Tick k of a law that runs in Python: its volts, then the kernel's output; a law that raises or returns
        what is not three finite volts latches ``law_error``."""
        law, obs, loop = self.law, self.observer, self.loop
        try:
            volts, used = law.volts(k, theta, None if obs is None else estimate_of(obs))
            v, psi = tuple(float(x) for x in volts), tuple(float(x) for x in used)
            if len(v) != 3 or len(psi) != 3:
                raise ValueError(f"it returned {len(v)} volts and {len(psi)} psi values (3 each are needed)")
            if obs is None:  # a law's own estimate, for the telemetry (after its update)
                est: Estimate = law.estimate()
                xs = self._xs
                for name, values in (("theta_hat", est.theta), ("omega_hat", est.omega), ("psi_now", [z[0] for z in est.z])):
                    i = _X[name]
                    xs[i], xs[i + 1], xs[i + 2] = values
        except Exception as exc:  # a law is user code: whatever it raises is its fault, not the run's end
            loop.fail(_OUTPUT)  # 0 V from this tick on
            self.trip("law_error", f"--controller {self.law_name} failed at tick {k}: {type(exc).__name__}: {exc}")
            return _FAULTED
        status = loop.output(v[0], v[1], v[2], psi[0], psi[1], psi[2])
        if status == _OK:
            law.applied(k, self.v_applied)
            loop.advance()
        return status

    def _latched(self, k: int, status: int, theta: Sequence[float]) -> None:
        """The words of a fault the kernel latched at tick k."""
        j, bad = self._ns[_N["bad_joint"]], self._xs[_X["bad"]]
        if status == _ST["non_finite"]:
            self.trip("measurement_invalid", f"non-finite or malformed measurement at tick {k}: {tuple(theta)!r}")
        elif status == _ST["step"]:
            self.trip("measurement_invalid", f"implausible encoder step on joint {j + 1} at tick {k}: {math.degrees(bad):.2f} "
                                             f"deg in one sample (more than {self.config.safety.max_joint_speed_rad_s:g} rad/s)")
        elif status == _ST["limit"]:
            self.trip("measurement_invalid", f"joint {j + 1} measured at {math.degrees(bad):.1f} deg, outside its limits, at tick {k}")
        elif status == _ST["stuck"]:
            sp = self.config.safety
            self.trip("encoder_stuck", f"joint {j + 1} did not move by {sp.stuck_motion_rad:g} rad while its command stayed "
                                       f"{bad:+.2f} V from the volts it last moved with, for {sp.stuck_time_s:g} s beyond the "
                                       f"input delay, at tick {k}: its encoder is stuck or disconnected, or the joint is blocked")
        else:
            self.trip("law_error", f"--controller {self.law_name} commanded volts that are not finite at tick {k}: {self.v_cmd!r}")

    def signals(self, k: int) -> dict[str, tuple[float, ...]]:
        """The controller's telemetry groups for tick k, after its step (SI units)."""
        r = self.reference.row(k)
        return {"theta_ref": r[0], "p_ref": r[3], "dac_code": self.codes, "theta_meas": self.theta_meas,
                "theta_hat": self.theta_hat, "omega_hat": self.omega_hat, "psi_now": self.psi_now,
                "psi_pred": self.psi_pred, "v_cmd": self.v_cmd, "v_applied": self.v_applied, "estimate": self.estimate}
