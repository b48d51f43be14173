"""The emulated CAN bus: what it adds beyond the modelled wire time, and what the HIL does on it.

    python bench/emulated.py [--frames 2000] [--duration 15] [--out runs/bench-emulated]

In order: the bus process's added latency per frame (a sender at 1 kHz, a
receiver; send() to recv() minus the frame's wire time, real time); lockstep
HIL speed over the emulated bus beside the same run over the loopback bus;
real-time HIL runs over the emulated bus at 1 Mbit/s and 500 kbit/s (load,
misses, feedback-to-command latency beside the three frames' wire time).
Prints a Markdown table; a figure from this noisy 2-core VM means something
only beside the baseline of the same run.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np

from delta_hil.app.cli import main as delta_hil
from delta_hil.core.wire import frame_bits


def added_latency(frames: int) -> dict:
    """p50/p99/max [us] of recv time minus send time minus wire time, one frame per millisecond."""
    name = f"bench-{os.getpid()}"
    server = subprocess.Popen([sys.executable, "-m", "delta_hil.core.emulated", "-c", name], stdout=subprocess.DEVNULL)
    try:
        for _ in range(100):
            try:
                a = can.Bus(interface="emulated", channel=name, node="a")
                break
            except can.CanInitializationError:
                time.sleep(0.05)
        b = can.Bus(interface="emulated", channel=name, node="b")
        rng = np.random.default_rng(1)
        extra = []
        for k in range(frames):
            data = bytes(rng.integers(0, 256, 8, dtype=np.uint8).tobytes())
            wire = frame_bits(0x110, dlc=8, data=data) * 1e-6
            t0 = time.time()
            a.send(can.Message(arbitration_id=0x110, is_extended_id=False, data=data))
            got = b.recv(1.0)
            if got is not None:
                extra.append(time.time() - t0 - wire)
            time.sleep(max(0.0, t0 + 1e-3 - time.time()))
        a.shutdown()
        b.shutdown()
    finally:
        server.terminate()
        server.wait()
    x = np.array(extra) * 1e6
    return {"p50": float(np.percentile(x, 50)), "p99": float(np.percentile(x, 99)), "max": float(x.max()), "n": len(x)}


def run(argv: list[str], out: Path) -> dict:
    delta_hil([*argv, "--out", str(out), "--no-plots", "--overwrite"])
    return json.loads((out / "report.json").read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--duration", type=float, default=15.0)
    ap.add_argument("--out", default="runs/bench-emulated")
    args = ap.parse_args()
    base, d = Path(args.out), str(args.duration)
    lat = added_latency(args.frames)
    loop = run(["run", "--mode", "lockstep", "--duration", d], base / "lockstep-loopback")
    emu = run(["run", "--mode", "lockstep", "--duration", d, "--bus", "emulated"], base / "lockstep-emulated")
    rows = [("added latency per frame beyond its wire time (real time)",
             f"p50 {lat['p50']:.0f} / p99 {lat['p99']:.0f} / max {lat['max']:.0f} us ({lat['n']} frames)", "p99 <= 100 us"),
            ("lockstep speed: emulated / loopback",
             f"{emu['timing']['realtime_factor']:.2f}x / {loop['timing']['realtime_factor']:.2f}x = "
             f"{emu['timing']['realtime_factor'] / loop['timing']['realtime_factor']:.0%}", ">= 80 %")]
    three = sum(frame_bits(i, dlc=8, data=bytes(8)) for i in (0x110, 0x111, 0x100)) * 1e-6
    for bitrate in (1_000_000, 500_000):
        r = run(["run", "--duration", d, "--bus", "emulated", "--bitrate", str(bitrate)], base / f"realtime-{bitrate}")
        t, w = r["timing"], r["bus"].get("wire", {})
        rows.append((f"real time at {bitrate // 1000} kbit/s: status, load, missed",
                     f"{r['status']}, {w.get('load_pct')} %, {t['missed_commands']} of {t['ticks']} "
                     f"({100 * t['missed_commands'] / max(1, t['ticks']):.2f} %)", "1 Mbit/s: <= 0.5 % missed"))
        fc = t.get("feedback_to_command_us") or {}
        rows.append((f"real time at {bitrate // 1000} kbit/s: feedback to command",
                     f"p50 {fc.get('p50')} / p99 {fc.get('p99')} us (three frames on the wire: "
                     f"{three * 1e6 * 1e6 / bitrate:.0f} us)", ""))
    print("| figure | measured | target |")
    print("|---|---|---|")
    for row in rows:
        print("| " + " | ".join(row) + " |")


if __name__ == "__main__":
    main()
