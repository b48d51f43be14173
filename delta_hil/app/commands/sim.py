"""``delta-hil sim``: the closed loop in one process, no bus."""
from __future__ import annotations

import argparse
import os

from delta_hil.errors import UsageError
from delta_hil.runtime.spec import RunStatus
from delta_hil.runtime.telemetry import GROUPS

from ..runfolder import RunFolder
from .options import add_experiment_options, duration_of, experiment_config, plant_overlay_of
from .report import print_results

__all__ = ["add_parser"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    """``delta-hil sim``: its parser."""
    sim = sub.add_parser("sim", help="in-process closed loop (controller and plant, no bus)")
    add_experiment_options(sim)
    sim.set_defaults(func=command)


def command(args: argparse.Namespace) -> int:
    """In-process closed loop of controller and plant, no bus."""
    from ..experiment import simulate, summarise, write_run

    cfg = experiment_config(args)
    _check_sim_memory(duration_of(args, cfg), cfg.timing.sample_time_s)
    overlay = plant_overlay_of(args, cfg)
    folder = RunFolder(args.out, "sim", args.overwrite)
    folder.check_space("sim", duration_of(args, cfg))
    result = simulate(cfg, args.duration, overlay)
    report = summarise(result, mode="in-process")
    files = write_run(folder.create(), result, report, plots=not args.no_plots)
    print_results(args, report, files)
    return 0 if result.status == RunStatus.COMPLETED else 1


def available_memory(meminfo: str = "/proc/meminfo") -> int | None:
    """Bytes the kernel says a new process can have without swapping (Linux's MemAvailable: free memory plus the
    page cache it can drop; MemFree alone refuses runs on a machine with a warm cache); elsewhere the free pages;
    None when neither is known."""
    try:
        with open(meminfo) as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def _check_sim_memory(duration_s: float, Ts: float) -> None:
    """``sim`` keeps every tick in memory (``run`` streams them): refuse a run that would need more than half of
    the memory available now, with the figures."""
    need = int(round(duration_s / Ts)) * 8 * sum(w for *_, w in GROUPS)  # simulate()'s Telemetry: every group
    free = available_memory()
    if free is None:
        return
    if need > free / 2:
        raise UsageError(f"--duration {duration_s:g} s: sim keeps every tick in memory ({need / duration_s / 1e6:.2f} MB per "
                         f"simulated second, {need / 1e9:.1f} GB in all) and {free / 1e9:.1f} GB are available; use "
                         "`run --mode lockstep` (the same result, its memory does not grow with the run) or a shorter --duration")
