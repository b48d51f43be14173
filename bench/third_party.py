"""The reference third-party controller (examples/minimal_controller.py) and delta-hil's own, in real time, judged
by the same checker with its default timing, in one sitting.

    python bench/third_party.py [--seconds 5] [--out runs/third-party]

Prints a Markdown table: per controller, the checker's verdict, the command answers (late share and the
feedback-to-command latency from Feedback2) and the cycle checks that failed. The first row is delta-hil's own
controller through `delta-hil run` (SCHED_FIFO where permitted), the second the reference controller, a plain
Python process at normal priority, against the same plant emulator.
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

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "minimal_controller.py"


def _check(log: Path) -> dict:
    out = log.with_name("check.json")
    with contextlib.redirect_stdout(io.StringIO()):
        delta_hil(["check", "--log", str(log), "--json", str(out)])
    return json.loads(out.read_text())


def _own(root: Path, seconds: float) -> dict:
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        delta_hil(["run", "--duration", str(seconds), "--out", str(root / "own"), "--no-plots", "--overwrite"])
    return _check(root / "own" / "bus.blf")


def _reference(root: Path, seconds: float, channel: str = "239.255.74.1:45690") -> dict:
    out = root / "reference"
    out.mkdir(parents=True, exist_ok=True)
    recorder = can.Bus(interface="udp_loopback", channel=channel)
    notifier = can.Notifier(recorder, [can.Logger(str(out / "bus.blf"))])
    try:
        plant = subprocess.Popen([sys.executable, "-m", "plant_emulator", "-i", "udp_loopback", "-c", channel,
                                  "--duration", str(seconds), "--out", str(out / "plant")],
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        controller = subprocess.Popen([sys.executable, str(EXAMPLE), "-i", "udp_loopback", "-c", channel],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        controller.wait(timeout=seconds + 60)
        plant.wait(timeout=30)
        time.sleep(0.2)
    finally:
        notifier.stop()
        recorder.shutdown()
    return _check(out / "bus.blf")


def _row(name: str, r: dict) -> str:
    checks = {c["name"]: c for c in r["checks"]}
    cmd = checks["command answers"]
    failed = [c["name"] for c in r["checks"] if c["status"] == "fail"]
    lat = cmd.get("latency_us", {})
    late = f"{cmd.get('late', 0)} of {cmd.get('answered', 0)} ({100 * cmd.get('late', 0) / max(1, cmd.get('answered', 1)):.2f} %)"
    return (f"| {name} | {'PASS' if r['passed'] else 'FAIL'} | {late} | {lat.get('p50', '-')} / {lat.get('p99', '-')} / "
            f"{lat.get('max', '-')} | {', '.join(failed) or '-'} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--out", default="runs/third-party")
    args = ap.parse_args()
    root = Path(args.out)
    print("| controller (real time) | checker verdict | commands later than 0.8 ms after Feedback2 | latency p50 / p99 / max [us] | failed checks |")
    print("|---|---|---|---|---|")
    print(_row("delta-hil's own (`delta-hil run`)", _own(root, args.seconds)), flush=True)
    print(_row("examples/minimal_controller.py", _reference(root, args.seconds)), flush=True)


if __name__ == "__main__":
    main()
