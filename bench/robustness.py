"""Robustness table: gpi-predictor (and the paper's gpi-smith) against a rig that differs from its model.

    python bench/robustness.py [--delays 10,50,100] [--jobs 2]

Each cell is one 15 s paper experiment in ``simulate`` with a plant overlay (what ``--plant-config`` does): the
controller keeps the nominal configuration. Cartesian RMS on the constant-speed circle [mm].
"""
from __future__ import annotations

import argparse
from concurrent.futures import ProcessPoolExecutor

from delta_hil.app.experiment import simulate, summarise
from delta_hil.core.params import Config

D = Config().drive
#: the rig's differences from the nominal model (a plant overlay each; the delay one is filled per delay)
CASES: dict[str, dict] = {
    "nominal": {},
    "platform mass +50 %": {"robot": {"m_p": Config().robot.m_p * 1.5}},
    "friction x2": {"drive": {"coulomb": 2 * D.coulomb, "stribeck_peak": 2 * D.stribeck_peak, "viscous": 2 * D.viscous}},
    "plant delay -2 samples": {"timing": -2},
    "plant delay +2 samples": {"timing": +2},
}


def one(job: tuple[str, str, float]) -> tuple[str, str, float, str]:
    law, case, delay_ms = job
    cfg = Config().replace(controller={"law": law}, timing={"delay_s": delay_ms * 1e-3})
    overlay = CASES[case]
    if "timing" in overlay:
        overlay = {"timing": {"delay_s": cfg.timing.delay_s + overlay["timing"] * cfg.timing.sample_time_s}}
    rep = summarise(simulate(cfg, None, overlay or None))
    if rep["status"] != "completed":
        return law, case, delay_ms, f"{rep['status']} at {rep['ended_at_s']:.2f} s"
    sat = rep["voltage"]["saturated_fraction"]
    return law, case, delay_ms, f"{rep['tracking']['cartesian_rms_mm']:.2f}" + (f" (sat {100 * sat:.0f} %)" if sat > 0.01 else "")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--delays", default="10,50,100")
    ap.add_argument("--laws", default="gpi-predictor,gpi-smith")
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    delays, laws = [float(x) for x in args.delays.split(",")], args.laws.split(",")
    jobs = [(law, case, d) for law in laws for d in delays for case in CASES]
    with ProcessPoolExecutor(args.jobs) as pool:
        cells = {(law, case, d): text for law, case, d, text in pool.map(one, jobs)}
    print("| law | T | " + " | ".join(CASES) + " |")
    print("|---|---|" + "---|" * len(CASES))
    for law in laws:
        for d in delays:
            print(f"| {law} | {d:g} ms | " + " | ".join(cells[(law, c, d)] for c in CASES) + " |")
    print("\nCartesian RMS [mm] on the constant-speed circle (5..15 s); the controller keeps the nominal model")


if __name__ == "__main__":
    main()
