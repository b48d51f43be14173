"""The ``delta-hil`` command line.

Every command reports bad input as one line on stderr and exits with status 2.
"""
from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import math
import os
import signal
import sys
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import can
import numpy as np

from controller.registry import check_settings, law_names, resolve_law
from delta_hil.core import compiled
from delta_hil.core.buses import add_bus_options, open_bus, resolve_bus, tap_options
from delta_hil.core.errors import DEBUG_ENV, InputError, OneLineParser, UsageError, one_line
from delta_hil.core.files import write_atomic
from delta_hil.core.params import Config, ConfigError, load_config, load_plant_overlay, nest, parse_setting, plant_config
from delta_hil.core.protocol import Codec, load_database, senders
from delta_hil.core.run import RunSpec, RunStatus, add_run_options, spec_from_args
from delta_hil.core.telemetry import GROUPS

from .entry import Terminated
from .experiment import check_delay
from .runfolder import RunFolder, WriteError, check_log_name
from .timing import MISSED_TARGET, dominant_cause

__all__ = ["main"]


def _demo(args: argparse.Namespace) -> int:
    """Physics demo: a free fall with 0 V and a pose held with the closed-form holding voltage."""
    from plant_emulator.plant import Plant, PlantDiverged

    cfg = load_config(args.config)
    print(f"{'case':<10} {'t [s]':>6} {'theta [deg]':>26} {'p [mm]':>26} {'i [A]':>8}")
    for case in ("free fall", "held"):
        plant = Plant(cfg)
        volts = [float(plant.drive.holding_voltage(t)) for t in plant.dynamics.gravity_torque(plant.theta0)]
        codes = [0, 0, 0] if case == "free fall" else [plant.dac.code(v) for v in volts]
        try:
            for k in range(int(round(args.duration / plant.dt)) + 1):
                if k % int(round(0.1 / plant.dt)) == 0:
                    th = np.degrees(plant.theta)
                    p = np.array(plant.p) * 1e3
                    print(f"{case:<10} {plant.t:6.2f} {th[0]:8.2f} {th[1]:8.2f} {th[2]:8.2f} "
                          f"{p[0]:8.2f} {p[1]:8.2f} {p[2]:8.2f} {plant.current[0]:8.3f}")
                plant.step_codes(codes)
        except PlantDiverged as exc:
            print(f"{case:<10} stopped: {exc}")
    return 0


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not (v > 0 and v < 1e6):
        raise argparse.ArgumentTypeError(f"must be > 0 s and below 1e6 s (11.6 days), got {text}")
    return v


def _add_experiment_options(ap: argparse.ArgumentParser) -> None:
    """Options shared by ``sim`` and ``run``; they override the configuration file."""
    ap.add_argument("--config", help="TOML configuration file (both nodes load the same one)")
    ap.add_argument("--json", choices=["-"], help="-: the report (report.json's content) on stdout instead of the "
                                                   "summary, everything else on stderr")
    ap.add_argument("--plant-config", metavar="FILE",
                    help="TOML overlay for the plant alone: a rig that differs from the controller's nominal model "
                         "([robot], [drive], [amplifier], timing.delay_s: its real delay)")
    ap.add_argument("--controller", metavar="LAW",
                    help=f"control law: {', '.join(law_names())} or package.module:Class (default gpi-smith)")
    ap.add_argument("--delay-ms", type=float, help="input delay in ms, a whole number of samples (default 10)")
    ap.add_argument("--preview", action=argparse.BooleanOptionalAction, default=None,
                    help="feed theta*(t+T) to the forward loop (default off, the paper's form)")
    ap.add_argument("--b0", choices=["paper", "effective"], help="input gain b0 (default paper)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="change one configuration setting after --config, e.g. predictor.input_map=scalar or "
                         "controller.omega_c=[10,10,10] (TOML values; repeatable; the flags above win)")
    ap.add_argument("--duration", type=_positive, help="simulated seconds (default: the whole experiment, 15 s)")
    ap.add_argument("--out", help="run folder, new or empty (default runs/<command>-<time>)")
    ap.add_argument("--overwrite", action="store_true", help="empty the --out run folder first")
    ap.add_argument("--no-plots", action="store_true", help="skip the PNG figures")


def experiment_config(args: argparse.Namespace) -> Config:
    """The configuration file with the command-line overrides applied."""
    cfg = load_config(args.config)
    if args.set:
        try:
            cfg = cfg.replace(**nest(dict(parse_setting(s) for s in args.set)))
        except ConfigError as exc:
            raise UsageError(f"--set: {exc}") from None
    ctl: dict = {}
    if args.controller is not None:
        ctl["law"] = args.controller
    if args.preview is not None:
        ctl["preview"] = args.preview
    if args.b0 is not None:
        ctl["b0"] = args.b0
    over: dict = {"controller": ctl} if ctl else {}
    if args.delay_ms is not None:
        over["timing"] = {"delay_s": args.delay_ms * 1e-3}
    try:
        cfg = cfg.replace(**over) if over else cfg
    except ConfigError as exc:
        if args.delay_ms is not None and "timing.delay_s" in str(exc):
            raise UsageError(f"--delay-ms must be >= 0 and a whole number of {cfg.timing.sample_time_s * 1e3:g} ms samples, "
                             f"got {args.delay_ms:g}") from None
        raise
    try:
        law = resolve_law(cfg.controller.law)
    except ConfigError as exc:
        if args.controller is None:
            raise
        raise UsageError(str(exc).replace("controller.law", "--controller", 1)) from None
    check_settings(law, cfg)
    Ts = cfg.timing.sample_time_s
    duration = _duration(args, cfg)
    if duration < Ts - 1e-12:  # it would run 0 ticks and call that "completed"
        raise UsageError(f"--duration must be at least one sample ({Ts * 1e3:g} ms), got {duration:g} s")
    check_delay(cfg, duration, "the input delay")
    return cfg


def _duration(args: argparse.Namespace, cfg: Config) -> float:
    """The run's simulated seconds: ``--duration``, else the whole experiment."""
    return args.duration if args.duration is not None else cfg.trajectory.default_duration_s


def plant_overlay_of(args: argparse.Namespace, cfg: Config) -> dict[str, dict[str, Any]] | None:
    """``--plant-config``: the overlay for the plant alone, checked against ``cfg`` (None without the option)."""
    if args.plant_config is None:
        return None
    overlay = load_plant_overlay(args.plant_config, cfg)
    check_delay(plant_config(cfg, overlay), _duration(args, cfg), "the plant's input delay (--plant-config)")
    return overlay




def _timing_rows(report: dict) -> list[tuple[str, str]]:
    """The timing figures of a HIL run as aligned rows, each beside its target where it has one."""
    t = report.get("timing")
    if not t:
        return []

    def us(x: float) -> str:  # a tenth of a microsecond below 10 us: the spin loop's own lateness is 0.1-0.2 us
        return f"{x:.1f}" if abs(x) < 10 else f"{x:.0f}"

    def pct(d: dict | None) -> str:
        return "-" if not d else f"p50 {us(d['p50'])} / p99 {us(d['p99'])} / max {us(d['max'])} us"

    ticks = t.get("ticks") or 0
    missed = t.get("missed_commands") or 0
    share = missed / ticks if ticks else 0.0
    rows = [("missed commands", f"{missed} of {ticks} ({100 * share:.2f} %; target <= {100 * MISSED_TARGET:g} %: "
                                f"{'met' if share <= MISSED_TARGET else 'NOT MET'})")]
    by = t.get("misses_by_cause")
    if by and missed:
        cause = dominant_cause(by)
        rows.append(("misses by cause", ", ".join(f"{c} {n}" for c, n in by.items()) + f" (dominant: {cause})"))
    over = t.get("plant_overruns")
    if over and over.get("count"):
        rows.append(("plant overruns", f"{over['count']} (the plant itself woke late, {over['total_ms']:.1f} ms in all, "
                                       f"max {over['max_ms']:.1f} ms: its schedule slipped, not counted as misses)"))
    if t.get("tick_lateness_us"):
        rows.append(("tick lateness", pct(t["tick_lateness_us"])))
    rows.append(("feedback->command", pct(t.get("feedback_to_command_us"))))
    if t.get("startup_s") is not None:
        rows.append(("start-up", f"{t['startup_s']:.2f} s from the launch to the first tick"))
    if t.get("realtime_factor") is not None:
        rows.append(("realtime factor", f"{t['realtime_factor']:.3f} (simulated over wall time)"))
    return rows


def print_summary(report: dict, files: list[Path]) -> None:
    """Short summary table of a run on stdout."""
    status = report["status"]
    if report.get("reason"):  # the reason carries the event's own time; the run's end is said apart
        status += f": {report['reason']}"
        if report.get("ended_at_s") is not None:
            status += f" (the run ended at {report['ended_at_s']:.3f} s)"
    law = f"{report['controller']}{' + preview' if report['preview'] else ''}"
    if report["b0"] is not None:
        b0 = report["b0_rad_s2_per_v"][0]
        law += f", b0 {report['b0']} " + (f"({b0:.3g} rad/s^2/V)" if math.isfinite(b0) else
                                          "(not known: the controller wrote no results)")
    rows = [("status", status),
            ("controller", law),
            ("delay", f"{report['delay_ms']:g} ms"),
            ("simulated", f"{report['duration_s']:g} s, {report['ticks']} ticks in {report['wall_s']:.2f} s wall")]
    tr = report.get("tracking")
    if tr:
        what = "constant-speed circle" if tr["window_s"][0] > 0 else "whole run"
        if report["status"] != "completed":
            what += "; the run did not complete: figures of what ran, not of the experiment"
        rows += [("window", f"{tr['window_s'][0]:g} .. {tr['window_s'][1]:g} s ({what})"),
                 ("joint RMS", " / ".join(f"{v:.3f}" for v in tr["joint_rms_deg"]) + f" deg (max {tr['joint_max_deg']:.3f})"),
                 ("Cartesian RMS", f"{tr['cartesian_rms_mm']:.3f} mm (max {tr['cartesian_max_mm']:.3f})")]
    v = report["voltage"]
    rows += [("|V| max", " / ".join(f"{x:.2f}" for x in v["max_abs_v"]) + f" V, saturated {100 * v['saturated_fraction']:.2f} % of ticks"
              + (f", {v['non_finite_ticks']} non-finite command(s)" if v.get("non_finite_ticks") else ""))]
    rows += _timing_rows(report)
    bus = report.get("bus") or {}
    if bus.get("not_in_log"):
        rows.append(("bus log", "INCOMPLETE: sent but not recorded: " + ", ".join(f"{n} {m}" for m, n in bus["not_in_log"].items())))
    recorder_error = ((report.get("realtime") or {}).get("recorder") or {}).get("error")
    if recorder_error:
        rows.append(("bus log", recorder_error))
    width = max(len(r[0]) for r in rows)
    for k, val in rows:
        print(f"{k:<{width}}  {val}")
    if files:
        folder = files[0].parent
        count = sum(1 for p in folder.iterdir() if p.is_file())
        more = f"; {count} files in all, with the nodes' logs, results and row files" if count > len(files) else ""
        print(f"{'written':<{width}}  {folder}/ ({', '.join(f.name for f in files)}{more})")


def _sim(args: argparse.Namespace) -> int:
    """In-process closed loop of controller and plant, no bus."""
    from .experiment import simulate, summarise, write_run

    cfg = experiment_config(args)
    _check_sim_memory(_duration(args, cfg), cfg.timing.sample_time_s)
    overlay = plant_overlay_of(args, cfg)
    folder = RunFolder(args.out, "sim", args.overwrite)
    folder.check_space("sim", _duration(args, cfg))
    result = simulate(cfg, args.duration, overlay)
    report = summarise(result, mode="in-process")
    files = write_run(folder.create(), result, report, plots=not args.no_plots)
    _results(args, report, files)
    return 0 if result.status == RunStatus.COMPLETED else 1


def _results(args: argparse.Namespace, report: dict[str, Any], files: list[Path]) -> None:
    """The run's summary table, or with ``--json -`` its report as JSON (the one thing on stdout)."""
    if args.json == "-":
        sys.stdout.write(json.dumps(report, indent=2) + "\n")
    else:
        print_summary(report, files)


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


def _run(args: argparse.Namespace) -> int:
    """HIL run: plant emulator and controller as two processes on one bus."""
    with contextlib.redirect_stdout(sys.stderr) if args.json == "-" else contextlib.nullcontext():
        report, files = _launch_run(args)
    _results(args, report, files)
    if "stopped_by" in report:  # Ctrl-C 130, SIGTERM 143: what shells and CI expect of an interrupted command
        return 128 + int(signal.Signals[report["stopped_by"]])
    return 0 if report["status"] == RunStatus.COMPLETED else 1


def _launch_run(args: argparse.Namespace) -> tuple[dict[str, Any], list[Path]]:
    from .launcher import launch

    cfg = experiment_config(args)
    spec = spec_from_args(args, RunSpec(rt_priority=10))
    db = load_database(spec.dbc)
    faults = spec.validate(cfg, senders(db))
    log_name = check_log_name(args.log)
    folder = RunFolder(args.out, "run", args.overwrite)
    folder.check_space("run", _duration(args, cfg))
    bus_config, choice = resolve_bus(args, fresh_loopback_port=True)
    print(f"bus: {bus_config.get('interface')} {bus_config.get('channel')} ({choice})", flush=True)
    overlay = plant_overlay_of(args, cfg)
    return launch(cfg, replace(spec, bus=bus_config), faults, folder, log_name, choice, plots=not args.no_plots,
                  plant_overlay=overlay)


def _write_result(option: str, path: Path, text: str) -> None:
    """A result file, whole or not at all; a folder that cannot take it is one line (exit 2)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(path, text)
    except OSError as exc:
        raise UsageError(f"{option} {path}: cannot be written ({exc.strerror or exc})") from None


def _check(args: argparse.Namespace) -> int:
    """Protocol conformance check: passive (live or from a log) or active against one node."""
    from .checker import Check, CheckOptions, PassiveChecker, check_controller, check_plant, listen

    say = sys.stderr if args.json == "-" else sys.stdout  # with --json -, stdout is the JSON alone
    modes = [m for m in (args.listen is not None, args.log is not None, args.node is not None) if m]
    if len(modes) != 1:
        raise UsageError("give exactly one of --listen SECONDS, --log FILE or --node {plant,controller}")
    if args.listen is not None and not args.listen > 0:
        raise UsageError(f"--listen must be > 0 s, got {args.listen:g}")
    db = load_database(args.dbc)
    cfg = load_config(args.config)
    opt = CheckOptions(cycle_tolerance_pct=args.cycle_tolerance_pct, jitter_fraction=args.jitter_fraction,
                       gap_factor=args.gap_factor, command_deadline_ms=args.command_deadline_ms,
                       late_tolerance_pct=args.late_tolerance_pct, timing=not args.no_timing)
    if args.log is not None:
        path = Path(args.log)
        if not path.exists():
            raise UsageError(f"--log {path} does not exist")
        try:
            reader = can.LogReader(str(path))
        except Exception as exc:
            raise UsageError(f"--log {path} cannot be read as a python-can log (.blf, .asc, .log, .csv): {exc}") from None
        checker = PassiveChecker(db, opt)
        broken = ""
        try:  # frame by frame: memory does not grow with the log
            with reader:
                checker.feed_all(reader)
        except Exception as exc:  # a log damaged part way: what came before it is checked, and the damage is a finding
            broken = f"unreadable after {checker.frames} frames: {type(exc).__name__}: {exc}"
        report = checker.report()
        report.checks.append(checker.complete_run())  # a log file is a whole run
        if broken:
            report.checks.append(Check("readable log", "fail", broken))
    else:
        config, why = resolve_bus(args)
        print(f"bus: {config.get('interface')} {config.get('channel')} ({why})", file=say, flush=True)
        bus = open_bus(config, **tap_options(config.get("interface"), "checker"))
        try:
            if args.listen is not None:
                report = listen(bus, args.listen, PassiveChecker(db, opt), until_finished=args.until_finished).report()
            elif args.node == "plant":
                report = check_plant(bus, Codec(db), cfg, args.seconds, args.hold_volts, opt)
            else:
                report = check_controller(bus, Codec(db), cfg, args.seconds, args.scenario, opt)
        finally:
            bus.shutdown()
    print(report.table(), file=say)
    if args.junit:
        _write_result("--junit", Path(args.junit), report.junit())
        print(f"written {args.junit}", file=say)
    text = json.dumps(report.as_dict(), indent=2) + "\n"
    if args.json == "-":
        sys.stdout.write(text)
    else:
        out = Path(args.json) if args.json else Path(args.log).with_name("check.json") if args.log else Path("check.json")
        _write_result("--json", out, text)
        print(f"written {out}", file=say)
    return 0 if report.passed else 1


class _Version(argparse.Action):
    """``--version``: the package's version and the protocol's (the DBC's VERSION), read when asked."""

    def __init__(self, option_strings: Sequence[str], dest: str, **kwargs: Any) -> None:
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        from importlib.metadata import PackageNotFoundError, version

        try:
            package = version("delta-hil")
        except PackageNotFoundError:  # a source tree that was not installed
            from delta_hil import __version__ as package
        print(f"delta-hil {package} ({load_database().version})")
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``delta-hil``."""
    ap = OneLineParser(prog="delta-hil", description="HIL stack for an input-delayed Delta robot.")
    ap.add_argument("--version", action=_Version, help="the version of delta-hil and of its DBC protocol")
    ap.add_argument("--debug", action="store_true", help="the traceback of every error, not only of a bug (also in the nodes)")
    sub = ap.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    demo = sub.add_parser("demo", help="physics demo of the virtual rig (no controller)")
    demo.add_argument("--config", help="TOML configuration file")
    demo.add_argument("--duration", type=_positive, default=0.5, help="simulated seconds (default 0.5)")
    demo.set_defaults(func=_demo)
    sim = sub.add_parser("sim", help="in-process closed loop (controller and plant, no bus)")
    _add_experiment_options(sim)
    sim.set_defaults(func=_sim)
    run = sub.add_parser("run", help="HIL run: plant and controller as two processes over CAN")
    _add_experiment_options(run)
    run.add_argument("--log", help="bus log file name in the run folder (default bus.blf; .asc, .log, .csv by extension)")
    add_run_options(run)
    add_bus_options(run)
    run.set_defaults(func=_run)
    check = sub.add_parser("check", help="protocol conformance check of a node, passive or active")
    check.add_argument("--listen", type=float, metavar="SECONDS", help="passive: listen this long to a live bus")
    check.add_argument("--log", help="passive: check a recorded log (.blf, .asc, candump .log, .csv)")
    check.add_argument("--node", choices=["plant", "controller"], help="active: play the counterpart of this node")
    check.add_argument("--until-finished", action="store_true", help="passive: stop early when a PlantStatus ends the run")
    check.add_argument("--seconds", type=float, default=2.0, help="active: seconds of normal operation (default 2)")
    check.add_argument("--hold-volts", type=float, default=0.0, help="active plant: command this (|V| <= 2) instead of 0 V")
    check.add_argument("--scenario", choices=["stop", "implausible"], default="stop",
                       help="active controller: end by stopping the feedback, or by an implausible counter jump")
    check.add_argument("--config", help="the rig's configuration (rails, watchdog time, DAC)")
    check.add_argument("--dbc", help="protocol DBC file (default: dbc/delta_hil.dbc)")
    check.add_argument("--json", help="where to write every figure (default: check.json beside the --log, else in the "
                                      "current folder; - for stdout, the table then on stderr)")
    check.add_argument("--junit", metavar="FILE", help="also write the result as JUnit XML (one test case per check) for CI")
    check.add_argument("--cycle-tolerance-pct", type=float, default=10.0, help="mean cycle time tolerance (default 10 %%)")
    check.add_argument("--jitter-fraction", type=float, default=0.5, help="p99 of the late interval error, fraction of the cycle (default 0.5)")
    check.add_argument("--gap-factor", type=float, default=3.0, help="an interval of more cycles than this is a gap (default 3)")
    check.add_argument("--command-deadline-ms", type=float, default=0.8, help="Command after its feedback (default 0.8)")
    check.add_argument("--late-tolerance-pct", type=float, default=1.0, help="share of commands allowed past the deadline (default 1 %%)")
    check.add_argument("--no-timing", action="store_true", help="do not judge wall-clock timing (replays, slow machines)")
    add_bus_options(check)
    check.set_defaults(func=_check)
    doctor = sub.add_parser("doctor", help="is a SocketCAN interface set up for this protocol? what to fix, line by line")
    doctor.add_argument("-c", "--channel", required=True, help="the SocketCAN interface (can0, vcan0, ...)")
    doctor.add_argument("-i", "--interface", default="socketcan", help="python-can interface (only socketcan is read)")
    doctor.add_argument("--dbc", help="protocol DBC file (default: the packaged one)")
    doctor.add_argument("--json", choices=["-"], help="-: the findings as JSON on stdout instead of the lines")
    doctor.set_defaults(func=_doctor)
    sweep = sub.add_parser("sweep", help="many runs over axes of settings (grid or Monte Carlo), resumable, on "
                                         "this machine's cores or a Dask cluster")
    sweep.add_argument("spec", help="sweep spec (TOML: [sweep] and [axes]; see docs/sweeps.md and examples/)")
    sweep.add_argument("--out", help="results folder; a rerun into it resumes (default runs/sweep-<spec name>)")
    sweep.add_argument("--workers", type=_workers, help="local worker processes (default: every core)")
    sweep.add_argument("--scheduler", metavar="ADDRESS",
                       help="run on this Dask scheduler (tcp://host:8786) instead; needs delta-hil[cluster] on the workers")
    sweep.add_argument("--keep-runs", action="store_true", help="keep each run's report.json in DIR/runs/")
    sweep.add_argument("--no-plots", action="store_true", help="skip sweep.png")
    sweep.add_argument("--no-progress", action="store_true", help="no progress display on stderr")
    sweep.set_defaults(func=_sweep)
    bus = sub.add_parser("bus", help="run an emulated CAN bus (bit timing, arbitration, errors) for python-can clients",
                         add_help=False)
    bus.set_defaults(func=_bus, bus_args=[])
    return ap


def _doctor(args: argparse.Namespace) -> int:
    """``delta-hil doctor -c can0``: the link's settings against the DBC; exit 1 when something must be fixed."""
    from .doctor import diagnose, read_link

    if args.interface != "socketcan":
        raise UsageError(f"doctor reads SocketCAN links only (-i socketcan), got -i {args.interface}: for a vendor "
                         "interface use its own tool, then `delta-hil check --listen` on it")
    link = read_link(args.channel)  # a LinkError: one line, exit 2
    found = diagnose(link, load_database(args.dbc))
    failed = any(f.level == "fail" for f in found)
    if args.json == "-":
        sys.stdout.write(json.dumps({"channel": args.channel, "ready": not failed,
                                     "findings": [{"level": f.level, "what": f.what, "fix": f.fix} for f in found]},
                                    indent=2) + "\n")
        return 1 if failed else 0
    for f in found:
        print(f"{f.level.upper():<4}  {f.what}" + (f"\n      fix: {f.fix}" if f.fix and f.level != "ok" else ""))
    print(f"{args.channel}: " + ("must be fixed before a run" if failed else "ready" +
                                 (" (see the warnings)" if any(f.level == "warn" for f in found) else "")))
    return 1 if failed else 0


def _workers(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number of processes, got {text!r}") from None
    if not 1 <= n <= 1024:
        raise argparse.ArgumentTypeError(f"must be 1 to 1024, got {n}")
    return n


def _sweep(args: argparse.Namespace) -> int:
    """``delta-hil sweep SPEC``: every point not yet in the results folder; the table, the files, what failed."""
    from .sweep import format_summary, format_table, load_spec, run_sweep

    spec = load_spec(args.spec)
    out = Path(args.out or f"runs/sweep-{Path(args.spec).stem}")
    n_points = len(spec.points())
    print(f"sweep {args.spec}: {n_points} points x {spec.repeat} = {n_points * spec.repeat} {spec.kind} runs -> {out}/",
          flush=True)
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


def _bus(args: argparse.Namespace) -> int:
    """``delta-hil bus ...``: the emulated bus process (its own options; ``delta-hil bus --help``)."""
    from delta_hil.core.emulated import main as bus_main

    return bus_main(args.bus_args)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    try:
        argv = list(sys.argv[1:] if argv is None else argv)
        if "--debug" in itertools.takewhile(lambda a: a.startswith("-"), argv):  # before the subcommand
            os.environ[DEBUG_ENV] = "1"  # the nodes it starts inherit it
        if argv[:1] == ["bus"]:  # the bus process parses its own options
            return _bus(argparse.Namespace(bus_args=argv[1:]))
        args = build_parser().parse_args(argv)
        if notice := compiled.notice():  # the run goes on, interpreted: say so once
            print(notice, file=sys.stderr)
        return args.func(args)
    except WriteError as exc:  # the run happened; its results did not fit
        return one_line("delta-hil", exc, 1)
    except InputError as exc:  # bad input or environment, one line; anything else is a bug and keeps its traceback
        return one_line("delta-hil", exc, 2)
    except Terminated:
        print("delta-hil: terminated (SIGTERM)", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print("delta-hil: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # stdout's reader went away (``| head``): the run's files are written, nothing to say
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # so the exit's flush does not fail again
        return 141


if __name__ == "__main__":
    sys.exit(main())
