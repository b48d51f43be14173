"""HIL figures over the loopback bus: lockstep speed, real-time timing, tracking against lockstep.

    python bench/hil.py [--duration 15] [--out runs/bench-hil]

Runs ``delta-hil run`` twice on the default experiment (lockstep, then real
time) and prints the figures README quotes, with the targets.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from delta_hil.app.cli import main as delta_hil


def run(mode: str, duration: float, out: Path) -> dict:
    code = delta_hil(["run", "--mode", mode, "--duration", str(duration), "--out", str(out), "--no-plots", "--overwrite"])
    report = json.loads((out / "report.json").read_text())
    if code != 0:
        print(f"{mode}: {report['status']}: {report.get('reason')}")
    return report


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=15.0)
    ap.add_argument("--out", default="runs/bench-hil")
    args = ap.parse_args()
    base = Path(args.out)
    lock = run("lockstep", args.duration, base / "lockstep")
    rt = run("realtime", args.duration, base / "realtime")
    t_l, t_r = lock["timing"], rt["timing"]
    ticks = t_r["ticks"]
    print("\n| figure | measured | target |\n|---|---|---|")
    print(f"| lockstep, {args.duration:g} s experiment | {t_l['realtime_factor']:.2f}x real time "
          f"(feedback to command p50 {t_l['feedback_to_command_us']['p50']:.0f} us) | >= 5x |")
    print(f"| real time: tick lateness p50 / p99 / max | {t_r['tick_lateness_us']['p50']:.0f} / "
          f"{t_r['tick_lateness_us']['p99']:.0f} / {t_r['tick_lateness_us']['max']:.0f} us | p99 <= 300 us |")
    print(f"| real time: missed commands | {t_r['missed_commands']} of {ticks} ({100 * t_r['missed_commands'] / ticks:.2f} %) | <= 0.5 % |")
    f = t_r["feedback_to_command_us"]
    print(f"| real time: feedback to command p50 / p99 / max | {f['p50']:.0f} / {f['p99']:.0f} / {f['max']:.0f} us | reported |")
    cl, cr = lock["tracking"]["cartesian_rms_mm"], rt["tracking"]["cartesian_rms_mm"]
    jl, jr = max(lock["tracking"]["joint_rms_deg"]), max(rt["tracking"]["joint_rms_deg"])
    print(f"| tracking, real time vs lockstep | Cartesian RMS {cr:.3f} vs {cl:.3f} mm ({100 * (cr / cl - 1):+.1f} %), "
          f"worst joint RMS {jr:.3f} vs {jl:.3f} deg | within 10 % |")
    print(f"| bus load measured in real time (worst-case stuffing, 1 Mbit/s) | {rt['bus']['load_pct']:.1f} % | <= 60 % |")


if __name__ == "__main__":
    main()
