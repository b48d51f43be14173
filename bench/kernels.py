"""The compiled kernels beside their interpreted sources, in one sitting: rig sample, controller tick, wire, sim.

    python bench/kernels.py [--seconds 5]

Each figure is measured twice, in fresh processes: with the compiled extensions
(the default after ``pip install``) and with ``DELTA_HIL_COMPILED=0`` (the same
source files interpreted), and printed as a Markdown table with the ratio. The
interpreted build is the baseline of the same sitting: on this noisy 2-core VM a
figure means something only beside it.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).parent
LAWS = ("gpi-smith", "adrc", "pd", "gpi-predictor")

SIM = """
import json, resource, sys, time
t0 = time.perf_counter()
from delta_hil.app.experiment import simulate, summarise
from delta_hil.model.params import Config
from delta_hil.system import compiled
imported = time.perf_counter() - t0
cfg = Config().replace(controller={"law": sys.argv[1]}, timing={"delay_s": float(sys.argv[2])})
loops = []
for _ in range(3):
    r = simulate(cfg)
    loops.append(r.extra["loop_wall_s"])
print(json.dumps({"loop_s": sorted(loops)[1], "set_up_s": r.wall_s - r.extra["loop_wall_s"], "import_s": imported,
                  "mm": summarise(r)["tracking"]["cartesian_rms_mm"], "compiled": compiled.compiled,
                  "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


WIRE = """
import json, random, time
from delta_hil.system.compiled import choose
wire = choose("delta_hil.bus.emulated.wire")
w = wire.Wire(timeline=True)  # as in a run: the bus process writes its timeline
for name, listen in (("plant", False), ("controller", False), ("recorder", True)):
    w.attach(name, listen)
rng = random.Random(1)
cycle = [("plant", 0x110), ("plant", 0x111), ("controller", 0x100)]  # one millisecond's feedback and command
payloads = [bytes(rng.randrange(256) for _ in range(8)) for _ in range(256)]
blocks, t = [], 0.0
for b in range(40):
    t0 = time.perf_counter()
    for k in range(500):
        t += 1e-3
        for i, (node, can_id) in enumerate(cycle):
            w.submit(wire.WireFrame(node, can_id, False, False, 8, payloads[(k + i) & 255], t))
        events = w.advance(t + 0.9e-3)
    blocks.append((time.perf_counter() - t0) / (3 * 500))
blocks.sort()
print(json.dumps({"us": blocks[len(blocks) // 2] * 1e6, "compiled": wire.COMPILED}))
"""


def _run(argv: list[str], compiled: bool) -> str:
    env = {**os.environ, "DELTA_HIL_COMPILED": "1" if compiled else "0"}
    return subprocess.run(argv, capture_output=True, text=True, check=True, env=env).stdout


def _median(text: str) -> float:
    return float(re.search(r"median ([0-9.]+) us", text).group(1))  # type: ignore[union-attr]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="simulated seconds of each tick bench")
    args = ap.parse_args()
    rows = []
    both = [_median(_run([sys.executable, str(HERE / "plant_step.py"), "--samples", str(int(args.seconds * 1000))], c))
            for c in (True, False)]
    rows.append(("rig sample (`Plant.step_codes`), median", f"{both[0]:.1f} us", f"{both[1]:.1f} us", "<= 5 us"))
    for law in LAWS:
        both = [_median(_run([sys.executable, str(HERE / "controller_step.py"), "--controller", law, "--seconds",
                              str(args.seconds), "--no-sim"], c)) for c in (True, False)]
        rows.append((f"controller tick, {law} (T = 10 ms), median", f"{both[0]:.1f} us", f"{both[1]:.1f} us", "<= 5 us"))
    fast, slow = (json.loads(_run([sys.executable, "-c", WIRE], c)) for c in (True, False))
    assert fast["compiled"] and not slow["compiled"]
    rows.append(("wire model, one frame (build, queue, arbitrate, deliver; 3 nodes, timeline on), median",
                 f"{fast['us']:.2f} us", f"{slow['us']:.1f} us", "<= 2 us"))
    for law, delay in (("gpi-smith", 0.01), ("gpi-predictor", 0.05)):
        fast, slow = (json.loads(_run([sys.executable, "-c", SIM, law, str(delay)], c)) for c in (True, False))
        assert fast["compiled"] and not slow["compiled"] and fast["mm"] == slow["mm"]
        rows.append((f"`delta-hil sim` {law} T = {delay * 1e3:g} ms, 15 s loop (x real time)",
                     f"{fast['loop_s']:.3f} s ({15 / fast['loop_s']:.0f}x)", f"{slow['loop_s']:.2f} s ({15 / slow['loop_s']:.1f}x)",
                     ">= 50x"))
        rows.append((f"`delta-hil sim` {law}: set-up of a repeated run, imports, peak RSS",
                     f"{fast['set_up_s']:.3f} s, {fast['import_s']:.2f} s, {fast['rss_mb']:.0f} MB",
                     f"{slow['set_up_s']:.3f} s, {slow['import_s']:.2f} s, {slow['rss_mb']:.0f} MB", "<= 200 MB"))
    print("| figure | compiled | interpreted (same sitting) | target |")
    print("|---|---|---|---|")
    for figure, fast_s, slow_s, target in rows:
        print(f"| {figure} | {fast_s} | {slow_s} | {target} |")


if __name__ == "__main__":
    main()
