"""The reference third-party controller (examples/minimal_controller.py) and delta-hil's own, in real time, judged
by the same checker with its default timing, in one sitting.

    python bench/third_party.py [--seconds 5] [--out runs/third-party]

Prints a Markdown table: per controller, the checker's verdict, the command answers (late share and the
feedback-to-command latency from Feedback2), the checks that failed, and the verdict beside a baseline of the same
run: a bare 1 ms sleep loop beside the nodes (SCHED_FIFO above them, where permitted) for the whole run, whose
worst oversleep is how long the host itself stalled meanwhile. A cycle check that fails only on a gap no longer than
one cycle plus that stall is the host's, not the node's. The first row is delta-hil's own controller through `delta-hil run`
(SCHED_FIFO where permitted), the second the reference controller, a plain Python process at normal priority,
against the same plant emulator.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import subprocess
import sys
import time
from pathlib import Path

import can

from delta_hil.app.cli import main as delta_hil
from delta_hil.bus.protocol import load_database

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "minimal_controller.py"
#: a bare 1 ms loop that only sleeps: its oversleeps are the host's stalls while it runs (argv: seconds)
STALLS = """
import json, os, sys, time
try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20))
except (AttributeError, OSError):
    pass
end, worst, stalls = time.monotonic() + float(sys.argv[1]), 0.0, 0
while (now := time.monotonic()) < end:
    time.sleep(1e-3)
    late = time.monotonic() - now - 1e-3
    worst, stalls = max(worst, late), stalls + (late > 1e-3)
print(json.dumps({"max_ms": 1e3 * worst, "stalls_over_1ms": stalls}))
"""


class _Stalls:
    """The bare loop beside a run: started before it, read after it."""

    def __init__(self, seconds: float) -> None:
        self.proc = subprocess.Popen([sys.executable, "-c", STALLS, str(seconds)], stdout=subprocess.PIPE, text=True)

    def result(self) -> dict:
        return json.loads(self.proc.communicate(timeout=120)[0])


def _check(log: Path) -> dict:
    out = log.with_name("check.json")
    with contextlib.redirect_stdout(io.StringIO()):
        delta_hil(["check", "--log", str(log), "--json", str(out)])
    return json.loads(out.read_text())


def _own(root: Path, seconds: float) -> tuple[dict, dict]:
    stalls = _Stalls(seconds + 3.0)  # start-up included
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        delta_hil(["run", "--duration", str(seconds), "--out", str(root / "own"), "--no-plots", "--overwrite"])
    return _check(root / "own" / "bus.blf"), stalls.result()


def _reference(root: Path, seconds: float, channel: str = "239.255.74.1:45690") -> tuple[dict, dict]:
    stalls = _Stalls(seconds + 3.0)
    out = root / "reference"
    out.mkdir(parents=True, exist_ok=True)
    recorder = can.Bus(interface="udp_loopback", channel=channel)
    notifier = can.Notifier(recorder, [can.Logger(str(out / "bus.blf"))])
    try:
        plant = subprocess.Popen([sys.executable, "-m", "plant_emulator", "-i", "udp_loopback", "-c", channel,
                                  "--duration", str(seconds), "--out", str(out / "plant"), "--rt-priority", "10"],  # as `run`
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        controller = subprocess.Popen([sys.executable, str(EXAMPLE), "-i", "udp_loopback", "-c", channel],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        controller.wait(timeout=seconds + 60)
        plant.wait(timeout=30)
        time.sleep(0.2)
    finally:
        notifier.stop()
        recorder.shutdown()
    return _check(out / "bus.blf"), stalls.result()


def _host_explains(check: dict, stall_ms: float, cycles_ms: dict[str, float]) -> bool:
    """A failed cycle check whose longest gap is no longer than one cycle plus the host's own worst stall."""
    name = check["name"].removeprefix("cycle ")
    return (check["name"].startswith("cycle ") and name in cycles_ms
            and check.get("max_interval_ms", float("inf")) <= cycles_ms[name] + stall_ms)


def _row(name: str, result: tuple[dict, dict], cycles_ms: dict[str, float]) -> str:
    r, host = result
    stall_ms = host["max_ms"]
    checks = {c["name"]: c for c in r["checks"]}
    cmd = checks["command answers"]
    failed = [c for c in r["checks"] if c["status"] == "fail"]
    own = [c["name"] for c in failed if not _host_explains(c, stall_ms, cycles_ms)]
    lat = cmd.get("latency_us", {})
    late = f"{cmd.get('late', 0)} of {cmd.get('answered', 0)} ({100 * cmd.get('late', 0) / max(1, cmd.get('answered', 1)):.2f} %)"
    gaps = ", ".join(f"{c['name']} ({c.get('detail', '')})" for c in failed) or "-"
    return (f"| {name} | {'PASS' if r['passed'] else 'FAIL'} | {late} | {lat.get('p50', '-')} / {lat.get('p99', '-')} / "
            f"{lat.get('max', '-')} | {gaps} | {stall_ms:.1f} ms ({host['stalls_over_1ms']} over 1 ms) | "
            f"{'PASS' if not own else 'FAIL: ' + ', '.join(own)} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--out", default="runs/third-party")
    args = ap.parse_args()
    root = Path(args.out)
    cycles_ms = {m.name: float(m.cycle_time) for m in load_database().messages if m.cycle_time}
    print("| controller (real time) | checker verdict | commands later than 0.8 ms after Feedback2 | latency p50 / p99 / max [us] "
          "| failed checks | the host's worst stall meanwhile (bare 1 ms loop) | beside it (a gap up to a cycle + that stall is the host's) |")
    print("|---|---|---|---|---|---|---|")
    print(_row("delta-hil's own (`delta-hil run`)", _own(root, args.seconds), cycles_ms), flush=True)
    print(_row("examples/minimal_controller.py", _reference(root, args.seconds), cycles_ms), flush=True)


if __name__ == "__main__":
    main()
