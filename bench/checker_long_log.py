"""`delta-hil check --log` on long logs: wall time and peak memory against the log's length.

    python bench/checker_long_log.py [--seconds 60 240] [--out runs/long-log]

Writes a BLF log of the protocol's traffic at its DBC cycles (Feedback1, Feedback2 and Command every 1 ms, the two
status frames every 10 ms, a final PlantStatus) for each length, then checks it in a process of its own and prints
a Markdown table: frames, wall time, time per frame and the checker process's peak resident memory. A checker whose
memory does not grow with the log shows the same peak for every length.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import can

from delta_hil.bus.protocol import Codec

FLAGS = {"FaultCommandMissed": 0, "FaultDiverged": 0, "FaultRejected": 0, "FaultWatchdog": 0, "FaultConflict": 0}


def write_log(path: Path, seconds: float) -> int:
    """A log of ``seconds`` of traffic; returns its frame count."""
    plant, ctl = Codec(), Codec()
    n = 0
    with can.Logger(str(path)) as log:
        for k in range(int(round(seconds * 1000))):
            t = k * 1e-3
            frames = [(plant.encode("Feedback1", {"Tick": k % 65536, "Count1": 100}, strict=False), 0.0),
                      (plant.encode("Feedback2", {"Count2": 100, "Count3": 100}, strict=False), 20e-6),
                      (ctl.encode("Command", {"Tick": k % 1024, "V1": 0.0, "V2": 0.0, "V3": 0.0}, strict=False), 200e-6)]
            if k % 10 == 9:
                frames += [(plant.encode("PlantStatus", {"Mode": "running", "TimingMode": "realtime", "Watchdog": "armed", **FLAGS,
                                                         "Amplifiers": "enabled", "SimTime": round(t, 3) % 16777.216,
                                                         "MissedCommands": 0}), 300e-6),
                           (ctl.encode("ControllerStatus", {"Mode": "running", "Law": "gpi-smith", "FaultCode": "none",
                                                            "RxErrors": 0, "LastTick": k % 65536}), 400e-6)]
            for f, dt in frames:
                f.timestamp = t + dt
                log(f)
                n += 1
        end = plant.encode("PlantStatus", {"Mode": "finished", "TimingMode": "realtime", "Watchdog": "armed", **FLAGS,
                                           "Amplifiers": "disabled", "SimTime": round(seconds, 3) % 16777.216, "MissedCommands": 0})
        end.timestamp = seconds
        log(end)
    return n + 1


def check(path: Path) -> tuple[float, float, int]:
    """Wall seconds, peak resident MB of the checker's process, exit status."""
    t = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", "import resource, sys; from delta_hil.app.cli import main; code = main(sys.argv[1:]); "
                           "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr); sys.exit(code)",
                           "check", "--log", str(path), "--json", str(path.with_suffix(".json"))],
                          capture_output=True, text=True)
    wall = time.perf_counter() - t
    peak_kb = int(proc.stderr.strip().splitlines()[-1])
    return wall, peak_kb / 1024, proc.returncode


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, nargs="+", default=[60.0, 240.0])
    ap.add_argument("--out", default="runs/long-log")
    args = ap.parse_args()
    root = Path(args.out)
    root.mkdir(parents=True, exist_ok=True)
    print("| log | frames | check wall | per frame | peak memory | verdict |")
    print("|---|---|---|---|---|---|")
    for s in args.seconds:
        path = root / f"log-{s:g}s.blf"
        frames = write_log(path, s)
        wall, peak, code = check(path)
        print(f"| {s:g} s of traffic | {frames} | {wall:.1f} s | {wall / frames * 1e6:.1f} us | {peak:.0f} MB | "
              f"{'PASS' if code == 0 else 'FAIL'} |", flush=True)


if __name__ == "__main__":
    main()
