"""The experiment page (``run --live``, ``view``) in a real browser, its token, and the MF4 bus log.

The browser is Debian's Chromium driven by Playwright (``.ci/run`` installs both); the tests that need it skip
with the reason where neither can start. Everything is served on 127.0.0.1.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import urllib.error
import urllib.request
from pathlib import Path

import can
import pytest

from delta_hil.app.cli import main
from delta_hil.errors import install_hint
from delta_hil.bus.protocol import Codec

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
#: what the machine's notes say Chromium needs as root in a closed network
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]
URL = re.compile(r"(http://127\.0\.0\.1:\d+/\?token=[\w-]+)")


@pytest.fixture(scope="module")
def browser():
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("playwright is not installed (pip install -e '.[test]')")
    if not os.path.exists(CHROMIUM):
        pytest.skip("no Chromium here (Debian's chromium package; .ci/run installs it)")
    with sync_playwright() as p:
        try:
            b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        except Exception as exc:  # a browser that cannot start here
            pytest.skip(f"Chromium does not start: {exc}")
        yield b
        b.close()


class Page:
    """A browser page on one of our URLs. ``wait(js)`` waits for a condition for as long as a loaded machine may
    need (the page polls at 20 Hz; how soon it gets there is not what these tests are about) and, if it never comes,
    fails with what the page itself reported: its JavaScript errors and failed polls."""

    LIMIT_MS = 120_000

    def __init__(self, browser, url: str) -> None:
        self.page = browser.new_page()
        self.errors: list[str] = []
        self.page.on("pageerror", lambda exc: self.errors.append(f"page error: {exc}"))
        self.page.on("console", lambda m: self.errors.append(m.text) if m.type == "error" else None)
        self.page.goto(url, timeout=self.LIMIT_MS)  # the page's 4.8 MB of plotly.js

    def wait(self, condition: str) -> None:
        from playwright.sync_api import TimeoutError as PageTimeout

        try:
            self.page.wait_for_function(condition, timeout=self.LIMIT_MS)
        except PageTimeout:
            raise AssertionError(f"the page never got to {condition!r}; it reported: {self.errors[-10:]}") from None

    def __getattr__(self, name: str):
        return getattr(self.page, name)


def _start(args: list[str], cwd: Path, max_files: int | None = None) -> tuple[subprocess.Popen, str]:
    """A delta-hil command that serves a page, and the page's URL from its output; ``max_files``: its limit of open
    file descriptors."""
    def limit() -> None:
        if max_files is not None:
            import resource
            resource.setrlimit(resource.RLIMIT_NOFILE, (max_files, max_files))

    proc = subprocess.Popen([sys.executable, "-c", "import sys; from delta_hil.app.cli import main; sys.exit(main())", *args], cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, preexec_fn=limit)
    lines = []
    for line in proc.stdout:
        lines.append(line)
        if m := URL.search(line):
            return proc, m.group(1)
    proc.wait()
    raise AssertionError("no page URL in its output:\n" + "".join(lines))


@pytest.mark.slow
def test_the_live_page_shows_the_run_and_its_stop_ends_it_in_the_safe_state(browser, tmp_path):
    """During a lockstep run the page's plots receive data and its banner says running; the stop ends the run
    aborted, with every file written, and the plant's last status says the amplifiers are off."""
    out = tmp_path / "run"
    # long enough that the stop, not the end, ends it, however slowly the page loads on a loaded machine
    proc, url = _start(["run", "--mode", "lockstep", "--duration", "600", "--no-plots", "--live", "--out", str(out)], tmp_path)
    try:
        page = Page(browser, url)
        page.wait("Number(document.getElementById('plots').dataset.points || 0) >= 25")
        page.wait("Number(document.getElementById('plots').dataset.rowPoints || 0) >= 25")
        assert page.get_attribute("#banner", "data-state") == "running"
        assert json.loads(page.get_attribute("#detail", "data-by-cause")).keys() == {"controller", "plant", "bus"}
        assert page.get_attribute("body", "data-errors") is None, page.errors
        page.click("#stop")
        rest = proc.communicate(timeout=60)[0]
    finally:
        proc.kill()
    assert proc.returncode == 1, rest
    report = json.loads((out / "report.json").read_text())
    assert report["status"] == "aborted"
    assert "stopped from the live page" in report["reason"]
    assert report["duration_s"] < 600
    # lockstep with the page: the nodes leave the browser its share of the CPUs
    assert {report["realtime"][n]["scheduling"] for n in ("plant", "controller")} == {"normal scheduling"}
    for name in ("telemetry.csv", "bus.blf", "plant.json", "controller.json"):
        assert (out / name).is_file(), name
    codec = Codec()
    last = None
    for f in can.BLFReader(str(out / "bus.blf")):
        got = codec.decode(f)
        if got and got[0] == "PlantStatus":
            last = got[1]
    assert last is not None
    assert str(last["Amplifiers"]) == "disabled"  # the safe state, said on the bus
    assert str(last["Mode"]) == "aborted"


@pytest.mark.slow
def test_view_shows_the_figures_of_the_report(browser, tmp_path):
    """``view`` on a finished run: its plots hold the run's samples and its table the report's Cartesian RMS."""
    run = tmp_path / "sim"
    assert main(["sim", "--duration", "3", "--no-plots", "--out", str(run)]) == 0
    report = json.loads((run / "report.json").read_text())
    proc, url = _start(["view", str(run)], tmp_path)
    try:
        page = Page(browser, url)
        page.wait("Number(document.getElementById('plots').dataset.points || 0) > 0")
        shown = float(page.get_attribute("#figures", "data-cartesian-rms"))
        assert shown == pytest.approx(report["tracking"]["cartesian_rms_mm"])
        assert f"{report['tracking']['cartesian_rms_mm']:.3f} mm" in page.inner_text("#figures")
        assert page.get_attribute("#banner", "data-state") == "completed"
        assert page.is_hidden("#stop")  # a finished run has nothing to stop
        assert page.get_attribute("body", "data-errors") is None, page.errors
    finally:
        proc.kill()
        proc.wait()


def test_a_wrong_token_is_refused_and_the_page_binds_to_loopback(tmp_path):
    """Every route needs the token and a Host header naming the address served; the socket is bound to 127.0.0.1."""
    run = tmp_path / "sim"
    assert main(["sim", "--duration", "0.5", "--no-plots", "--out", str(run)]) == 0
    proc, url = _start(["view", str(run)], tmp_path)
    try:
        base, token = url.split("/?token=")
        for path in ("/", "/data?since=0", "/plotly.min.js", "/data?since=0&token=" + "x" * len(token),
                     "/?token=%C3%A9", "/data?since=0&token=%C3%A9", "/plotly.min.js?token=" + token + "%C3%A9"):
            with pytest.raises(urllib.error.HTTPError) as refused:
                urllib.request.urlopen(base + path, timeout=10)
            assert refused.value.code == 403, path
        with urllib.request.urlopen(f"{base}/data?since=0&token={token}", timeout=10) as r:
            assert json.load(r)["report"]["status"] == "completed"
        port = base.rpartition(":")[2]
        for host, code in ((f"localhost:{port}", 200), ("LOCALHOST", 200), (f"127.0.0.1:{port}", 200),
                           (f"evil.example:{port}", 403), ("127.0.0.1.evil.example", 403), ("", 403)):
            asked = urllib.request.Request(f"{base}/data?since=0&token={token}", headers={"Host": host})
            try:
                got = urllib.request.urlopen(asked, timeout=10).status
            except urllib.error.HTTPError as exc:  # a DNS name rebound to 127.0.0.1 still names its own host
                got = exc.code
            assert got == code, host
        stop = urllib.request.Request(f"{base}/stop?token={token}", method="POST")
        with pytest.raises(urllib.error.HTTPError) as nothing:
            urllib.request.urlopen(stop, timeout=10)
        assert nothing.value.code == 409  # a view has no run to stop
        assert base.startswith("http://127.0.0.1:")
    finally:
        proc.kill()
        proc.wait()


@pytest.mark.hil
@pytest.mark.slow
def test_idle_connections_to_the_live_page_cannot_make_the_run_lose_its_results(tmp_path):
    """600 idle TCP connections to run --live's port, the run limited to 256 open files: the server closes what is
    over its limit as it accepts it and the rest once they have sent no request for REQUEST_WITHIN_S, the page still
    stops the run, and the run's report and telemetry are written (uvicorn alone kept every connection: the launcher
    ran out of descriptors and wrote nothing)."""
    import resource
    import time

    from delta_hil.app.live import REQUEST_WITHIN_S

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft < 1000:
        resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, 4096), hard))
    out = tmp_path / "run"
    proc, url = _start(["run", "--mode", "lockstep", "--duration", "600", "--no-plots", "--live", "--out", str(out)],
                       tmp_path, max_files=256)
    clients: list[socket.socket] = []
    try:
        host, port = url.split("//")[1].split("/")[0].rsplit(":", 1)
        for _ in range(600):
            try:
                clients.append(socket.create_connection((host, int(port)), timeout=2))
            except OSError:
                pass  # refused or reset under the burst: not kept either
        time.sleep(REQUEST_WITHIN_S + 2.0)
        assert proc.poll() is None  # the run goes on
        still_open = 0
        for c in clients:
            c.setblocking(False)
            try:
                still_open += c.recv(1) != b""
            except BlockingIOError:
                still_open += 1  # open, nothing sent
            except OSError:
                pass  # reset by the server
        base, token = url.split("/?token=")
        with urllib.request.urlopen(urllib.request.Request(f"{base}/stop?token={token}", method="POST"), timeout=30) as r:
            assert json.load(r) == {"stopping": True}
        rest = proc.communicate(timeout=120)[0]
    finally:
        for c in clients:
            c.close()
        proc.kill()
        proc.wait()
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
    assert still_open == 0, f"{still_open} of {len(clients)} idle connections still open"
    assert proc.returncode == 1, rest[-2000:]  # aborted, from the page
    report = json.loads((out / "report.json").read_text())
    assert report["status"] == "aborted" and "stopped from the live page" in report["reason"]
    assert (out / "telemetry.csv").is_file()


@pytest.mark.parametrize("damage, note", [
    ({"config": None}, "config is not an object"), ({"bus": "x"}, "bus is not an object"),
    ({"ticks": "many"}, "ticks is not a number of ticks"), ({"config": {"timing": [1]}, "tracking": 3}, "tracking is not"),
    ({"mode": "realtime"}, "timing rows cannot be read"),
])
def test_view_reads_a_damaged_run_folder_and_says_what_it_left_out(tmp_path, damage, note):
    """A report.json whose sections are of the wrong type, or damaged row files of a real-time run: the view's data
    is read, and its note names what was left out (no traceback)."""
    from delta_hil.app.live import read_run

    run = tmp_path / "sim"
    assert main(["sim", "--duration", "0.3", "--no-plots", "--out", str(run)]) == 0
    report = json.loads((run / "report.json").read_text())
    (run / "report.json").write_text(json.dumps({**report, **damage}))
    (run / "plant.rows").write_bytes(b"\x00" * 10)
    (run / "plant.rows.json").write_text("{not json")
    data = read_run(run)
    assert note in data["state"]["note"]
    assert len(data["series"]["t"]) == data["seq"] > 0


def test_view_of_a_run_stopped_before_its_first_tick_and_of_a_report_that_is_not_one(tmp_path, capsys):
    """A run stopped at t = 0 leaves telemetry.csv with its header alone: the view has no samples and no error. A
    report.json that is not an object is one line, exit 2, before a port is taken."""
    from delta_hil.app.live import read_run

    run = tmp_path / "sim"
    assert main(["sim", "--duration", "0.3", "--no-plots", "--out", str(run)]) == 0
    header = (run / "telemetry.csv").read_text().splitlines()[0]
    (run / "telemetry.csv").write_text(header + "\n")
    data = read_run(run)
    assert data["seq"] == 0 and data["series"]["t"] == [] and data["series"]["theta_ref"] == [[], [], []]
    (run / "report.json").write_text("[]")
    capsys.readouterr()
    assert main(["view", str(run)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "report.json is not a run's report (a JSON object), it holds a list" in err


def test_a_run_folder_path_with_markup_is_shown_as_text_not_run_as_script(tmp_path):
    """view of a run whose folder path holds markup: the page's title and its configuration carry the path as
    text (escaped), never as a tag that could read the token."""
    run = tmp_path / "x" / "run</title><script>document.title=TOKEN</script>"
    assert main(["sim", "--duration", "0.3", "--no-plots", "--out", str(run)]) == 0
    proc, url = _start(["view", str(run)], tmp_path)
    try:
        with urllib.request.urlopen(url, timeout=10) as r:
            page = r.read().decode()
    finally:
        proc.kill()
        proc.wait()
    head = page.split("</head>")[0]
    assert "<script>document.title" not in page
    assert "run&lt;/title&gt;&lt;script&gt;document.title=TOKEN&lt;" in head
    assert head.count("<title>") == 1 and head.count("</title>") == 1


def test_a_port_in_use_is_one_line_and_nothing_starts(tmp_path, capsys):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        out = tmp_path / "run"
        assert main(["run", "--mode", "lockstep", "--duration", "1", "--live", str(port), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert f"127.0.0.1:{port}" in err[0]
    assert not out.exists()


@pytest.mark.parametrize("command", [["run", "--live", "--live-host"], ["view", "{out}", "--host"], ["monitor", "--host"]])
def test_an_empty_page_address_is_one_line_and_nothing_starts(tmp_path, capsys, command):
    """An empty address bound every interface and warned "served on :"."""
    out = tmp_path / "run"
    assert main([*(a.format(out=tmp_path) for a in command), "", "--duration", "0.2"] if command[0] == "run"
                else [*(a.format(out=tmp_path) for a in command), " "]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "an empty address" in err[0], err
    assert not out.exists()


def test_view_of_a_folder_that_is_not_a_run_is_one_line(tmp_path, capsys):
    assert main(["view", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "not a run folder" in err[0]
    assert "report.json" in err[0]


@pytest.mark.parametrize("missing, argv", [("starlette", ["run", "--live"]), ("asammdf", ["run", "--log", "bus.mf4"])])
def test_a_missing_extra_is_named_before_anything_is_written(missing, argv, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, missing, None)  # import fails as if it were not installed
    out = tmp_path / "run"
    assert main([*argv, "--mode", "lockstep", "--duration", "1", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert install_hint("live" if missing == "starlette" else "mf4") in err[0]
    assert not out.exists()


@pytest.mark.parametrize("recorded, hint", [
    (None, "pip install 'delta-hil[live]'"),  # from an index: no direct_url.json
    ({"url": "file://{wheel}", "archive_info": {}}, "pip install '{wheel}[live]'"),  # pip install ./delta_hil-...whl
    ({"url": "file://{clone}", "dir_info": {}}, "pip install '{clone}[live]'"),  # pip install . (the README's)
    ({"url": "file:///gone/delta_hil-0.3.0-py3-none-any.whl", "archive_info": {}}, "pip install 'delta-hil[live]'")])
def test_the_install_hint_names_the_checkout_or_wheel_the_package_came_from(tmp_path, monkeypatch, recorded, hint):
    """"view needs starlette, uvicorn: pip install 'delta-hil[live]'" sent a user who had installed from a clone to
    an index that has no such package: the hint names where this installation came from, as pip recorded it, and
    the checkout itself (``-e .``) when the code runs from one."""
    from delta_hil import errors

    monkeypatch.chdir(tmp_path)
    assert errors.install_hint("live") == f"pip install -e '{Path(errors.__file__).parents[1]}[live]'"  # this checkout
    monkeypatch.chdir(Path(errors.__file__).parents[1])
    assert errors.install_hint("live") == "pip install -e '.[live]'"
    site = tmp_path / "site"
    shutil.copytree(Path(errors.__file__).parent, site / "delta_hil", ignore=shutil.ignore_patterns("__pycache__"))
    wheel, clone = tmp_path / "delta_hil-0.3.0-py3-none-any.whl", tmp_path / "clone"
    wheel.write_bytes(b"")
    clone.mkdir()
    info = site / "delta_hil-0.3.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: delta-hil\nVersion: 0.3.0\n")
    if recorded is not None:
        (info / "direct_url.json").write_text(json.dumps(recorded).replace("{wheel}", str(wheel)).replace("{clone}", str(clone)))
    said = subprocess.run([sys.executable, "-c", "from delta_hil.errors import install_hint; print(install_hint('live'))"],
                          cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(site)}, capture_output=True, text=True, check=True)
    assert said.stdout.strip() == hint.format(wheel=wheel, clone=clone)


def test_an_mf4_bus_log_carries_every_frame_and_the_checker_reads_it(tmp_path):
    """``--log bus.mf4`` (asammdf): python-can reads back as many frames of each message as the run's tap counted,
    and the passive checker passes the log."""
    pytest.importorskip("asammdf")
    out = tmp_path / "run"
    assert main(["run", "--mode", "lockstep", "--duration", "1", "--no-plots", "--log", "bus.mf4", "--out", str(out)]) == 0
    report = json.loads((out / "report.json").read_text())
    codec = Codec()
    counts: dict[str, int] = {}
    for f in can.LogReader(str(out / "bus.mf4")):
        got = codec.decode(f)
        if got:
            counts[got[0]] = counts.get(got[0], 0) + 1
    assert counts == {k: v for k, v in report["bus"]["frames"].items() if v}
    assert main(["check", "--log", str(out / "bus.mf4"), "--no-timing"]) == 0


@pytest.mark.slow
def test_monitor_shows_a_bus_it_does_not_run_and_sends_nothing(browser, tmp_path, tolerant):
    """``monitor`` on the loopback bus of a real-time run in another process: the page plots the run and shows a
    decoded trace; it has no stop, and the run (stopped by Ctrl-C once the page has been read) saw no second sender
    and no foreign frame. (Real time, not lockstep: lockstep's nodes would take both CPUs from the monitor's start-up
    and the browser.)"""
    out = tmp_path / "run"
    run = subprocess.Popen([sys.executable, "-c", "import sys; from delta_hil.app.cli import main; sys.exit(main())",
                            "run", "--bus", "loopback", "--duration", "300", "--no-plots", *tolerant,
                            "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=tmp_path)
    try:
        channel = next(m.group(1) for line in run.stdout if (m := re.search(r"udp_loopback (\S+:\d+)", line)))
        proc, url = _start(["monitor", "-i", "udp_loopback", "-c", channel], tmp_path)
        try:
            page = Page(browser, url)
            page.wait("Number(document.getElementById('plots').dataset.points || 0) >= 25")
            page.wait("document.getElementById('trace').innerText.includes('Feedback1')")
            assert page.is_hidden("#stop")
            assert page.get_attribute("#banner", "data-state") == "running"
            assert page.get_attribute("body", "data-errors") is None, page.errors  # every part of the page drew
        finally:
            proc.terminate()
            proc.wait(timeout=10)
        run.send_signal(signal.SIGINT)
        rest = run.communicate(timeout=120)[0]
    finally:
        run.kill()
    assert run.returncode == 130, rest
    report = json.loads((out / "report.json").read_text())
    assert report["id_conflict"] == {"plant": None, "controller": None}  # no second sender of the nodes' IDs
    assert set(report["bus"]["frames"]) <= {m.name for m in Codec().db.messages}  # nothing foreign on the bus


def test_the_telemetry_is_also_parquet_with_the_same_table(tmp_path, monkeypatch):
    """With pyarrow: telemetry.parquet holds the CSV's columns and numbers exactly (a 6 s run: several of the
    reader's blocks); without it: no Parquet file and the run is as before."""
    pq = pytest.importorskip("pyarrow.parquet")
    import numpy as np

    run = tmp_path / "sim"
    assert main(["sim", "--duration", "6", "--no-plots", "--out", str(run)]) == 0
    table = pq.read_table(run / "telemetry.parquet")
    csv = np.loadtxt(run / "telemetry.csv", delimiter=",", skiprows=1)
    assert table.column_names == (run / "telemetry.csv").open().readline().strip().split(",")
    assert np.array_equal(np.column_stack([c.to_numpy() for c in table.columns]), csv, equal_nan=True)
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    bare = tmp_path / "bare"
    assert main(["sim", "--duration", "0.5", "--no-plots", "--out", str(bare)]) == 0
    assert not (bare / "telemetry.parquet").exists()
    assert (bare / "telemetry.csv").is_file()


def _frames(ticks, counts):
    """The plant's Feedback pair and the controller's Command for each tick (Command 200 us after Feedback2)."""
    plant, ctl = Codec(), Codec()
    for k in ticks:
        t = k * 1e-3
        for f, dt in ((plant.encode("Feedback1", {"Tick": k % 65536, "Count1": counts(k)[0]}, strict=False), 0.0),
                      (plant.encode("Feedback2", {"Count2": counts(k)[1], "Count3": counts(k)[2]}, strict=False), 20e-6),
                      (ctl.encode("Command", {"Tick": k % 1024, "V1": 1.0, "V2": -2.0, "V3": 0.5}, strict=False), 220e-6)):
            f.timestamp = t + dt
            yield f


def test_the_live_feed_follows_one_tick_in_twenty_across_the_tick_wrap():
    """Fed 2 s of frames that cross Feedback1's 16-bit tick wrap (65.536 s), with counters 1000 counts a second
    above the preload on joint 1: the samples are every 20th tick, their time keeps rising past the wrap, the angle
    is the preload's start pose plus counts / counts_per_rad, the volts are the Command's and the latency is 200 us.
    A frame of an unknown ID or a short one is counted, not shown, and breaks nothing."""
    import math

    import numpy as np

    from delta_hil.app.live import LiveFeed
    from delta_hil.model.daq import Encoder
    from delta_hil.model.kinematics import inverse_kinematics
    from delta_hil.model.params import Config

    cfg = Config()
    pre, mod = cfg.daq.counter_preload, 2 ** cfg.daq.counter_bits
    feed = LiveFeed(cfg, Codec())
    start = 65000
    for f in _frames(range(start, start + 2000), lambda k: ((pre + (k - start)) % mod, pre, (pre - 2 * (k - start)) % mod)):
        feed.on_message_received(f)
    feed.on_message_received(can.Message(arbitration_id=0x7F0, data=b"\x00" * 8, is_extended_id=False))
    feed.on_message_received(can.Message(arbitration_id=0x110, data=b"\x01\x02", is_extended_id=False))
    got = feed.snapshot(0)
    s = got["series"]
    assert got["seq"] == 100
    t = np.array(s["t"])
    assert np.allclose(np.diff(t), 0.02)
    assert t[0] == pytest.approx(start * 1e-3)
    assert t[-1] > 65.536  # past the wrap, not back at 0
    enc, theta0 = Encoder(cfg.daq, cfg.drive.N), inverse_kinematics(cfg.trajectory.start_m, cfg.robot)
    k = t / 1e-3 - start
    assert np.allclose(s["theta_meas"][0], np.degrees(theta0[0] + k / enc.counts_per_rad))
    assert np.allclose(s["theta_meas"][2], np.degrees(theta0[2] - 2 * k / enc.counts_per_rad))
    lsb = Codec().db.get_message_by_name("Command").get_signal_by_name("V2").scale
    assert np.allclose(s["v_cmd"][1], -2.0, atol=lsb / 2)  # the DBC's LSB of the volts
    assert np.allclose(s["latency_us"], 200.0)
    assert feed.frames["unknown"] == 1
    assert feed.snapshot(got["seq"])["series"] == {}  # nothing new since
    assert all(math.isfinite(e) for e in s["err_mm"])


def test_the_monitors_trace_decodes_each_frame_by_the_dbc_in_every_snapshot():
    """The trace shows the last frames decoded whatever their counters: the same frames asked for twice (a page
    that polls faster than the bus moves) are decoded twice, not rejected as repeats; a frame whose CRC is wrong is
    shown as such, one of an unknown ID or of a wrong length as raw bytes."""
    from delta_hil.app.checker import PassiveChecker
    from delta_hil.app.live import MonitorFeed
    from delta_hil.model.params import Config

    codec = Codec()
    feed = MonitorFeed(Config(), codec, PassiveChecker(codec.db))
    frames = list(_frames(range(10), lambda k: (k, 2 * k, 3 * k)))
    bad = can.Message(arbitration_id=frames[-3].arbitration_id, data=bytes([frames[-3].data[0] ^ 0xFF]) + frames[-3].data[1:],
                      is_extended_id=False, timestamp=0.011)
    for f in [*frames, bad, can.Message(arbitration_id=0x7F0, data=b"\x01" * 8, is_extended_id=False, timestamp=0.012),
              can.Message(arbitration_id=frames[0].arbitration_id, data=b"\x01\x02", is_extended_id=False, timestamp=0.013)]:
        feed.on_message_received(f)
    first, second = feed.snapshot(0)["trace"], feed.snapshot(0)["trace"]
    assert first == second
    names = [m for _, m, _ in first]
    assert names[:30] == ["Feedback1", "Feedback2", "Command"] * 10
    assert [v for _, m, v in first[:30] if m == "Feedback2"][-1].endswith("Count2=18, Count3=27")  # tick 9's counts
    assert first[30][1] == "Feedback1" and first[30][2].endswith("(CRC wrong)")
    assert first[31][1:] == ["not in the DBC", "0x7F0 " + "01" * 8]
    assert first[32][1].startswith("Feedback1 (length 2")


@pytest.mark.slow
def test_view_of_a_real_time_run_draws_its_timing_from_the_same_rows_as_the_report(browser, tmp_path):
    """timing.png's content in ``view``: the plant's lateness and feedback to command over the run, whose largest
    values are the report's maxima (the same rows), and the missed commands; the browser plots them."""
    run = tmp_path / "rt"
    main(["run", "--duration", "2", "--no-plots", "--out", str(run)])
    report = json.loads((run / "report.json").read_text())
    proc, url = _start(["view", str(run)], tmp_path)
    try:
        base, token = url.split("/?token=")
        with urllib.request.urlopen(f"{base}/data?since=0&token={token}", timeout=10) as r:
            timing = json.load(r)["timing"]
        late = [x for x in timing["lateness_us"] if x is not None]
        assert max(late) == pytest.approx(report["timing"]["tick_lateness_us"]["max"], abs=0.06)
        lat = [x for x in timing["latency_us"] if x is not None]
        assert max(lat) == pytest.approx(report["timing"]["feedback_to_command_us"]["max"], abs=0.06)
        from delta_hil.app.live import VIEW_POINTS

        assert len(timing["missed_t"]) == min(report["timing"]["missed_commands"], VIEW_POINTS)
        page = Page(browser, url)
        page.wait("Number(document.getElementById('plots').dataset.timingPoints || 0) > 0")
        page.wait("Number(document.getElementById('plots').dataset.busPoints || 0) > 0")  # and its bus log
        assert page.get_attribute("body", "data-errors") is None, page.errors
    finally:
        proc.kill()
        proc.wait()


def test_the_view_plots_the_bus_log_per_message_in_simulated_time(tmp_path):
    """``view``'s bus plot of a lockstep run: each message's frames per simulated second add up to the frames the
    report counted; Feedback1 and Command come once a tick (their DBC cycle time) in every whole bucket, however
    fast lockstep ran; an error frame and a frame not in the DBC, put into the log after tick 500's Feedback1, are
    marked at 0.5 s."""
    from delta_hil.app.live import read_run

    run = tmp_path / "ls"
    assert main(["run", "--mode", "lockstep", "--duration", "1", "--no-plots", "--out", str(run)]) == 0
    report = json.loads((run / "report.json").read_text())
    frames = list(can.BLFReader(str(run / "bus.blf")))
    codec = Codec()
    at = next(i for i, f in enumerate(frames) if (got := codec.decode(f)) and got[0] == "Feedback1" and got[1]["Tick"] == 500)
    t = frames[at].timestamp
    extra = [can.Message(timestamp=t, is_error_frame=True), can.Message(timestamp=t, arbitration_id=0x7F0, data=b"\x00" * 8)]
    with can.BLFWriter(str(run / "bus.blf")) as w:
        for f in frames[:at + 1] + extra + frames[at + 1:]:
            w.on_message_received(f)
    data = read_run(run)
    assert data["timing"] is None  # lockstep: no timing curves, as no timing.png
    bus = data["bus"]
    width = bus["bucket_ticks"] * 1e-3
    assert {m: round(sum(r) * width) for m, r in bus["rates"].items()} == report["bus"]["frames"]
    for name in ("Feedback1", "Command"):
        cycle_s = codec.db.get_message_by_name(name).cycle_time * 1e-3
        assert bus["rates"][name][:-1] == pytest.approx([1 / cycle_s] * (len(bus["t"]) - 1))
    assert bus["error_t"] == [pytest.approx(0.5)] and bus["foreign_t"] == [pytest.approx(0.5)]
    assert bus["frames"] == sum(report["bus"]["frames"].values()) + 2


def test_the_rows_tail_is_the_nodes_rows_and_the_reports_attribution(tmp_path):
    """What ``run --live`` adds from the row files, read after a real-time run: one tick in 20 of the controller's
    psi_hat and applied volts and of the plant's lateness, exactly as the files hold them, and the misses by cause
    that the report counted from the same rows."""
    import numpy as np

    from delta_hil.app.live import RowsTail
    from delta_hil.runtime.telemetry import read_rows

    run = tmp_path / "rt"
    main(["run", "--duration", "1.5", "--no-plots", "--out", str(run)])
    report = json.loads((run / "report.json").read_text())
    tail = RowsTail(run, 1e-3, report["ticks"], 0.8e-3, 20)
    got = tail.since(0)
    ticks, ctl = read_rows(run / "controller.rows")
    _, plant = read_rows(run / "plant.rows")
    pick = np.arange(0, min(len(ticks), len(plant["lateness_s"])), 20)
    assert got["t"] == pytest.approx(pick * 1e-3)
    assert np.array_equal(np.array(got["psi_now"]), ctl["psi_now"][pick].T, equal_nan=True)
    assert np.array_equal(np.array(got["v_applied"]), ctl["v_applied"][pick].T, equal_nan=True)
    assert np.allclose(np.array(got["lateness_us"]), plant["lateness_s"][pick, 0] * 1e6, equal_nan=True)
    assert got["by_cause"] == report["timing"]["misses_by_cause"]
    assert tail.since(got["seq"]).get("t") is None  # nothing new


@pytest.mark.slow
def test_ten_pages_and_a_closed_browser_change_nothing_for_the_run(browser, tmp_path):
    """A lockstep run with --live while ten clients poll its page as fast as they can and a browser opens it and
    closes: the run completes with sim's DAC codes tick for tick."""
    import threading

    import numpy as np

    from delta_hil.runtime.telemetry import read_rows

    out = tmp_path / "run"
    args = ["--duration", "12", "--no-plots"]  # long enough for the browser to load the page on a loaded machine
    assert main(["sim", *args, "--out", str(tmp_path / "sim")]) == 0
    proc, url = _start(["run", *args, "--mode", "lockstep", "--live", "--out", str(out)], tmp_path)
    base, token = url.split("/?token=")
    done = threading.Event()

    def poll() -> None:
        while not done.is_set():
            try:
                urllib.request.urlopen(f"{base}/data?since=0&rows=0&token={token}", timeout=5).read()
            except OSError:  # the page closes when the run is over
                return

    clients = [threading.Thread(target=poll, daemon=True) for _ in range(10)]
    try:
        for c in clients:
            c.start()
        page = Page(browser, url)
        page.wait("Number(document.getElementById('plots').dataset.points || 0) >= 5")
        page.close()
        rest = proc.communicate(timeout=120)[0]
    finally:
        done.set()
        proc.kill()
    assert proc.returncode == 0, rest
    sim = np.genfromtxt(tmp_path / "sim" / "telemetry.csv", delimiter=",", names=True)
    _, hil = read_rows(out / "controller.rows")
    assert np.array_equal(hil["dac_code"], np.column_stack([sim[f"dac_code_{j}_code"] for j in (1, 2, 3)]))


@pytest.mark.parametrize("bound, header, accepted", [
    ("127.0.0.1", "127.0.0.1:8000", True), ("127.0.0.1", "localhost", True), ("127.0.0.1", "attacker.example:8000", False),
    ("::1", "[::1]:8000", True), ("::1", "[::1]", True), ("::1", "localhost:1", True), ("::1", "[::2]:8000", False),
    ("192.168.1.5", "192.168.1.5:80", True), ("192.168.1.5", "localhost:80", False),
    ("0.0.0.0", "anything.example", True), ("::", "anything.example", True),
])
def test_the_page_accepts_only_host_headers_naming_the_address_it_serves(bound, header, accepted):
    from delta_hil.app.live import host_of, served_hosts

    hosts = served_hosts(bound)
    assert (hosts is None or host_of(header) in hosts) == accepted


@pytest.mark.parametrize("argv, priority", [
    (["--mode", "lockstep", "--live"], 0), (["--mode", "lockstep", "--live", "--rt-priority", "10"], 10),
    (["--mode", "lockstep"], 0), (["--mode", "lockstep", "--rt-priority", "10"], 10), (["--live"], 10), ([], 10),
])
def test_a_lockstep_run_leaves_the_other_processes_their_share_of_the_cpus(argv, priority):
    """At SCHED_FIFO two lockstep nodes on two CPUs left every other process the kernel's last 5 %: a browser showing
    the run's page lagged and its stop took 15-20 s to act, a candump beside the run lost frames. A lockstep run's
    nodes get normal scheduling unless --rt-priority says; real time keeps SCHED_FIFO 10."""
    import argparse

    from delta_hil.app.commands import run as run_command
    from delta_hil.runtime.spec import RunSpec, spec_from_args

    sub = argparse.ArgumentParser().add_subparsers()
    run_command.add_parser(sub)
    args = sub.choices["run"].parse_args(argv)
    assert spec_from_args(args, RunSpec(rt_priority=run_command._default_priority(args))).rt_priority == priority
