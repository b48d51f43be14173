"""``delta-hil check``: protocol conformance of a node, passive (a live bus or a log) or active (playing its counterpart)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

import can

from delta_hil.bus.choose import add_bus_options, open_bus, resolve_bus, tap_options
from delta_hil.bus.protocol import Codec, load_database
from delta_hil.errors import UsageError
from delta_hil.model.params import load_config
from delta_hil.system.files import finite_json, write_atomic

from ..runfolder import LOG_SUFFIXES
from .options import number_in, positive_seconds

if TYPE_CHECKING:
    from cantools.database.can import Database

    from ..checker import CheckOptions, Report

__all__ = ["add_parser"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    """``delta-hil check``: its parser."""
    check = sub.add_parser("check", help="protocol conformance check of a node, passive or active")
    check.add_argument("--listen", type=float, metavar="SECONDS", help="passive: listen this long to a live bus")
    check.add_argument("--log", help=f"passive: check a recorded log ({', '.join(LOG_SUFFIXES)}; .log is candump's)")
    check.add_argument("--node", choices=["plant", "controller"], help="active: play the counterpart of this node")
    check.add_argument("--until-finished", action="store_true", help="passive: stop early when a PlantStatus ends the run")
    check.add_argument("--seconds", type=positive_seconds, default=2.0, help="active: seconds of normal operation (default 2)")
    check.add_argument("--hold-volts", type=float, default=0.0, help="active plant: command this (|V| <= 2) instead of 0 V")
    check.add_argument("--scenario", choices=["stop", "implausible"], default="stop",
                       help="active controller: end by stopping the feedback, or by an implausible counter jump")
    check.add_argument("--config", help="the rig's configuration (rails, watchdog time, DAC)")
    check.add_argument("--dbc", help="protocol DBC file (default: dbc/delta_hil.dbc)")
    check.add_argument("--json", help="where to write every figure (default: check.json beside the --log, else in the "
                                      "current folder; - for stdout, the table then on stderr)")
    check.add_argument("--junit", metavar="FILE", help="also write the result as JUnit XML (one test case per check) for CI")
    check.add_argument("--cycle-tolerance-pct", type=number_in(0, 100, " %"), default=10.0, help="mean cycle time tolerance (default 10 %%)")
    check.add_argument("--jitter-fraction", type=number_in(0, 100), default=0.5,
                       help="p99 of the late interval error, fraction of the cycle (default 0.5)")
    check.add_argument("--gap-factor", type=number_in(1, 1e6), default=3.0, help="an interval of more cycles than this is a gap (default 3)")
    check.add_argument("--command-deadline-ms", type=number_in(0, 1e6, " ms", above=True), default=0.8,
                       help="Command after its feedback (default 0.8)")
    check.add_argument("--late-tolerance-pct", type=number_in(0, 100, " %"), default=1.0,
                       help="share of commands allowed past the deadline (default 1 %%)")
    check.add_argument("--no-timing", action="store_true", help="do not judge wall-clock timing (replays, slow machines)")
    add_bus_options(check)
    check.set_defaults(func=command)


def command(args: argparse.Namespace) -> int:
    """Protocol conformance check: passive (live or from a log) or active against one node."""
    from ..checker import CheckOptions

    say = sys.stderr if args.json == "-" else sys.stdout  # with --json -, stdout is the JSON alone
    modes = [m for m in (args.listen is not None, args.log is not None, args.node is not None) if m]
    if len(modes) != 1:
        raise UsageError("give exactly one of --listen SECONDS, --log FILE or --node {plant,controller}")
    if args.listen is not None and not args.listen > 0:
        raise UsageError(f"--listen must be > 0 s, got {args.listen:g}")
    db = load_database(args.dbc)
    opt = CheckOptions(cycle_tolerance_pct=args.cycle_tolerance_pct, jitter_fraction=args.jitter_fraction,
                       gap_factor=args.gap_factor, command_deadline_ms=args.command_deadline_ms,
                       late_tolerance_pct=args.late_tolerance_pct, timing=not args.no_timing)
    report = _check_log(Path(args.log), db, opt) if args.log is not None else _check_bus(args, db, opt, say)
    _write_report(args, report, say)
    return 0 if report.passed else 1


def _check_log(path: Path, db: Database, opt: CheckOptions) -> Report:
    """The passive checks of a recorded log, frame by frame (memory does not grow with the log); a log damaged part
    way is checked up to the damage, which is a finding."""
    from ..checker import Check, PassiveChecker, explain_timing

    if not path.exists():
        raise UsageError(f"--log {path} does not exist")
    try:
        reader = can.LogReader(str(path))
    except Exception as exc:
        raise UsageError(f"--log {path} cannot be read as a python-can log ({', '.join(LOG_SUFFIXES)}): {exc}") from None
    checker = PassiveChecker(db, opt)
    broken = ""
    try:
        with reader:
            checker.feed_all(reader)
    except Exception as exc:
        broken = f"unreadable after {checker.frames} frames: {type(exc).__name__}: {exc}"
    report = checker.report()
    report.checks.append(checker.complete_run())  # a log file is a whole run
    if broken:
        report.checks.append(Check("readable log", "fail", broken))
    explain_timing(report, _run_report(path))
    return report


def _run_report(log: Path) -> dict | None:
    """The run's own report.json beside ``log`` (a log in its run folder), None without a readable one."""
    try:
        run = json.loads(log.with_name("report.json").read_text())
    except (OSError, ValueError):
        return None
    return run if isinstance(run, dict) else None


def _check_bus(args: argparse.Namespace, db: Database, opt: CheckOptions, say: TextIO) -> Report:
    """On a live bus: listen (passive), or play the plant's or the controller's counterpart (active)."""
    from ..checker import PassiveChecker, check_controller, check_plant, listen

    cfg = load_config(args.config)
    config, why = resolve_bus(args)
    print(f"bus: {config.get('interface')} {config.get('channel')} ({why})", file=say, flush=True)
    bus = open_bus(config, **tap_options(config.get("interface"), "checker"))
    try:
        if args.listen is not None:
            return listen(bus, args.listen, PassiveChecker(db, opt), until_finished=args.until_finished).report()
        if args.node == "plant":
            return check_plant(bus, Codec(db), cfg, args.seconds, args.hold_volts, opt)
        return check_controller(bus, Codec(db), cfg, args.seconds, args.scenario, opt)
    finally:
        bus.shutdown()


def _write_report(args: argparse.Namespace, report: Report, say: TextIO) -> None:
    """The table, the JUnit XML (``--junit``) and the JSON (``--json``: a file, beside the log by default, or -)."""
    print(report.table(), file=say)
    if args.junit:
        write_result("--junit", Path(args.junit), report.junit())
        print(f"written {args.junit}", file=say)
    text = json.dumps(finite_json(report.as_dict()), indent=2, allow_nan=False) + "\n"  # JSON: finite numbers only
    if args.json == "-":
        sys.stdout.write(text)
    else:
        out = Path(args.json) if args.json else Path(args.log).with_name("check.json") if args.log else Path("check.json")
        write_result("--json", out, text)
        print(f"written {out}", file=say)


def write_result(option: str, path: Path, text: str) -> None:
    """A result file, whole or not at all; a folder that cannot take it is one line (exit 2)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(path, text)
    except OSError as exc:
        raise UsageError(f"{option} {path}: cannot be written ({exc.strerror or exc})") from None
