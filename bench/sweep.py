"""Sweep throughput and scaling, each beside the ways of running many points that came before, in one sitting.

    python bench/sweep.py [--runs 12] [--duration 15] [--no-dask]

The points: the paper's experiment with the plant's platform mass 1.0..1.2 times the nominal one (so every run
has its own plant, and the reference is the same). Measured:

- ``delta-hil sim --no-plots --plant-config`` once per point (a shell loop over the command);
- ``simulate`` + ``summarise`` per point in one process (what the bench scripts did before sweeps);
- ``delta-hil sweep`` on the local pool with 1 and 2 workers, and on a Dask ``LocalCluster`` (loopback only)
  with 1 and 2 workers: per-core throughput, scaling, and the overhead per run through Dask.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np

from delta_hil.app.experiment import simulate, summarise
from delta_hil.app.sweep import load_spec, run_sweep
from delta_hil.model.params import Config


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=12)
    ap.add_argument("--duration", type=float, default=15.0)
    ap.add_argument("--no-dask", action="store_true")
    args = ap.parse_args()
    factors = np.linspace(1.0, 1.2, args.runs).tolist()
    sim_s = args.runs * args.duration
    tmp = Path(tempfile.mkdtemp(prefix="bench-sweep-"))
    spec_path = tmp / "spec.toml"
    spec_path.write_text(textwrap.dedent(f"""
        [sweep]
        duration_s = {args.duration}
        [axes]
        "plant.robot.m_p" = {{ values = {factors}, relative = "factor" }}
        """))
    spec = load_spec(spec_path)
    m_p = Config().robot.m_p
    results: dict[str, float] = {}

    t = time.perf_counter()
    for i, f in enumerate(factors):
        overlay = tmp / f"plant-{i}.toml"
        overlay.write_text(f"[robot]\nm_p = {m_p * f!r}\n")
        subprocess.run([sys.executable, "-m", "delta_hil", "sim", "--no-plots", "--duration", str(args.duration),
                        "--plant-config", str(overlay), "--out", str(tmp / f"cli-{i}")], check=True, stdout=subprocess.DEVNULL)
    results["delta-hil sim per point (CLI loop)"] = time.perf_counter() - t

    t = time.perf_counter()
    for f in factors:
        summarise(simulate(Config(), args.duration, {"robot": {"m_p": m_p * f}}))
    results["simulate + summarise per point (in-process)"] = time.perf_counter() - t

    def sweep(name: str, **kw) -> None:
        out = tmp / name.replace(" ", "-")
        o = run_sweep(spec, out, plots=False, progress=False, **kw)
        assert o.finished == args.runs and o.lost == 0, o
        results[name] = o.wall_s

    sweep("sweep, local pool, 1 worker", workers=1)
    sweep("sweep, local pool, 2 workers", workers=2)
    if not args.no_dask:
        from distributed import LocalCluster

        for n in (1, 2):
            with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                              dashboard_address=None) as cluster:
                sweep(f"sweep, Dask LocalCluster, {n} worker{'s' if n > 1 else ''}", scheduler=cluster.scheduler_address)

    base = results["simulate + summarise per point (in-process)"]
    cli = results["delta-hil sim per point (CLI loop)"]
    print(f"{args.runs} runs of {args.duration:g} s on {os.cpu_count()} cores\n")
    print("| how | wall | per run | x real time | vs in-process loop | vs CLI loop |")
    print("|---|---|---|---|---|---|")
    for name, w in results.items():
        print(f"| {name} | {w:.1f} s | {w / args.runs:.2f} s | {sim_s / w:.1f}x | {base / w:.2f}x | {cli / w:.2f}x |")
    one, two = results["sweep, local pool, 1 worker"], results["sweep, local pool, 2 workers"]
    print(f"\nlocal pool scaling, 2 workers against 1: {one / two:.2f}x")
    if not args.no_dask:
        d1, d2 = results["sweep, Dask LocalCluster, 1 worker"], results["sweep, Dask LocalCluster, 2 workers"]
        print(f"Dask scaling, 2 workers against 1: {d1 / d2:.2f}x")
        print(f"Dask overhead per run against the local pool (1 worker each): {(d1 - one) / args.runs * 1e3:.0f} ms "
              f"= {100 * (d1 - one) / one:.1f} % of a run")


if __name__ == "__main__":
    main()
