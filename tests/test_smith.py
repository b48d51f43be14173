"""The Smith loop on a perfect model: the delay-free loop shifted by T; with preview, no lag."""
import numpy as np
import pytest

from controller.loop import Controller
from delta_hil.model.params import Config


def run_chain(cfg: Config, seconds: float, psi=lambda t, om: 0.0) -> tuple[np.ndarray, np.ndarray, Controller]:
    """Plant = per-joint chain theta'' = b0 v(t - T) + psi, exact ZOH, measured without noise."""
    ctl = Controller(cfg, seconds)
    d, Ts = ctl.d, ctl.Ts
    b0 = np.array(ctl.b0)
    th, om = np.array(ctl.theta_start), np.zeros(3)
    fifo = [np.zeros(3)] * d
    out, codes = [], []
    for k in range(int(round(seconds / Ts))):
        out.append(th.copy())
        codes.append(ctl.step(th))
        fifo.append(np.array(ctl.v_applied))
        a = b0 * fifo.pop(0) + psi(k * Ts, om)
        th, om = th + Ts * om + 0.5 * Ts**2 * a, om + Ts * a
    return np.array(out), np.array(codes), ctl


@pytest.mark.parametrize("delay_ms", [10, 37])
def test_smith_loop_is_the_delay_free_loop_shifted_by_T(delay_ms):
    base = Config().replace(trajectory={"hold_s": 0.2, "line_s": 1.0, "ramp_s": 1.0})
    th0, codes0, _ = run_chain(base.replace(timing={"delay_s": 0.0}), 4.0)
    thT, codesT, ctl = run_chain(base.replace(timing={"delay_s": delay_ms * 1e-3}), 4.0)
    d = ctl.d
    moved = np.max(np.abs(th0 - th0[0]))
    assert moved > 0.3  # the line and the circle's start are covered
    assert np.max(np.abs(thT[d:] - th0[:-d])) < 1e-9 * moved
    assert np.array_equal(codesT, codes0)  # the same DAC codes, tick for tick


def test_smith_with_preview_tracks_without_lag():
    base = Config().replace(trajectory={"hold_s": 0.2, "line_s": 1.0, "ramp_s": 1.0}, timing={"delay_s": 0.02})
    th_plain, _, ctl = run_chain(base, 4.0)
    th_prev, _, _ = run_chain(base.replace(controller={"preview": True}), 4.0)
    ref = ctl.reference.sample(0, len(th_plain))[0]
    lag = np.max(np.abs(th_plain - ref))
    assert lag > 0.01  # the paper's form follows theta*(t - T)
    assert np.max(np.abs(th_plain[20:] - ref[:-20])) < 0.02 * lag
    assert np.max(np.abs(th_prev - ref)) < 0.02 * lag
