"""Delay study: Cartesian RMS on the constant-speed circle for T = 0, 10, 20, 50, 100 ms.

    python bench/delay_study.py [--out DIR] [--delays 0,10,20,50,100] [--jobs 2]

Variants: gpi-smith (paper form, paper b0), gpi-smith with preview and
effective b0, adrc (paper b0), pd, gpi-predictor and its ablation (each row
one ``[predictor]`` option changed). Prints a Markdown table (the one in
README) and writes DIR/delay_study.json and DIR/delay_study.png.
"""
from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from delta_hil.app.experiment import simulate, summarise
from delta_hil.core.params import Config
from delta_hil.app.plots import plot_delay_study

PREDICTOR = {"controller": {"law": "gpi-predictor"}}
#: per variant, the configuration sections it changes
VARIANTS: dict[str, dict[str, dict]] = {
    "gpi-smith (paper)": {"controller": {"law": "gpi-smith"}},
    "gpi-smith + preview + effective b0": {"controller": {"law": "gpi-smith", "preview": True, "b0": "effective"}},
    "adrc (no predictor)": {"controller": {"law": "adrc"}},
    "pd + gravity ff": {"controller": {"law": "pd"}},
    "**gpi-predictor**": PREDICTOR,
    "gpi-predictor, input map M(theta_0)": {**PREDICTOR, "predictor": {"input_map": "matrix-start"}},
    "gpi-predictor, scalar effective b0": {**PREDICTOR, "predictor": {"input_map": "scalar"}},
    "gpi-predictor without feed-forward": {**PREDICTOR, "predictor": {"feedforward": False}},
    "gpi-predictor without the damping": {**PREDICTOR, "predictor": {"damping": False}},
    "gpi-predictor, Smith forward model": {**PREDICTOR, "predictor": {"form": "smith"}},
}


def one(args: tuple[str, float]) -> dict:
    variant, delay_ms = args
    cfg = Config().replace(**VARIANTS[variant], timing={"delay_s": delay_ms * 1e-3})
    rep = summarise(simulate(cfg))
    tr = rep.get("tracking", {})
    return {"variant": variant, "delay_ms": delay_ms, "status": rep["status"], "ended_at_s": rep.get("ended_at_s"),
            "cartesian_rms_mm": tr.get("cartesian_rms_mm") if rep["status"] == "completed" else None,
            "joint_rms_deg": tr.get("joint_rms_deg") if rep["status"] == "completed" else None,
            "max_abs_v": rep["voltage"]["max_abs_v"], "saturated_fraction": rep["voltage"]["saturated_fraction"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/delay-study")
    ap.add_argument("--delays", default="0,10,20,50,100")
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    delays = [float(x) for x in args.delays.split(",")]
    jobs = [(v, d) for v in VARIANTS for d in delays]
    with ProcessPoolExecutor(args.jobs) as pool:
        rows = list(pool.map(one, jobs))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "delay_study.json").write_text(json.dumps(rows, indent=2) + "\n")
    plot_delay_study(rows, out / "delay_study.png")
    print("| variant | " + " | ".join(f"T = {d:g} ms" for d in delays) + " |")
    print("|---|" + "---|" * len(delays))
    for v in VARIANTS:
        cells = []
        for r in rows:
            if r["variant"] != v:
                continue
            if r["status"] == "completed":
                sat = f", sat {100 * r['saturated_fraction']:.0f} %" if r["saturated_fraction"] > 0.01 else ""
                cells.append(f"{r['cartesian_rms_mm']:.2f} mm{sat}")
            else:
                cells.append(f"{r['status']} at {r['ended_at_s']:.2f} s")
        print(f"| {v} | " + " | ".join(cells) + " |")
    print(f"\nCartesian RMS over the constant-speed circle (5..15 s); written {out}/delay_study.json and delay_study.png")


if __name__ == "__main__":
    main()
