"""HIL figures over the run's default bus (or ``--bus``), each beside a baseline measured in the same run.

    python bench/hil.py [--duration 15] [--repeat 1] [--bus {auto,loopback,emulated}] [--out runs/bench-hil]

In order: the machine's bare sleep-then-spin 1 kHz loop (the same TickClock the
plant uses, SCHED_FIFO and pinned as the nodes are, where permitted) for the
duration of one run; ``delta-hil sim`` (in-process speed); one lockstep run;
then ``--repeat`` default real-time runs. Prints a Markdown table with the
targets and the ratios against the baselines: a figure from this noisy 2-core
VM means something only beside the baseline of the same hour.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from delta_hil.app.cli import main as delta_hil

BARE_LOOP = """
import json, sys, numpy as np
from delta_hil.runtime.clock import TickClock
from delta_hil.system.rt import enter_realtime
setup = enter_realtime("plant", 10)
n = int(float(sys.argv[1]) * 1000)
clock, late = TickClock(1e-3, realtime=True), np.empty(n)
clock.start()
for k in range(n):
    late[k] = clock.wait_until(clock.deadline(k))
print(json.dumps({"p50": float(np.percentile(late, 50)), "p99": float(np.percentile(late, 99)), "max": float(late.max()),
                  "setup": setup.summary()}))
"""


def bare_loop(seconds: float) -> dict:
    out = subprocess.run([sys.executable, "-c", BARE_LOOP, str(seconds)], capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def run(argv: list[str], out: Path) -> tuple[int, dict, float]:
    t0 = time.perf_counter()
    code = delta_hil([*argv, "--out", str(out), "--no-plots", "--overwrite"])
    return code, json.loads((out / "report.json").read_text()), time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=15.0)
    ap.add_argument("--repeat", type=int, default=1, help="real-time runs (the target: 20 in a row, all completed)")
    ap.add_argument("--bus", choices=["auto", "loopback", "emulated"], default="auto",
                    help="the runs' bus (auto: delta-hil run's default, an emulated wire of its own without vcan0)")
    ap.add_argument("--out", default="runs/bench-hil")
    args = ap.parse_args()
    base, d = Path(args.out), args.duration
    bare = bare_loop(d)
    _, sim, _ = run(["sim", "--duration", str(d)], base / "sim")
    sim_speed = d / sim["loop_wall_s"]  # the tick loop alone, as the lockstep factor counts the plant's loop
    bus = ["--bus", args.bus]
    _, lock, lock_wall = run(["run", "--mode", "lockstep", "--duration", str(d), *bus], base / "lockstep")
    rts = []
    for i in range(args.repeat):
        code, rep, _ = run(["run", "--duration", str(d), *bus], base / f"realtime-{i + 1}")
        rts.append(rep)
        print(f"real-time run {i + 1}: {rep['status']}" + (f" ({rep.get('reason')})" if code else ""), flush=True)
    completed = sum(r["status"] == "completed" for r in rts)
    trips = sum(len((r.get("watchdog") or {}).get("trips", [])) for r in rts)
    p99 = np.array([r["timing"]["tick_lateness_us"]["p99"] for r in rts])
    missed = np.array([r["timing"]["missed_commands"] / max(1, r["timing"]["ticks"]) for r in rts])
    by_cause: dict[str, int] = {}
    for r in rts:
        for c, n in (r["timing"].get("misses_by_cause") or {}).items():
            by_cause[c] = by_cause.get(c, 0) + n
    bare_p99 = bare["p99"] * 1e6
    lock_speed = lock["timing"]["realtime_factor"]
    p99_target = f"<= 1.5x baseline ({1.5 * bare_p99:.1f} us)" + (" and <= 300 us" if bare_p99 <= 200 else "")
    print(f"\nbus: {lock['bus']['interface']} ({lock['bus']['choice']})")
    print(f"baseline: bare 1 kHz loop ({bare['setup']}): lateness p50 / p99 / max "
          f"{bare['p50'] * 1e6:.1f} / {bare_p99:.1f} / {bare['max'] * 1e6:.0f} us; "
          f"in-process sim {sim_speed:.2f}x real time")
    print("\n| figure | measured | baseline, ratio | target |\n|---|---|---|---|")
    print(f"| real-time runs completed, watchdog trips | {completed} of {len(rts)}, {trips} trips | - | all, 0 |")
    print(f"| real time: missed commands (worst run) | {100 * missed.max():.2f} % (by cause: "
          f"{', '.join(f'{c} {n}' for c, n in by_cause.items()) or 'none'}) | - | <= 0.5 % |")
    print(f"| real time: tick lateness p99 (worst run) | {p99.max():.1f} us | bare loop {bare_p99:.1f} us, "
          f"{p99.max() / max(bare_p99, 1e-9):.2f}x | {p99_target} |")
    f = rts[-1]["timing"]["feedback_to_command_us"]
    print(f"| real time: feedback to command p50 / p99 / max (last run) | {f['p50']:.0f} / {f['p99']:.0f} / {f['max']:.0f} us "
          f"| - | within the 800 us deadline |")
    print(f"| lockstep, {d:g} s experiment | {lock_speed:.2f}x real time ({lock_wall:.1f} s wall in all) | sim {sim_speed:.2f}x, "
          f"{100 * lock_speed / sim_speed:.0f} % | - (sim runs the compiled models alone; lockstep is bound by the frames' path) |")
    cl, cr = lock["tracking"]["cartesian_rms_mm"], rts[-1]["tracking"]["cartesian_rms_mm"]
    print(f"| tracking, real time vs lockstep | Cartesian RMS {cr:.3f} vs {cl:.3f} mm ({100 * (cr / cl - 1):+.1f} %) | - | within 10 % |")
    print(f"| bus load measured in real time | {rts[-1]['bus']['load_pct']:.1f} % | - | <= 60 % |")
    peaks = {n: max((r.get("memory") or {}).get(f"{n}_max_rss_mb") or 0.0 for r in rts) for n in ("plant", "controller")}
    print(f"| peak resident memory (worst run) | plant {peaks['plant']:.0f} MB, controller {peaks['controller']:.0f} MB | - "
          f"| < 200 MB each |")
    starts = [r["timing"]["startup_s"] for r in rts if r["timing"].get("startup_s") is not None]
    if starts:
        print(f"| start-up, launch to first tick | {min(starts):.2f}-{max(starts):.2f} s | - | < 2 s |")


if __name__ == "__main__":
    main()
