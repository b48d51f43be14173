"""Median and p99 wall time of one controller tick for all three joints.

    python bench/controller_step.py [--controller gpi-smith|adrc|pd|gpi-predictor] [--delay-ms T] [--seconds S]
                                    [--estimate-payload] [--estimate-friction]

One tick = counter unwrapping, reference lookup, observer, predictor, law,
rail limiting and DAC quantisation (one call of the compiled tick kernel, or its
interpreted source with DELTA_HIL_COMPILED=0), with the collector frozen and off as in
the controller node (``delta_hil.system.rt``). The controller drives the virtual rig
through the paper's experiment; only the controller's call is timed. Also
prints the wall time of ``delta-hil sim`` for the default experiment (loop and
set-up, no files written).
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from controller.registry import BUILTIN_LAWS
from controller.loop import Controller
from delta_hil.app.experiment import simulate
from delta_hil.model.params import Config
from delta_hil.system.rt import enter_realtime, leave_realtime
from plant_emulator.plant import Plant


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", default="gpi-smith", choices=list(BUILTIN_LAWS))
    ap.add_argument("--delay-ms", type=float, default=10.0)
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--no-sim", action="store_true", help="only the tick, not the sim run after it")
    ap.add_argument("--estimate-payload", action="store_true", help="gpi-predictor: with on-line payload estimation")
    ap.add_argument("--estimate-friction", action="store_true", help="gpi-predictor: and the friction scale")
    args = ap.parse_args()
    cfg = Config().replace(controller={"law": args.controller}, timing={"delay_s": args.delay_ms * 1e-3},
                           predictor={"estimate_payload": args.estimate_payload or args.estimate_friction,
                                      "estimate_friction": args.estimate_friction})
    ctl, plant = Controller(cfg, args.seconds), Plant(cfg)
    n = int(args.seconds / cfg.timing.sample_time_s)
    times = np.empty(n)
    counts = plant.counts
    enter_realtime("controller", 0, pin=False, lock=False)  # the node's collector discipline: frozen and off
    for k in range(n):
        t0 = time.perf_counter()
        codes = ctl.step_counts(counts)
        times[k] = time.perf_counter() - t0
        counts = plant.step_codes(codes)
    leave_realtime()
    us = times[100:] * 1e6
    print(f"controller tick ({args.controller}, T = {args.delay_ms:g} ms) over {us.size} ticks: median {np.median(us):.1f} us, "
          f"p99 {np.percentile(us, 99):.1f} us, max {us.max():.1f} us")
    if args.no_sim:
        return
    result = simulate(cfg)
    print(f"delta-hil sim, default {result.telemetry.n * cfg.timing.sample_time_s:g} s experiment: "
          f"{result.wall_s:.2f} s wall ({result.extra['loop_wall_s']:.2f} s loop, the rest set-up)")


if __name__ == "__main__":
    main()
