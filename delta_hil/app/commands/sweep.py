"""``delta-hil sweep SPEC``: many runs over axes of settings, resumable, on this machine's cores or a Dask cluster."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .options import whole_number

__all__ = ["add_parser"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    """``delta-hil sweep``: its parser."""
    sweep = sub.add_parser("sweep", help="many runs over axes of settings (grid or Monte Carlo), resumable, on "
                                         "this machine's cores or a Dask cluster")
    sweep.add_argument("spec", help="sweep spec (TOML: [sweep] and [axes]; see docs/sweeps.md and examples/)")
    sweep.add_argument("--out", help="results folder; a rerun into it resumes (default runs/sweep-<spec name>)")
    sweep.add_argument("--workers", type=whole_number("processes", 1, 1024), help="local worker processes (default: every core)")
    sweep.add_argument("--scheduler", metavar="ADDRESS",
                       help="run on this Dask scheduler (tcp://host:8786) instead; needs delta-hil[cluster] on the workers")
    sweep.add_argument("--keep-runs", action="store_true", help="keep each run's report.json in DIR/runs/")
    sweep.add_argument("--no-plots", action="store_true", help="skip sweep.png")
    sweep.add_argument("--no-progress", action="store_true", help="no progress display on stderr")
    sweep.set_defaults(func=command)


def command(args: argparse.Namespace) -> int:
    """``delta-hil sweep SPEC``: every point not yet in the results folder; the table, the files, what failed."""
    from ..sweep import format_summary, format_table, load_spec, run_sweep

    spec = load_spec(args.spec, check=False)
    out = Path(args.out or f"runs/sweep-{Path(args.spec).stem}")
    print(f"sweep {args.spec}: {spec.count} points x {spec.repeat} = {spec.count * spec.repeat} {spec.kind} runs -> {out}/",
          flush=True)
    spec.check(progress=not args.no_progress)  # every point's configuration, once, before the first run
    outcome = run_sweep(spec, out, args.workers, args.scheduler or "", args.keep_runs, plots=not args.no_plots,
                        progress=not args.no_progress)
    if table := format_table(outcome.rows, spec):
        print(table)
    elif spec.sampling == "random" and outcome.rows:
        print(format_summary(outcome.rows, spec))
    print(f"runs: {outcome.finished} now, {outcome.skipped} already done, {outcome.failed} of those now not completed"
          f" (status in results.csv), in {outcome.wall_s:.1f} s")
    print(f"written {out}/ ({', '.join(f.name for f in outcome.files)})")
    if outcome.lost:
        print(f"delta-hil: {outcome.lost} runs lost ({outcome.lost_reason}); run the same command again to resume",
              file=sys.stderr)
        return 1
    return 0
