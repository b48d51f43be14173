"""``gpi-predictor``: a law that holds sub-millimetre tracking up to 100 ms of input delay on this rig.

The design of ../shared/notes/delay-robust-control.md (why the paper's scheme
stops near 20 ms: the part of psi driven by the other joints' commands cannot
be predicted), per tick k with the delay d samples, every reference quantity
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

import numpy as np

from delta_hil.core.dynamics import DeltaDynamics, friction_torque
from delta_hil.core.params import Config

from .laws import ControlLaw, Estimate, Triple, estimate_of
from .observer import GPIObserver, discretise, poles_real
from .trajectory import Columns

__all__ = ["GPIPredictor"]


class GPIPredictor(ControlLaw):
    """Decoupling input map, model feed-forward, damped GPI observer, prediction re-anchored on its estimate."""

    name = dbc_name = "gpi-predictor"
    own_observer = True
    ignores = ("controller.b0", "controller.preview", "controller.zeta_o", "controller.omega_o", "controller.zeta_c",
               "controller.omega_c", "controller.model_order", "controller.observer_poly",
               "controller.observer_coefficients", "controller.discretisation", "controller.velocity_filter_hz")
    ignores_hint = ("its input map, observer and gains are in [predictor] (input_map, observer_omega, model_order, "
                    "omega_c, zeta_c), and it always previews the reference")

    def __init__(self, ctl) -> None:
        super().__init__(ctl)
        dp, pp = ctl.config.drive, ctl.config.predictor
        self.options = pp
        self.kt = dp.eta * dp.N * dp.K1 / dp.Ra  # link torque per armature volt at standstill [N m/V]
        M0 = np.reshape(ctl.reference.columns(0)[0:9], (3, 3))  # M(theta_0), the start pose
        self.A = (self.kt * dp.K2 * dp.N + dp.viscous) * np.linalg.inv(M0) if pp.damping else np.zeros((3, 3))
        a = np.diag(self.A).copy()
        self.a = tuple(a.tolist())
        self._A = tuple(tuple(r) for r in self.A.tolist())
        # the coupling the observer's per-joint model leaves to psi
        self._A_off = tuple(tuple(r) for r in (self.A - np.diag(a)).tolist())
        Ts, d = ctl.Ts, ctl.d
        size = 3 + pp.model_order
        poles = poles_real(pp.observer_omega, size).tolist()
        self.observer = GPIObserver(2, pp.model_order, [1.0, 1.0, 1.0], [poles] * 3, Ts, "zoh", damping=a.tolist())
        self._obs_in = np.zeros(6)
        # prediction over H = d - 1 samples of x = [theta, w], x' = F x + G (u + A w* + psi_rest)
        F = np.zeros((6, 6))
        F[:3, 3:] = np.eye(3)
        F[3:, 3:] = -self.A
        G = np.zeros((6, 3))
        G[3:, :] = np.eye(3)
        Phi, Gam = discretise(F, G, Ts)
        self.H = H = max(0, d - 1)
        self.Phi, self.Gam = Phi, Gam  # one sample of the model (the Smith form's forward model)
        kernels = [np.linalg.matrix_power(Phi, H - 1 - i) @ Gam for i in range(H)]
        self.K = np.hstack(kernels) if H else np.zeros((6, 0))  # (6, 3H): inputs in time order
        # the state at k + 1 and the held psi_rest, in one product: [Phi^H | sum of the kernels] (6 x 9)
        self.PS = np.hstack((np.linalg.matrix_power(Phi, H), sum(kernels, np.zeros((6, 3)))))
        self._start = np.zeros(9)
        self.k1, self.k0 = 2.0 * pp.zeta_c * pp.omega_c, pp.omega_c**2
        # a constant input map, as (M, M^-1) rows: M(theta_0), or the effective b0 (input_gain's "effective",
        # kt M^-1(theta_0)_ii) as a diagonal M; None: M(theta*) from the reference columns
        Mc = {"matrix-start": M0, "scalar": np.diag(1.0 / np.diag(np.linalg.inv(M0)))}.get(pp.input_map)
        self._M_const = None if Mc is None else (Mc.tolist(), np.linalg.inv(Mc).tolist())

    # -- the input map along the reference -------------------------------------
    @classmethod
    def reference_columns(cls, config: Config) -> Columns:
        """Per reference row: M(theta*) and M(theta*)^-1 (9 each, by rows) [kg m^2, 1/(kg m^2)] and the volts offset
        K2 N w* + (tau_bias(theta*, w*) + tau_fric(w*)) / kt (3) [V] of the nominal model (0 without feed-forward)."""
        dp, ff = config.drive, config.predictor.feedforward
        dyn = DeltaDynamics(config.robot, rotor_inertia=dp.N**2 * dp.J_m)
        kt, emf = dp.eta * dp.N * dp.K1 / dp.Ra, dp.K2 * dp.N

        def columns(th: np.ndarray, w: np.ndarray, _a: np.ndarray, p: np.ndarray) -> np.ndarray:
            M, bias = dyn.bias_many(th, w, p)
            off = emf * w + (bias + friction_torque(dp, w, np)) / kt if ff else np.zeros_like(w)
            return np.hstack((M.reshape(-1, 9), np.linalg.inv(M).reshape(-1, 9), off))
        return columns

    def _map(self, k: int) -> tuple[tuple, tuple, list[float], Triple]:
        """(M, M^-1, volts offset, w*) of the input map at tick k, v = offset + M u / kt (plain floats)."""
        c = self.ctl.reference.columns(k)
        if self._M_const is None:
            M, Mi = (c[0:3], c[3:6], c[6:9]), (c[9:12], c[12:15], c[15:18])
        else:
            M, Mi = self._M_const
        return M, Mi, c[18:21], self.ctl.reference.row(k)[1]

    def _u_applied(self, k: int, v: Triple) -> Triple:
        """The acceleration the nominal model gives for the volts ``v`` applied at tick k."""
        _, (m0, m1, m2), off, _ = self._maps[k % self.R]
        kt = self.kt
        t0, t1, t2 = kt * (v[0] - off[0]), kt * (v[1] - off[1]), kt * (v[2] - off[2])
        return (m0[0] * t0 + m0[1] * t1 + m0[2] * t2, m1[0] * t0 + m1[1] * t1 + m1[2] * t2,
                m2[0] * t0 + m2[1] * t1 + m2[2] * t2)

    def reset(self) -> None:
        c = self.ctl
        d = c.d
        self.R = R = d + 1
        self.observer.reset(c.theta_start)
        self._maps: list = [None] * R  # the input map of ticks k .. k+d
        self._u = [(0.0, 0.0, 0.0)] * R  # u_app of ticks k .. k+d (by tick mod R)
        self._w = np.zeros((2 * R, 3))  # u_app + A w* of those ticks, twice: the horizon is one slice
        # Smith form: the forward model's state at ticks k+1 .. k+d (by tick mod R), run with the commands
        self._fwd = [np.concatenate((np.asarray(c.theta_start), np.zeros(3)))] * R
        for j in range(d):  # the FIFO starts with zero volts: what they do, as the nominal model sees it
            self._maps[j] = self._map(j)
            self._store(j, self._u_applied(j, (0.0, 0.0, 0.0)))
            self._fwd[(j + 1) % R] = self.Phi @ self._fwd[j % R] + self.Gam @ self._w[j % R]
        self._psi_rest: Triple = (0.0, 0.0, 0.0)
        self.predicted = [*c.theta_start, 0.0, 0.0, 0.0]

    def _store(self, k: int, u: Triple) -> None:
        i = k % self.R
        self._u[i] = u
        w, A = self._maps[i][3], self._A
        row = (u[0] + A[0][0] * w[0] + A[0][1] * w[1] + A[0][2] * w[2],
               u[1] + A[1][0] * w[0] + A[1][1] * w[1] + A[1][2] * w[2],
               u[2] + A[2][0] * w[0] + A[2][1] * w[1] + A[2][2] * w[2])
        self._w[i] = row
        self._w[i + self.R] = row

    def _update_observer(self, k: int) -> None:
        """The observer from tick k to k + 1: the input applied over [k, k + 1] and the output integral y0_k."""
        u, w = self._u[k % self.R], self._maps[k % self.R][3]
        inp, a, y0 = self._obs_in, self.a, self.ctl.y0
        inp[0], inp[1], inp[2] = u[0] + a[0] * w[0], u[1] + a[1] * w[1], u[2] + a[2] * w[2]
        inp[3], inp[4], inp[5] = y0[0], y0[1], y0[2]
        self.observer.update(inp)

    def estimate(self) -> Estimate:
        return estimate_of(self.observer)

    def volts(self, k: int, theta: Triple, est: Estimate | None) -> tuple[list[float], list[float]]:
        c, d = self.ctl, self.ctl.d
        if d:
            self._update_observer(k)  # the newest measurement first; the prediction starts at k + 1
        xs, N = self.observer.x.tolist(), self.observer.size
        th_hat, w_hat = (xs[1], xs[N + 1], xs[2 * N + 1]), (xs[2], xs[N + 2], xs[2 * N + 2])
        w_now = c.reference.row(k + 1 if d else k)[1]  # where the estimate is: tick k + 1 (k without delay)
        e0, e1, e2 = w_hat[0] - w_now[0], w_hat[1] - w_now[1], w_hat[2] - w_now[2]
        Ao = self._A_off
        psi_rest = (xs[3] + Ao[0][0] * e0 + Ao[0][1] * e1 + Ao[0][2] * e2,
                    xs[N + 3] + Ao[1][0] * e0 + Ao[1][1] * e1 + Ao[1][2] * e2,
                    xs[2 * N + 3] + Ao[2][0] * e0 + Ao[2][1] * e1 + Ao[2][2] * e2)
        if self.options.form == "smith" and d:  # forward model at k + d, plus the estimate's error against it at k + 1
            f_now, f_ahead = self._fwd[(k + 1) % self.R], self._fwd[(k + d) % self.R]
            pred = [f_ahead[i] + (th_hat[i] if i < 3 else w_hat[i - 3]) - f_now[i] for i in range(6)]
        elif self.H:
            start = self._start
            start[0:3], start[3:6], start[6:9] = th_hat, w_hat, psi_rest
            s = (k + 1) % self.R
            pred = (self.PS @ start + self.K @ self._w[s:s + self.H].ravel()).tolist()
        else:
            pred = [*th_hat, *w_hat]
        self.predicted = pred  # [theta, w] the law expects at tick k + d
        self._psi_rest = psi_rest
        self._maps[(k + d) % self.R] = m = self._map(k + d)
        M, _, off, _ = m
        th_r, w_r, a_r, _ = c.reference.row(k + d)
        A, k0, k1, kt = self._A, self.k0, self.k1, self.kt
        f0, f1, f2 = pred[3] - w_r[0], pred[4] - w_r[1], pred[5] - w_r[2]
        psi_p = [psi_rest[j] - (A[j][0] * f0 + A[j][1] * f1 + A[j][2] * f2) for j in range(3)]
        u = [a_r[j] - psi_p[j] - k1 * (pred[3 + j] - w_r[j]) - k0 * (pred[j] - th_r[j]) for j in range(3)]
        v = [off[j] + (M[j][0] * u[0] + M[j][1] * u[1] + M[j][2] * u[2]) / kt for j in range(3)]
        return v, psi_p

    def applied(self, k: int, v_applied: Triple) -> None:
        d = self.ctl.d
        self._store(k + d, self._u_applied(k + d, v_applied))
        if self.options.form == "smith" and d:  # the forward model one sample on, with this command and psi_rest held
            i = (k + d) % self.R
            self._fwd[(k + d + 1) % self.R] = self.Phi @ self._fwd[i] + self.Gam @ (self._w[i] + np.asarray(self._psi_rest))
        if not d:  # no delay: the command just computed acts over [k, k + 1]
            self._update_observer(k)

