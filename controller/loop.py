"""The controller's per-tick loop, shared by every control law.

It sees only what a rig gives it: encoder counter values once per tick
(:meth:`Controller.step_counts`) or joint angles (:meth:`Controller.step`), and
returns DAC codes. Per tick it checks the measurement (missing, non-finite,
implausible step, joint limits: a fault latches 0 V until :meth:`Controller.reset`),
integrates the output for the GPI observer (Remark 1), asks its
:class:`~controller.laws.ControlLaw` for three armature voltages, limits them
to the amplifier rails, quantises them to DAC codes and feeds the observer the
voltage the plant really receives (after rails and DAC, delayed by T from its
own history), so saturation cannot wind it up. Internally it works in volts.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from delta_hil.core.daq import DAC, Encoder
from delta_hil.core.dynamics import DeltaDynamics
from delta_hil.core.kinematics import inverse_kinematics
from delta_hil.core.params import Config, ConfigError

from .laws import ControlLaw, check_settings, estimate_of, resolve_law
from .observer import GPIObserver, poles_from_coefficients, poles_pairs, poles_real, taylor_weights
from .trajectory import CartesianPath, JointReference, ReferenceTable

__all__ = ["Controller", "input_gain", "FAULT_CODES"]

#: the DBC's ControllerStatus.FaultCode choices a fault is reported with
FAULT_CODES = ("feedback_missing", "measurement_invalid", "e2e", "plant_lost", "id_conflict", "bus_error")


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
        self.law = cp.law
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
                                        columns=law_class.reference_columns(cfg), keep=self.d + 3)
        self.theta_start = self.reference.row(0)[0]
        sp = cfg.safety
        self.limits = (math.radians(sp.joint_min_deg), math.radians(sp.joint_max_deg))
        self.max_step = sp.max_joint_speed_rad_s * Ts
        self._check_reference(ticks)
        self.strategy: ControlLaw = law_class(self)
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
        th0 = self.theta_start
        zero = (0.0, 0.0, 0.0)
        self.tick = 0
        self.fault: str | None = None
        self.fault_code = "none"
        if self.observer is not None:
            self.observer.reset(th0)
        self._obs_in = np.zeros(6)  # [v(t - T), y0] fed to the observer
        self.y0 = [0.0, 0.0, 0.0]
        self.theta_prev = th0
        self.count_total = [self.config.daq.counter_preload] * 3
        self.hist_v = [zero] * (self.d + 1)  # applied volts at ticks k-d..k
        self.strategy.reset()
        # last tick's signals (float tuples), for telemetry
        self.theta_meas = th0
        self.theta_hat, self.omega_hat = th0, zero
        self.psi_now = self.psi_pred = zero
        self.v_cmd = self.v_applied = zero
        self.codes = (0, 0, 0)

    def trip(self, code: str, text: str) -> None:
        """Latch a fault (0 V from now on) with its DBC FaultCode and its text; the first one stays."""
        if self.fault is None:
            if code not in FAULT_CODES:
                raise ValueError(f"fault code must be one of {', '.join(FAULT_CODES)}, got {code!r}")
            self.fault, self.fault_code = text, code

    # -- measurement ---------------------------------------------------------
    def angles_from_counts(self, counts: Sequence[int]) -> tuple[float, float, float]:
        """Unwrap the counters against the previous tick and convert to link angles [rad]."""
        unwrap, tot = self.encoder.unwrap, self.count_total
        tot[0], tot[1], tot[2] = unwrap(counts[0], tot[0]), unwrap(counts[1], tot[1]), unwrap(counts[2], tot[2])
        off, scale, th0 = self.config.daq.counter_preload, 1.0 / self.encoder.counts_per_rad, self.theta_start
        return (th0[0] + (tot[0] - off) * scale, th0[1] + (tot[1] - off) * scale, th0[2] + (tot[2] - off) * scale)

    def step_counts(self, counts: Sequence[int] | None) -> tuple[int, int, int]:
        """One tick from raw encoder counters (None: feedback missing)."""
        return self.step(None if counts is None else self.angles_from_counts(counts))

    # -- one tick -----------------------------------------------------------
    def step(self, theta: Sequence[float] | None) -> tuple[int, int, int]:
        """One tick from measured joint angles [rad]; returns the three DAC codes."""
        k = self.tick
        self.tick += 1
        if self.fault is None:
            if theta is None:
                self.trip("feedback_missing", f"feedback missing at tick {k}")
            elif len(theta) != 3 or not (math.isfinite(theta[0]) and math.isfinite(theta[1]) and math.isfinite(theta[2])):
                self.trip("measurement_invalid", f"non-finite or malformed measurement at tick {k}: {tuple(theta)!r}")
            else:
                why = self._implausible(k, theta)
                if why:
                    self.trip("measurement_invalid", why)
        if self.fault is not None:
            self.v_cmd = self.v_applied = (0.0, 0.0, 0.0)
            self.codes = (0, 0, 0)
            return self.codes
        assert theta is not None  # a missing measurement latched the fault above
        theta = self.theta_meas = (float(theta[0]), float(theta[1]), float(theta[2]))
        Ts, d = self.Ts, self.d
        if k:  # output integral (Remark 1), trapezoidal
            half = 0.5 * Ts
            self.y0 = [self.y0[j] + half * (theta[j] + self.theta_prev[j]) for j in range(3)]
        law = self.strategy
        obs = self.observer
        v, psi_pred = law.volts(k, theta, None if obs is None else estimate_of(obs))
        est = law.estimate() if obs is None else estimate_of(obs)  # (a law's own: after its update)
        self.theta_prev = theta
        self.theta_hat, self.omega_hat = est.theta, est.omega
        self.psi_now = (est.z[0][0], est.z[1][0], est.z[2][0])
        self.psi_pred, self.v_cmd = (psi_pred[0], psi_pred[1], psi_pred[2]), (v[0], v[1], v[2])
        codes, v_app = self._output(v)
        law.applied(k, v_app)
        self.hist_v[k % (d + 1)] = v_app
        if obs is not None:
            inp = self._obs_in
            inp[0:3] = self.hist_v[(k - d) % (d + 1)]
            inp[3:6] = self.y0
            obs.update(inp)
        return codes

    def signals(self, k: int) -> dict[str, tuple[float, ...]]:
        """The controller's telemetry groups for tick k, after its step (SI units)."""
        r = self.reference.row(k)
        return {"theta_ref": r[0], "p_ref": r[3], "dac_code": self.codes, "theta_meas": self.theta_meas,
                "theta_hat": self.theta_hat, "omega_hat": self.omega_hat, "psi_now": self.psi_now,
                "psi_pred": self.psi_pred, "v_cmd": self.v_cmd, "v_applied": self.v_applied}

    def _implausible(self, k: int, theta: Sequence[float]) -> str | None:
        """Why a finite measurement cannot be trusted (a jump or a joint past its stops), or None."""
        lo, hi = self.limits
        for j in range(3):
            step = abs(theta[j] - self.theta_prev[j])
            if k and step > self.max_step:
                return (f"implausible encoder step on joint {j + 1} at tick {k}: {math.degrees(step):.2f} deg in one "
                        f"sample (more than {self.config.safety.max_joint_speed_rad_s:g} rad/s)")
            if not lo <= theta[j] <= hi:
                return f"joint {j + 1} measured at {math.degrees(theta[j]):.1f} deg, outside its limits, at tick {k}"
        return None

    def _output(self, v: Sequence[float]) -> tuple[tuple[int, int, int], tuple[float, float, float]]:
        """Limit to the amplifier rails, quantise to DAC codes; the voltage the plant will apply."""
        dac, g, rail = self.dac, self.gain, self.rail
        codes = []
        for vj in v:
            vj = rail if vj > rail else -rail if vj < -rail else vj
            c = round(vj / g / dac.lsb)
            codes.append(dac.hi if c > dac.hi else dac.lo if c < dac.lo else c)
        self.codes = (codes[0], codes[1], codes[2])
        va = [g * dac.volts(c) for c in codes]
        self.v_applied = tuple(rail if x > rail else -rail if x < -rail else x for x in va)  # type: ignore[assignment]
        return self.codes, self.v_applied
