"""GPI observer and Taylor predictor against closed forms."""
import math

import numpy as np
import pytest
from scipy.special import comb

from controller.observer import (
    GPIObserver, HurwitzError, discretise, poles_from_coefficients, poles_pairs, poles_real, taylor_weights,
)

TS = 1e-3


def _block(obs: GPIObserver, ch: int) -> np.ndarray:
    N = obs.size
    return obs.Phi[ch * N:(ch + 1) * N, ch * N:(ch + 1) * N]


@pytest.mark.parametrize("method, mapping", [("zoh", lambda s: np.exp(s * TS)), ("euler", lambda s: 1 + s * TS)])
@pytest.mark.parametrize("design", ["paper", "real"])
def test_discrete_poles_are_the_mapped_design_poles(method, mapping, design):
    if design == "paper":
        poles = [poles_pairs(5.0, w, 4) for w in (20.0, 22.0, 20.0)]
    else:
        poles = [poles_real(w, 8) for w in (30.0, 40.0, 50.0)]
    obs = GPIObserver(2, 5, [17.45] * 3, poles, TS, method)
    for ch in range(3):
        # characteristic polynomials (robust for repeated roots, unlike eigenvalues)
        got = np.poly(_block(obs, ch))
        want = np.poly(mapping(poles[ch])).real
        assert np.allclose(got, want, rtol=0, atol=1e-9)


def test_gains_reproduce_the_polynomials():
    obs = GPIObserver(2, 5, [1.0], [poles_real(30.0, 8)], TS)
    want = [comb(8, k) * 30.0**k for k in range(1, 9)]  # (s + w)^8 = sum C(8,k) w^k s^(8-k)
    assert np.allclose(obs.gains[0], want, rtol=1e-12)
    # (s^2 + b s + c)^4 by the multinomial theorem: sum 4!/(i! j! l!) s^(2i + j) b^j c^l
    b, c = 2 * 5.0 * 20.0, 400.0
    want = np.zeros(9)
    for i in range(5):
        for j in range(5 - i):
            l = 4 - i - j
            want[8 - (2 * i + j)] += math.factorial(4) / (math.factorial(i) * math.factorial(j) * math.factorial(l)) * b**j * c**l
    obs = GPIObserver(2, 5, [1.0], [poles_pairs(5.0, 20.0, 4)], TS)
    assert np.allclose(obs.gains[0], want[1:], rtol=1e-10)


def test_non_hurwitz_and_malformed_designs_are_refused():
    with pytest.raises(HurwitzError, match="zeta"):
        poles_pairs(-0.5, 20.0, 4)
    with pytest.raises(HurwitzError, match="not Hurwitz"):
        poles_from_coefficients([1.0, -1.0, 2.0])
    with pytest.raises(HurwitzError, match="monic"):
        poles_from_coefficients([2.0, 1.0])
    with pytest.raises(HurwitzError, match="degree 8"):
        GPIObserver(2, 5, [1.0], [poles_real(10.0, 6)], TS)
    assert issubclass(HurwitzError, ValueError)


def test_taylor_predictor_is_exact_for_polynomials_up_to_degree_p_minus_1():
    rng = np.random.default_rng(3)
    T = 0.01
    for p in (1, 3, 5):
        c = rng.normal(size=p)  # psi(t) = sum c_i t^i, degree p-1
        t = 0.37
        derivs = [np.polyval(np.polyder(c[::-1], j), t) if j else np.polyval(c[::-1], t) for j in range(p)]
        assert taylor_weights(p, T) @ derivs == pytest.approx(np.polyval(c[::-1], t + T), rel=1e-12)
    # and only up to that degree: a quintic is not predicted exactly with p = 5
    quintic = np.array([0, 0, 0, 0, 0, 1.0])
    derivs = [np.polyval(np.polyder(quintic[::-1], j), 1.0) if j else 1.0 for j in range(5)]
    assert abs(taylor_weights(5, 0.5) @ derivs - 1.5**5) > 1e-3


@pytest.mark.parametrize("kind", ["constant", "ramp", "cubic"])
def test_observer_estimates_polynomial_disturbances_on_the_pure_chain(kind):
    """theta'' = b0 v(t - T) + psi(t), ZOH input, integrated exactly; y0 = trapezoid of the samples."""
    coeffs = {"constant": [-80.0], "ramp": [-80.0, 15.0], "cubic": [-80.0, 15.0, -6.0, 1.5]}[kind]
    psi = np.polynomial.Polynomial(coeffs)
    b0, d, T = 17.45, 10, 0.01
    obs = GPIObserver(2, 5, [b0], [poles_real(60.0, 8)], TS)
    obs.reset([0.2])
    y0, th, om = 0.0, 0.2, 0.0
    hist = [0.0] * d
    for k in range(3000):
        t = k * TS
        v = 0.5 * math.sin(3 * t)
        hist.append(v)
        v_del = hist.pop(0)
        obs.update(np.array([v_del, y0]))
        # integrate exactly over [t, t + TS]: theta'' = b0 v_del + psi(t + s)
        acc = b0 * v_del + psi(np.polynomial.Polynomial([t, 1.0]))  # in local time s
        vel = acc.integ(lbnd=0, k=om)
        pos = vel.integ(lbnd=0, k=th)
        y0 += 0.5 * TS * (th + pos(TS))
        th, om = pos(TS), vel(TS)
    t = 3000 * TS
    z = obs.z[0]
    derivs = [psi.deriv(j)(t) if j else psi(t) for j in range(5)]
    assert z[0] == pytest.approx(derivs[0], abs=1e-6 * 80)
    assert obs.output(0)[0] == pytest.approx(th, abs=1e-9)
    assert obs.predict(taylor_weights(5, T))[0] == pytest.approx(psi(t + T), abs=1e-5 * 80)


@pytest.mark.parametrize("method", ["zoh", "euler"])
@pytest.mark.parametrize("N", [3, 8, 12])
def test_discretisation_equals_scipy_signal_bit_for_bit(method, N):
    """discretise() replaces scipy.signal.cont2discrete (whose import alone cost 0.86 s of start-up): same numbers."""
    from scipy.signal import cont2discrete

    rng = np.random.default_rng(N)
    for A in (np.eye(N, k=1), rng.normal(size=(N, N))):
        B = rng.normal(size=(N, 1))
        Ad, Bd, *_ = cont2discrete((A, B, np.eye(1, N), np.zeros((1, 1))), 1e-3, method=method)
        ad, bd = discretise(A, B, 1e-3, method)
        assert np.array_equal(ad, Ad)
        assert np.array_equal(bd, Bd)


def test_a_damped_observer_is_exact_on_the_damped_chain_with_a_constant_disturbance():
    """theta'' = -a theta' + b0 v + psi with psi constant (degree 0 < p): integrated exactly in closed form over each
    held sample, the damped observer's estimates converge to the state and psi; the undamped one does not."""
    a, b0, psi, Ts = 5.2, 1.0, -40.0, TS
    damped = GPIObserver(2, 2, [b0], [poles_real(60.0, 5)], Ts, damping=[a])
    plain = GPIObserver(2, 2, [b0], [poles_real(60.0, 5)], Ts)
    for obs in (damped, plain):
        obs.reset([0.2])
    y0, th, om = 0.0, 0.2, 0.0
    for k in range(4000):
        v = 3.0 * math.sin(2.0 * k * Ts)
        for obs in (damped, plain):
            obs.update(np.array([v, y0]))
        f = b0 * v + psi  # theta'' = -a om + f over the sample: om(s) = f/a + (om - f/a) e^(-a s)
        e = math.exp(-a * Ts)
        om_next = f / a + (om - f / a) * e
        th_next = th + f / a * Ts + (om - f / a) * (1.0 - e) / a
        # y0: the controller's trapezoid of the samples
        y0 += 0.5 * Ts * (th + th_next)
        th, om = th_next, om_next
    assert damped.output(0)[0] == pytest.approx(th, abs=1e-9)
    assert damped.output(1)[0] == pytest.approx(om, abs=1e-7)
    assert damped.z[0][0] == pytest.approx(psi, abs=1e-6 * abs(psi))
    assert abs(plain.z[0][0] - psi) > 1e-3 * abs(psi)  # the damping is then part of what it must estimate
