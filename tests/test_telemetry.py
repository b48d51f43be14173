"""The row files: a ring buffer that loses nothing, late updates, skipped ticks, and reading a run back in chunks."""
import csv
import io

import numpy as np
import pytest

from delta_hil.runtime.telemetry import GROUPS, RowStream, RunRows, Telemetry, read_rows, write_csv


def _stream(tmp_path, name="a.rows", groups=("theta_true", "missed"), **kw):
    return RowStream(tmp_path / name, groups, 1e-3, **kw)


def test_every_recorded_row_reaches_the_file_in_tick_order_through_a_small_ring(tmp_path):
    rows = _stream(tmp_path, lag=16, block=4)  # a ring of 24 rows for 1000 ticks
    for k in range(1000):
        rows.record(k, {"theta_true": (k, -k, 0.5 * k)})
        rows.record(k, {"missed": float(k % 7 == 0)})
    assert rows.ring.shape[0] == 24  # memory does not grow with the run
    rows.close()
    ticks, groups = read_rows(tmp_path / "a.rows")
    assert np.array_equal(ticks, np.arange(1000))
    assert np.array_equal(groups["theta_true"], np.column_stack([np.arange(1000), -np.arange(1000), 0.5 * np.arange(1000)]))
    assert np.array_equal(groups["missed"][:, 0], (np.arange(1000) % 7 == 0).astype(float))


def test_a_late_update_lands_while_the_row_is_in_the_ring_and_is_refused_after(tmp_path):
    rows = _stream(tmp_path, lag=16, block=4)
    for k in range(40):
        rows.record(k, {"missed": 0.0})
    assert rows.get(30, "theta_true") is not None
    assert np.isnan(rows.get(30, "theta_true"))
    assert rows.update(30, "missed", 1.0)  # within the lag
    assert not rows.update(2, "missed", 1.0)
    assert rows.get(2, "missed") is None  # already written
    rows.close()
    _, groups = read_rows(tmp_path / "a.rows")
    assert groups["missed"][30, 0] == 1.0
    assert groups["missed"][2, 0] == 0.0


def test_skipped_ticks_are_rows_of_nan_even_past_the_ring(tmp_path):
    rows = _stream(tmp_path, lag=16, block=4)
    for k in (*range(5), *range(300, 305)):  # a jump of 295 ticks over a ring of 24
        rows.record(k, {"theta_true": (1.0, 2.0, 3.0), "missed": 0.0})
    rows.close()
    ticks, groups = read_rows(tmp_path / "a.rows")
    assert np.array_equal(ticks, np.arange(305))
    recorded = np.isfinite(groups["theta_true"][:, 0])
    assert np.array_equal(np.flatnonzero(recorded), np.r_[0:5, 300:305])


def test_a_run_read_back_in_chunks_equals_the_same_telemetry_in_memory(tmp_path):
    """Two nodes' row files joined by tick: chunks, a window, a thinned copy and telemetry.csv agree with one
    in-memory Telemetry of the same rows (the launcher reads a run this way, so it never holds it whole)."""
    n, rng = 5000, np.random.default_rng(1)
    names = [g for g, *_ in GROUPS]
    mem = Telemetry(n, 1e-3)
    plant = RowStream(tmp_path / "plant.rows", ("theta_true", "p_true"), 1e-3)
    ctl = RowStream(tmp_path / "controller.rows", tuple(g for g in names if g not in ("theta_true", "p_true")), 1e-3)
    for k in range(n):
        signals = {g: rng.normal(size=3) for g in names}
        mem.record(k, signals)
        plant.record(k, {g: signals[g] for g in ("theta_true", "p_true")})
        if k >= 3:  # the controller's first rows are missing
            ctl.record(k, {g: v for g, v in signals.items() if g not in ("theta_true", "p_true")})
    plant.close()
    ctl.close()
    for g in names:
        if g not in ("theta_true", "p_true"):
            mem.data[g][:3] = np.nan
    disk = RunRows([tmp_path / "controller.rows", tmp_path / "plant.rows"], 1e-3, n)
    assert disk.n == n
    for a, b in zip(disk.chunks(1234), mem.chunks(1234)):
        assert a.k0 == b.k0
        assert np.array_equal(a.t, b.t)
        for g in names:
            assert np.array_equal(a[g], b[g], equal_nan=True)
    w = disk.window(4990, 6000)
    assert w.n == 10
    assert np.array_equal(w["v_cmd"], mem["v_cmd"][4990:], equal_nan=True)
    thin, thin_mem = disk.decimated(700), mem.decimated(700)
    assert thin.n == thin_mem.n <= 700
    assert np.array_equal(thin.t, thin_mem.t)
    assert np.array_equal(thin["p_ref"], thin_mem["p_ref"], equal_nan=True)
    write_csv(disk, tmp_path / "disk.csv")
    write_csv(mem, tmp_path / "mem.csv")
    assert (tmp_path / "disk.csv").read_text() == (tmp_path / "mem.csv").read_text()


def test_telemetry_csv_is_what_pythons_csv_writer_writes_of_each_value_to_nine_digits(tmp_path):
    rng = np.random.default_rng(7)
    mem = Telemetry(40, 1e-3, k0=5)
    special = [np.nan, np.inf, -np.inf, -0.0, 0.0, 1e-300, -2.5e300, 123456789.123456, 0.1, 1 / 3]
    for k in range(40):
        mem.record(k, {g: rng.normal(scale=10.0 ** rng.integers(-8, 9), size=3) for g, *_ in GROUPS})
    mem.data["v_cmd"][:10] = np.array(special).reshape(-1, 1)
    mem.data["estimate"][20:] = np.nan  # a group the law does not fill
    write_csv(mem, tmp_path / "t.csv")
    expected = io.StringIO(newline="")
    w = csv.writer(expected)
    w.writerow(next(csv.reader(open(tmp_path / "t.csv", newline=""))))
    table = np.column_stack([mem.t] + [mem[g] * f for g, _, f, _ in GROUPS])
    w.writerows((f"{v:.9g}" for v in row) for row in table)
    assert (tmp_path / "t.csv").read_bytes() == expected.getvalue().encode()
    back = np.genfromtxt(tmp_path / "t.csv", delimiter=",", skip_header=1)
    assert back.shape == table.shape
    assert np.allclose(back, table, rtol=1e-8, atol=0, equal_nan=True)


def test_a_torn_last_row_and_a_missing_file_are_tolerated(tmp_path):
    rows = _stream(tmp_path, "plant.rows")
    for k in range(10):
        rows.record(k, {"theta_true": (1.0, 2.0, 3.0), "missed": 0.0})
    rows.close()
    with open(tmp_path / "plant.rows", "ab") as fh:
        fh.write(b"\x00" * 12)  # a SIGKILL in the middle of a write
    disk = RunRows([tmp_path / "controller.rows", tmp_path / "plant.rows"], 1e-3, 100)
    assert disk.n == 10
    part = next(disk.chunks())
    assert np.all(np.isnan(part["v_cmd"]))
    assert part["theta_true"][9, 2] == 3.0


@pytest.mark.parametrize("cut", [0, 1])
def test_reading_rows_from_an_offset(tmp_path, cut):
    rows = _stream(tmp_path)
    for k in range(50):
        rows.record(k + 7, {"missed": float(k)})
    rows.close()
    ticks, groups = read_rows(tmp_path / "a.rows", 20 + cut, 5)
    assert list(ticks) == list(range(27 + cut, 32 + cut))
    assert list(groups["missed"][:, 0]) == list(range(20 + cut, 25 + cut))


@pytest.mark.hil
@pytest.mark.slow
def test_the_nodes_memory_does_not_grow_with_the_run(tmp_path):
    """The short soak (bench/soak.py runs the hour): 20 s more of a run that is already longer than one reference
    chunk (16384 ticks) move each node's peak resident memory by less than 4 MB; whole-run tables would add about
    7 MB (plant) and 20 MB (controller), from their sizes."""
    import json

    from delta_hil.app.cli import main

    peaks = {}
    for seconds in (20, 40):
        out = tmp_path / f"run{seconds}"
        assert main(["run", "--mode", "lockstep", "--duration", str(seconds), "--out", str(out), "--no-plots"]) == 0
        report = json.loads((out / "report.json").read_text())
        assert report["ticks"] == seconds * 1000
        peaks[seconds] = report["memory"]
    for node in ("plant", "controller"):
        grew = peaks[40][f"{node}_max_rss_mb"] - peaks[20][f"{node}_max_rss_mb"]
        assert grew < 4.0, f"{node}: {peaks}"


@pytest.mark.hil
@pytest.mark.slow
def test_a_killed_plants_streamed_rows_become_the_report_and_the_telemetry(tmp_path):
    """SIGKILL of the plant at t = 2 s: no plant.json, but its streamed rows are read back. The report ends at the
    last row the plant wrote (at most 0.15 s before the kill), and telemetry.csv holds every one of them."""
    import json

    from delta_hil.app.cli import main

    out = tmp_path / "killed"
    assert main(["run", "--mode", "lockstep", "--duration", "4", "--out", str(out), "--no-plots",
                 "--fault", "kill:node=plant,at=2.0"]) == 1
    r = json.loads((out / "report.json").read_text())
    assert r["status"] == "fault"
    assert "the plant wrote no results" in r["reason"]
    assert 1850 <= r["ticks"] <= 2000
    assert r["ended_at_s"] == pytest.approx(r["ticks"] * 1e-3)
    rows = (out / "telemetry.csv").read_text().splitlines()
    assert len(rows) == r["ticks"] + 1
    assert "tracking" in r  # figures over the rows both nodes recorded


def test_a_row_file_on_a_full_disk_stops_taking_rows_says_why_and_never_raises(tmp_path, monkeypatch):
    """The writer thread meets ENOSPC: the node goes on, close() does not raise, error and rows_lost say it."""
    import errno

    from delta_hil.runtime.telemetry import RowStream
    rows = RowStream(tmp_path / "plant.rows", ["theta_true"], 1e-3, lag=2, block=2)

    class Full:
        def write(self, data):
            raise OSError(errno.ENOSPC, "No space left on device")

        def flush(self):
            raise OSError(errno.ENOSPC, "No space left on device")

        def close(self):
            raise OSError(errno.ENOSPC, "No space left on device")

        def fileno(self):
            raise OSError(errno.EBADF, "no file")

    real = rows._fh
    rows._fh = Full()
    for k in range(40):
        rows.record(k, {"theta_true": (0.1, 0.2, 0.3)})
    rows.close()
    real.close()
    assert rows.error == "plant.rows: No space left on device"
    assert rows.rows_lost == 40
