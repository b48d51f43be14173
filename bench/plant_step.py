"""Median and p99 wall time of one Plant.step_codes (one 1 ms sample with all sub-steps).

    python bench/plant_step.py [--samples N]

The rig follows a slow sine around home under a crude joint PD on the counters
(the controller is not part of the figure), so every path of the step is exercised.
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np

from plant_emulator.plant import Plant


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=20000)
    args = ap.parse_args()
    plant = Plant()
    hold = plant.drive.holding_voltage(1.86)
    counts_per_rad = plant.encoder.counts_per_rad
    times = np.empty(args.samples)
    counts, prev = plant.counts, plant.counts
    for k in range(args.samples):
        ref = 0.2 * math.sin(k * 2e-3) * counts_per_rad
        volts = [hold - 40.0 * (plant.encoder.unwrap(c, 0) - ref) / counts_per_rad
                 - 0.6 * (plant.encoder.unwrap(c, 0) - plant.encoder.unwrap(q, 0)) / counts_per_rad / 1e-3
                 for c, q in zip(counts, prev)]
        codes = [max(plant.dac.lo, min(plant.dac.hi, round(v / plant.dac.lsb))) for v in volts]
        prev = counts
        t0 = time.perf_counter()
        counts = plant.step_codes(codes)
        times[k] = time.perf_counter() - t0
    us = times[1000:] * 1e6
    print(f"Plant.step_codes over {us.size} samples: median {np.median(us):.1f} us, p99 {np.percentile(us, 99):.1f} us, max {us.max():.1f} us")


if __name__ == "__main__":
    main()
