"""GPI (extended-state) observer and the Taylor disturbance predictor (paper, section 2).

For each channel the chain y^(n) = b0 v(t - T) + psi(t) is observed through the
integral of the measured output, y0 = int y (Remark 1), with an internal model
of order p for psi. The state is ``[y0, y, y', ..., y^(n-1), z1, ..., zp]``
(N = n + 1 + p entries; z_j estimates psi^(j-1)), and the output-injection
gains are the coefficients of a Hurwitz polynomial of degree N.

Discretisation at the sample time Ts. The observer is a discrete observer of
the sampled chain, whose measurement is the controller's trapezoidal integral
y0 of the sampled output (modelled exactly, so a perfect model gives zero
estimation error): the model (A, B) is discretised by scipy (exact zero-order
hold by default, forward Euler as an option) and the output-injection gain is
placed so that the discrete error poles are the designed continuous poles
mapped by that discretisation: exp(s_i Ts) for ZOH, 1 + s_i Ts for Euler (for
which the gain is simply Ts times the continuous one). ZOH is the default
because it is exact for the piecewise-constant DAC input and for polynomial
disturbances of degree <= p - 1, and its poles stay inside the unit circle for
any Hurwitz design; Euler distorts the fast poles that the paper's zeta_o = 5
gives (-218 rad/s at omega_o = 22 maps to 0.78 instead of 0.80).

(Discretising the *continuous observer* with its measurement held over the
sample is not an option: with these gains the held measurement's sawtooth,
sampled in phase, biases psi_hat by hundreds of rad/s^2.)
"""
from __future__ import annotations

import array
import math
from collections.abc import Sequence

import numpy as np

from delta_hil.errors import InputError

from .fast import tick as _tick

__all__ = [
    "discretise",
    "HurwitzError",
    "poles_pairs",
    "poles_real",
    "poles_from_coefficients",
    "check_hurwitz",
    "GPIObserver",
    "taylor_weights",
]


class HurwitzError(InputError):
    """The characteristic polynomial is not Hurwitz (or not of the required degree)."""


def poles_pairs(zeta: float, omega: float, k: int) -> np.ndarray:
    """Roots of (s^2 + 2 zeta omega s + omega^2)^k (the paper's form, eq. 20)."""
    if zeta <= 0 or omega <= 0:
        raise HurwitzError(f"zeta and omega must be > 0 for a Hurwitz pair, got zeta={zeta}, omega={omega}")
    disc = np.sqrt(complex(zeta * zeta - 1.0))
    pair = [-zeta * omega + omega * disc, -zeta * omega - omega * disc]
    return np.array(pair * k)


def poles_real(omega: float, m: int) -> np.ndarray:
    """Roots of (s + omega)^m."""
    if omega <= 0:
        raise HurwitzError(f"omega must be > 0 for a Hurwitz (s + omega)^m, got {omega}")
    return np.full(m, -float(omega), dtype=complex)


def poles_from_coefficients(coeffs: Sequence[float]) -> np.ndarray:
    """Roots of a monic polynomial given highest power first; refuses a non-Hurwitz one."""
    c = np.asarray(coeffs, dtype=float)
    if c.ndim != 1 or c.size < 2 or not np.all(np.isfinite(c)):
        raise HurwitzError(f"polynomial coefficients must be a finite list, got {coeffs!r}")
    if c[0] != 1.0:
        raise HurwitzError(f"polynomial must be monic (leading coefficient 1), got {c[0]}")
    return check_hurwitz(np.roots(c).astype(complex).tolist())


def check_hurwitz(poles: Sequence[complex], degree: int | None = None) -> np.ndarray:
    """Validate poles: right count, conjugate-symmetric, all with negative real part."""
    r = np.asarray(poles, dtype=complex)
    if degree is not None and r.size != degree:
        raise HurwitzError(f"observer polynomial must have degree {degree}, got {r.size}")
    if not np.all(np.isfinite(r)):
        raise HurwitzError("poles must be finite")
    if np.any(r.real >= 0.0):
        worst = r[np.argmax(r.real)]
        raise HurwitzError(f"polynomial is not Hurwitz: root {worst:.4g} has real part >= 0")
    if np.max(np.abs(np.sort_complex(r) - np.sort_complex(r.conj())), initial=0.0) > 1e-9 * np.max(np.abs(r)):
        raise HurwitzError("poles must come in complex-conjugate pairs (real polynomial)")
    return r


def taylor_weights(p: int, horizon: float) -> np.ndarray:
    """Weights w with psi_hat(t + T) = w . z: w_j = T^(j-1)/(j-1)!, j = 1..p (eq. 8)."""
    return np.array([horizon**j / math.factorial(j) for j in range(p)])


def _observer_gain(Phi: np.ndarray, poly: np.ndarray, Ts: float) -> np.ndarray:
    """Ackermann's formula for the chain's output-injection gain, in time-scaled coordinates.

    With x_s,i = Ts^i x_i the chain's transition matrix has entries 1/(j-i)!,
    so the observability matrix is well conditioned even for N = 8.
    """
    N = Phi.shape[0]
    scale = Ts ** np.arange(N)
    Phis = Phi * scale[:, None] / scale[None, :]
    O = np.empty((N, N))
    row = np.zeros(N)
    row[0] = 1.0
    for i in range(N):
        O[i] = row
        row = row @ Phis
    P = np.zeros((N, N))
    for c in poly:  # Horner: p(Phi_s)
        P = P @ Phis + c * np.eye(N)
    e = np.zeros(N)
    e[-1] = 1.0
    Ls = P @ np.linalg.solve(O, e)
    return Ls / scale


def discretise(A: np.ndarray, B: np.ndarray, Ts: float, method: str = "zoh") -> tuple[np.ndarray, np.ndarray]:
    """(Ad, Bd) of x' = A x + B u sampled at Ts: exact for a held input ("zoh", the matrix exponential of
    [[A, B], [0, 0]] Ts) or forward Euler ("euler": I + A Ts, B Ts).

    The same computation as ``scipy.signal.cont2discrete`` (a test checks it bit for bit); importing
    ``scipy.signal`` alone cost 0.86 s of the controller's start-up.
    """
    n, m = A.shape[0], B.shape[1]
    if method == "zoh":
        from scipy.linalg import expm  # here, not at the top: a process that builds no observer (the launcher)
        # never imports scipy.linalg, the largest import of a node
        em = np.vstack((np.hstack((A, B)), np.zeros((m, n + m))))
        ms = expm(Ts * em)[:n, :]
        return ms[:, :n], ms[:, n:]
    if method == "euler":
        return np.eye(n) + Ts * A, Ts * B
    raise ValueError(f"discretisation must be 'zoh' or 'euler', got {method!r}")


class GPIObserver:
    """Bank of GPI observers, one per channel, updated together with one matrix product.

    Parameters: chain order ``n``, internal-model order ``p``, input gains ``b0``
    (one per channel), designed continuous poles ``poles`` (one array of
    n + 1 + p per channel, see :func:`poles_pairs`), sample time ``Ts`` [s],
    ``method`` ("zoh" or "euler") and an optional modelled ``damping`` a per
    channel [1/s]: y^(n) = -a y^(n-1) + b0 v + psi (the back-EMF and viscous
    friction a controller knows). Update form: predictor,
    x_{k+1} = Phi x_k + Gamma v_k + L (y0_k - x0_k).
    """

    def __init__(self, n: int, p: int, b0: Sequence[float], poles: Sequence[Sequence[complex]], Ts: float,
                 method: str = "zoh", damping: Sequence[float] | None = None) -> None:
        if n < 1 or p < 1:
            raise ValueError(f"chain order n and model order p must be >= 1, got n={n}, p={p}")
        if method not in ("zoh", "euler"):
            raise ValueError(f"discretisation must be 'zoh' or 'euler', got {method!r}")
        self.n, self.p, self.Ts, self.method = n, p, Ts, method
        self.size = N = n + 1 + p
        self.b0 = np.asarray(b0, dtype=float)
        self.channels = m = self.b0.size
        if len(poles) != m:
            raise ValueError(f"need one set of poles per channel ({m}), got {len(poles)}")
        self.poles = [check_hurwitz(r, N) for r in poles]
        mapped = [np.exp(r * Ts) if method == "zoh" else 1.0 + r * Ts for r in self.poles]
        #: continuous gains lambda_{N-1}..lambda_0 (the polynomial's coefficients) per channel
        self.gains = [np.poly(r).real[1:] for r in self.poles]
        #: designed discrete poles per channel
        self.discrete_poles = mapped
        A = np.eye(N, k=1)
        C = np.zeros((1, N))
        C[0, 0] = 1.0
        blocks, gus, gys = [], [], []
        self.damping = np.zeros(m) if damping is None else np.asarray(damping, dtype=float)
        for b0, zr, a in zip(self.b0, mapped, self.damping):
            B = np.zeros((N, 1))
            B[n, 0] = b0
            Aj = A.copy()
            Aj[n, n] = -a
            Ad, Bd = discretise(Aj, B, Ts, method)
            # y0 is the controller's trapezoidal integral of the sampled output, so model exactly
            # that: y0_{k+1} = y0_k + Ts/2 (y_k + y_{k+1}), with y_{k+1} from the model's next row
            Ad[0] = Ts / 2 * (Ad[1] + np.eye(N)[1])
            Ad[0, 0] += 1.0
            Bd[0] = Ts / 2 * Bd[1]
            L = _observer_gain(Ad, np.poly(zr).real, Ts).reshape(N, 1)
            blocks.append(Ad - L @ C)
            gus.append(Bd)
            gys.append(L)
        from scipy.linalg import block_diag
        self.Phi = block_diag(*blocks)
        self.Gamma_u = block_diag(*gus)
        self.Gamma_y = block_diag(*gys)
        # what the tick kernel reads: the blocks by rows, and the state, as flat float arrays; x is a numpy view of
        # the state (the kernel updates it in place)
        self.kernel_arrays = (array.array("d", np.concatenate([b.ravel() for b in blocks]).tolist()),
                              array.array("d", np.concatenate([g.ravel() for g in gus]).tolist()),
                              array.array("d", np.concatenate([g.ravel() for g in gys]).tolist()),
                              array.array("d", [0.0] * (m * N)), array.array("d", [0.0] * N), N)
        self.x = np.frombuffer(self.kernel_arrays[3], dtype=float)
        self._inputs = array.array("d", [0.0] * (2 * m))

    def reset(self, y: Sequence[float]) -> None:
        """Start from rest at output y: y0 = 0, y = y, all derivatives and z = 0."""
        self.x[:] = 0.0
        self.x.reshape(self.channels, self.size)[:, 1] = y

    @property
    def states(self) -> np.ndarray:
        """State per channel, shape (channels, n + 1 + p) (a view)."""
        return self.x.reshape(self.channels, self.size)

    def output(self, j: int) -> np.ndarray:
        """Estimate of y^(j) per channel, j = 0..n-1 (a view)."""
        return self.states[:, 1 + j]

    @property
    def z(self) -> np.ndarray:
        """Disturbance states z1..zp per channel, shape (channels, p) (a view)."""
        return self.states[:, self.n + 1:]

    def predict(self, weights: np.ndarray) -> np.ndarray:
        """Taylor prediction w . z per channel (see :func:`taylor_weights`)."""
        return self.z @ weights

    def update(self, inputs: np.ndarray) -> None:
        """Advance one sample; ``inputs`` = [v(t - T) per channel, y0 per channel].

        v(t - T) is the input the plant really received [V], y0 the integral of the measured output.
        """
        phi, gu, gy, x, work, size = self.kernel_arrays
        self._inputs[:] = array.array("d", [float(v) for v in inputs])
        _tick.observer_step(phi, gu, gy, x, self._inputs, work, self.channels, size)
