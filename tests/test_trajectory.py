"""Reference trajectory: closed-form derivatives against finite differences, smoothness at junctions."""
import numpy as np
import pytest

from controller.trajectory import CartesianPath, JointReference, blend
from delta_hil.model.kinematics import inverse_kinematics
from delta_hil.model.params import TrajectoryParams

PATH = CartesianPath(TrajectoryParams())
JOINTS = JointReference(PATH)
H = 1e-5


def test_blend_is_c4_smooth_and_monotone():
    for order in (1, 2):
        assert blend(0.0, order) == 0.0
        assert blend(1.0, order) == 0.0
    assert blend(0.0) == 0.0
    assert blend(1.0) == 1.0
    assert blend(0.5) == pytest.approx(0.5)
    taus = np.linspace(0, 1, 201)
    assert np.all(np.diff([blend(t) for t in taus]) >= 0)
    assert blend(1.0, -1) == pytest.approx(0.5)  # integral of s over [0, 1]
    # C4: s(h) = 126 h^5 + O(h^6) at both ends, so derivatives 1..4 vanish there; s is point-symmetric
    h = 1e-2
    assert blend(h) / h**5 == pytest.approx(126, rel=0.05)
    assert (1 - blend(1 - h)) / h**5 == pytest.approx(126, rel=0.05)
    for t in taus:
        assert blend(t) + blend(1 - t) == pytest.approx(1.0, abs=1e-12)


def test_paper_geometry_and_timing():
    tp = PATH.params
    p, pd, _ = PATH(0.5)
    assert np.allclose(p, [0, 0, -0.4])
    assert np.allclose(pd, 0)
    p, _, _ = PATH(tp.hold_s + tp.line_s)
    assert np.allclose(p, [0.2, 0, -0.4])
    for t in np.linspace(PATH.constant_speed_s, PATH.default_duration_s, 17):
        p, pd, _ = PATH(t)
        assert np.hypot(p[0], p[1]) == pytest.approx(0.2)
        assert p[2] == pytest.approx(-0.4)
        assert np.linalg.norm(pd) == pytest.approx(2 * np.pi * 0.2 / 4.0)
    assert PATH.default_duration_s == pytest.approx(15.0)
    turns = (PATH.default_duration_s - PATH.constant_speed_s) / tp.period_s
    assert turns >= 2


@pytest.mark.parametrize("t", [0.9, 1.3, 2.0, 2.7, 3.4, 4.1, 5.0, 6.3, 9.9, 14.2])
def test_cartesian_and_joint_derivatives_equal_finite_differences(t):
    p_m, _, _ = PATH(t - H)
    p_p, _, _ = PATH(t + H)
    p, pd, pdd = PATH(t)
    assert np.allclose((p_p - p_m) / (2 * H), pd, atol=1e-7)
    assert np.allclose((PATH(t + H)[1] - PATH(t - H)[1]) / (2 * H), pdd, atol=1e-6)
    th, thd, thdd, _ = JOINTS(t)
    assert np.allclose(th, inverse_kinematics(p), atol=1e-12)
    assert np.allclose((JOINTS(t + H)[0] - JOINTS(t - H)[0]) / (2 * H), thd, atol=1e-7)
    assert np.allclose((JOINTS(t + H)[1] - JOINTS(t - H)[1]) / (2 * H), thdd, atol=1e-5)


@pytest.mark.parametrize("junction", ["hold_end", "line_end", "ramp_end"])
def test_c2_at_every_junction(junction):
    tp = PATH.params
    t = {"hold_end": tp.hold_s, "line_end": tp.hold_s + tp.line_s, "ramp_end": PATH.constant_speed_s}[junction]
    eps = 1e-7
    for k in range(3):  # position, velocity and acceleration are continuous, for p* and theta*
        assert np.allclose(PATH(t - eps)[k], PATH(t + eps)[k], atol=1e-5)
        assert np.allclose(JOINTS(t - eps)[k], JOINTS(t + eps)[k], atol=1e-5)


def test_hold_and_point_to_point():
    hold = CartesianPath(TrajectoryParams(kind="hold"))
    assert np.allclose(hold(3.0)[0], [0, 0, -0.4])
    assert np.allclose(hold(3.0)[1], 0)
    ptp = CartesianPath(TrajectoryParams(kind="point", target_m=(0.05, 0.1, -0.45), hold_s=0.5, line_s=1.0))
    assert np.allclose(ptp(0.2)[0], [0, 0, -0.4])
    assert np.allclose(ptp(1.5)[0], [0.05, 0.1, -0.45])
    assert np.allclose(ptp(2.0)[1], 0)
    assert ptp.default_duration_s == pytest.approx(2.5)


@pytest.mark.parametrize("kind", ["paper", "hold", "point"])
def test_the_path_repeats_itself_from_where_it_says(kind):
    """CartesianPath.repeats_s is what lets the joint-limit check of a run of any length stop at t0 + period."""
    path = CartesianPath(TrajectoryParams(kind=kind))
    t0, period = path.repeats_s
    ts = t0 + np.linspace(0.0, 3 * max(period, 1.0), 37)
    ref = JointReference(path)
    later = ts + (period if period else 7.3)
    for a, b in zip(ref.sample(ts), ref.sample(later)):
        assert np.allclose(a, b, rtol=0, atol=1e-9)
    if kind == "paper":  # and not earlier: the ramp is still speeding up a little before t0
        early = t0 - 0.5
        assert not np.allclose(ref(early)[1], ref(early + period)[1], atol=1e-6)


def test_the_reference_table_in_chunks_is_the_whole_run_table():
    """Rows equal one vectorised sample of the whole run (to rounding: batched sampling rounds by batch), rows past
    the end repeat the last, chunks behind the loop are dropped, and the same chunking gives the same rows twice."""
    from controller.trajectory import ReferenceTable

    n, Ts = 9000, 1e-3
    whole = JOINTS.sample(np.arange(n) * Ts)
    table = ReferenceTable(JOINTS, Ts, n, chunk=1000)
    rows = [table.row(k) for k in range(n + 5)]
    for i, col in enumerate(whole):
        got = np.array([r[i] for r in rows])
        assert np.allclose(got[:n], col, rtol=1e-12, atol=1e-12)
        assert np.array_equal(got[n:], np.repeat(got[n - 1:n], 5, axis=0))
    assert len(table._chunks) <= 2  # memory does not grow with the run
    again = ReferenceTable(JOINTS, Ts, n, chunk=1000)
    assert all(again.row(k) == rows[k] for k in range(0, n, 7))  # deterministic: lockstep and sim see the same rows


def test_a_chunk_a_late_worker_delivers_behind_the_loop_is_not_kept():
    """The race CI met once: the worker sampling chunk c finishes after the loop filled c itself and moved on; what
    it delivers then must not stay in memory behind the loop."""
    from controller.trajectory import ReferenceTable

    table = ReferenceTable(JOINTS, 1e-3, 9000, chunk=1000)
    for k in range(0, 5000, 7):
        table.row(k)
    assert {3, 4} <= set(table._chunks) <= {3, 4, 5}  # 5: the worker's sample ahead, if it has finished yet
    table._fill(1)  # what the late worker does
    table._fill(5)  # a chunk ahead is still welcome
    assert sorted(table._chunks) == [3, 4, 5]


def test_the_reference_table_carries_a_laws_columns_row_by_row():
    """A law's columns (here the gravity feed-forward of the pd law) read per tick, across chunks sampled by the
    worker, equal the scalar nominal model at each row's reference pose, and a table without columns says so."""
    from controller.laws import PD
    from controller.trajectory import ReferenceTable
    from delta_hil.model.dynamics import DeltaDynamics
    from delta_hil.model.params import Config

    cfg = Config()
    dyn, volts_per_nm = DeltaDynamics(cfg.robot), cfg.drive.Ra / (cfg.drive.N * cfg.drive.K1)
    n, Ts = 5000, 1e-3
    table = ReferenceTable(JOINTS, Ts, n, chunk=700, columns=PD.reference_columns(cfg))
    for k in range(0, n + 3, 37):
        th = table.row(k)[0]
        assert np.allclose(table.columns(k), dyn.gravity_torque(th) * volts_per_nm, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="no columns"):
        ReferenceTable(JOINTS, Ts, 10).columns(0)
