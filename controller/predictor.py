"""``gpi-predictor``: a law that holds sub-millimetre tracking up to 100 ms of input delay on this rig.

The design of docs/model.md ("Why the paper's scheme stops near 20 ms on this
rig": the part of psi driven by the other joints' commands cannot be
predicted), per tick k with the delay d samples, every reference quantity
taken at tick k + d (preview), kt = eta N K1 / Ra and M the nominal mass
matrix with the reflected rotor inertia N^2 J_m:

1. input map (decoupling and model feed-forward):
   v = K2 N w* + [M(theta*) u + tau_bias(theta*, w*) + tau_fric(w*)] / kt,
   so the nominal model's joint accelerations at the reference are u;
2. what was applied, from the volts after the rails and the DAC:
   u_app = M^-1 (kt (v_app - K2 N w*) - tau_bias - tau_fric), kept for the
   tick it acts at (the first d: the FIFO's zero volts, so the arms' sag is known);
3. a GPI observer per joint with the damping modelled:
   w' = -a_i (w - w*) + u_app + z1, z1..zp a polynomial model of the rest,
   a = diag of A = (kt K2 N + viscous) M^-1(theta_0), poles (s + omega_o)^(3 + p)
   (omega_o = 60 rad/s, p = 2);
4. the observer updated with the newest measurement first, then the state
   predicted from k + 1 to k + d over the d - 1 inputs already sent (or, with
   ``form = "smith"``, a forward model run with the commands plus the
   estimate's error against it at k + 1: equal on a perfect model), through
   theta' = w, w' = -A (w - w*) + u + psi_rest with the full 3x3 A and
   psi_rest = z1 + (A - diag a)(w_hat - w*) held (exact ZOH kernels, one
   matrix product per tick);
5. u = theta*'' - psi_p - k1 (w_p - w*) - k0 (theta_p - theta*) at k + d,
   psi_p = psi_rest - A (w_p - w*).

Options (``[predictor]`` in the configuration): the input map
(``matrix-reference``, ``matrix-start``, ``scalar`` with the effective b0),
``feedforward`` and ``damping`` on or off, the observer's poles and order, the
gains. The controller uses only its encoder counts, its own commands, the
nominal model of its configuration and the known delay.
"""
from __future__ import annotations

import math
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from delta_hil.model.dynamics import DeltaDynamics, friction_torque
from delta_hil.model.params import Config

from .fast import tick
from .laws import ControlLaw, Estimate, LawContext, estimate_of
from .observer import GPIObserver, discretise, poles_real
from .trajectory import Columns

if TYPE_CHECKING:
    from .tick import Loop

__all__ = ["GPIPredictor"]

#: the payload estimate's prior (0 kg beyond robot.m_p) weighs as much as this many ticks of a unit regressor
PRIOR_TICKS = 100.0


class GPIPredictor(ControlLaw):
    """Decoupling input map, model feed-forward, damped GPI observer, prediction re-anchored on its estimate."""

    _loop: Loop  # the tick kernel that computes it (:meth:`bind`)

    name = dbc_name = kernel = "gpi-predictor"
    own_observer = True
    ignores = ("controller.b0", "controller.preview", "controller.zeta_o", "controller.omega_o", "controller.zeta_c",
               "controller.omega_c", "controller.model_order", "controller.observer_poly",
               "controller.observer_coefficients", "controller.discretisation", "controller.velocity_filter_hz")
    ignores_hint = ("its input map, observer and gains are in [predictor] (input_map, observer_omega, model_order, "
                    "omega_c, zeta_c), and it always previews the reference")

    def __init__(self, ctx: LawContext) -> None:
        super().__init__(ctx)
        dp, pp = ctx.config.drive, ctx.config.predictor
        self.options = pp
        kt = dp.eta * dp.N * dp.K1 / dp.Ra  # link torque per armature volt at standstill [N m/V]
        M0 = np.reshape(ctx.reference.columns(0)[0:9], (3, 3))  # M(theta_0), the start pose
        A = (kt * dp.K2 * dp.N + dp.viscous) * np.linalg.inv(M0) if pp.damping else np.zeros((3, 3))
        a = np.diag(A).copy()
        A_off = A - np.diag(a)  # the coupling the observer's per-joint model leaves to psi
        Ts, d = ctx.Ts, ctx.d
        size = 3 + pp.model_order
        poles = poles_real(pp.observer_omega, size).tolist()
        self.observer = GPIObserver(2, pp.model_order, [1.0, 1.0, 1.0], [poles] * 3, Ts, "zoh", damping=a.tolist())
        # prediction over H = d - 1 samples of x = [theta, w], x' = F x + G (u + A w* + psi_rest)
        F = np.zeros((6, 6))
        F[:3, 3:] = np.eye(3)
        F[3:, 3:] = -A
        G = np.zeros((6, 3))
        G[3:, :] = np.eye(3)
        Phi, Gam = discretise(F, G, Ts)  # one sample of the model (the Smith form's forward model)
        H = max(0, d - 1)
        kernels = [np.linalg.matrix_power(Phi, H - 1 - i) @ Gam for i in range(H)]
        K = np.hstack(kernels) if H else np.zeros((6, 0))  # (6, 3H): inputs in time order
        # the state at k + 1 and the held psi_rest, in one product: [Phi^H | sum of the kernels] (6 x 9)
        PS = np.hstack((np.linalg.matrix_power(Phi, H), sum(kernels, np.zeros((6, 3)))))
        # a constant input map, as (M, M^-1) rows: M(theta_0), or the effective b0 (input_gain's "effective",
        # kt M^-1(theta_0)_ii) as a diagonal M; None: M(theta*) from the reference columns
        Mc = {"matrix-start": M0, "scalar": np.diag(1.0 / np.diag(np.linalg.inv(M0)))}.get(pp.input_map)
        # on-line payload: forgetting per tick, the bounds, the prior's information (a payload of 0 is worth that
        # many ticks of a unit regressor) and the first tick: once the start's transient (the FIFO's zero volts, the
        # observer converging) is over
        estimate = (math.exp(-Ts / pp.payload_memory_s), pp.payload_min_kg, pp.payload_max_kg, PRIOR_TICKS,
                    d + round(pp.payload_start_s / Ts), pp.estimate_friction,
                    pp.friction_scale_min - 1.0, pp.friction_scale_max - 1.0) if pp.estimate_payload else None
        self._constants = (np.concatenate([m.ravel() for m in (A, a, A_off, Phi, Gam, PS, K)]),
                           self.observer.kernel_arrays, pp.form == "smith" and d > 0, H, kt,
                           pp.omega_c**2, 2.0 * pp.zeta_c * pp.omega_c,
                           None if Mc is None else np.concatenate((Mc.ravel(), np.linalg.inv(Mc).ravel())), estimate)

    def bind(self, loop: Loop) -> None:
        """The kernel computes this law: its constants (model, prediction kernels, gains, input map) go into it."""
        loop.set_predictor(*self._constants)
        self._loop = loop

    @classmethod
    def reference_columns(cls, config: Config) -> Columns:
        """Per reference row: M(theta*) and M(theta*)^-1 (9 each, by rows) [kg m^2, 1/(kg m^2)] and the volts offset
        K2 N w* + (tau_bias(theta*, w*) + tau_fric(w*)) / kt (3) [V] of the nominal model (0 without feed-forward);
        with payload estimation also dM/dm (9) [m^2] and d tau_bias/dm (3) [N m/kg] (both exact: M and the bias are
        linear in the platform's mass; without feed-forward the bias's part is 0 too)."""
        dp, pp = config.drive, config.predictor
        dyn = DeltaDynamics(config.robot, rotor_inertia=dp.N**2 * dp.J_m)
        heavy = (DeltaDynamics(replace(config.robot, m_p=config.robot.m_p + 1.0), rotor_inertia=dp.N**2 * dp.J_m)
                 if pp.estimate_payload else None)  # dM/dm and d bias/dm: the model with 1 kg more, less the model
        kt, emf = dp.eta * dp.N * dp.K1 / dp.Ra, dp.K2 * dp.N

        def columns(th: np.ndarray, w: np.ndarray, _a: np.ndarray, p: np.ndarray) -> np.ndarray:
            M, bias = dyn.bias_many(th, w, p)
            off = emf * w + (bias + friction_torque(dp, w, np)) / kt if pp.feedforward else np.zeros_like(w)
            cols = [M.reshape(-1, 9), np.linalg.inv(M).reshape(-1, 9), off]
            if heavy is not None:
                M1, bias1 = heavy.bias_many(th, w, p)
                cols += [(M1 - M).reshape(-1, 9), (bias1 - bias) if pp.feedforward else np.zeros_like(w),
                         friction_torque(dp, w, np) if pp.feedforward else np.zeros_like(w)]
            return np.hstack(cols)
        return columns

    def reset(self) -> None:
        c, loop = self.ctx, self._loop
        self.observer.reset(c.theta_start)
        loop.predictor_reset()
        for j in range(c.d):  # the FIFO starts with zero volts: what they do, as the nominal model sees it
            loop.predictor_prime(j, c.reference.row(j), c.reference.columns(j))

    @property
    def payload(self) -> float:
        """The payload the law estimates beyond robot.m_p [kg] (NaN without ``estimate_payload``)."""
        return float(self._loop.xs[tick.X_INDEX["payload"]])

    @property
    def clamped_ticks(self) -> int:
        """Ticks an estimate (the payload, the friction scale) was held at one of its bounds."""
        return int(self._loop.ns[tick.N_INDEX["estimate_clamped"]])

    def estimates(self) -> dict[str, float] | None:
        """With ``estimate_payload``: the payload estimated beyond robot.m_p [kg], with ``estimate_friction`` the
        friction scale, and the ticks an estimate was held at a bound (each is reported: an estimate is never fed
        back beyond its bounds)."""
        if not self.options.estimate_payload:
            return None
        out: dict[str, float] = {"payload_kg": round(self.payload, 6), "clamped_ticks": self.clamped_ticks}
        if self.options.estimate_friction:
            out["friction_scale"] = round(1.0 + float(self._loop.xs[tick.X_INDEX["friction"]]), 6)
        return out

    @property
    def predicted(self) -> list[float]:
        """The [theta, w] the law expects at tick k + d, from its last tick [rad, rad/s]."""
        i = tick.X_INDEX["predicted"]
        return list(self._loop.xs[i:i + 6])

    def estimate(self) -> Estimate:
        return estimate_of(self.observer)
