"""A run's summary, as ``sim`` and ``run`` print it: a table on stdout, or with ``--json -`` the report alone."""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from delta_hil.system.hostload import LOADED_PCT, describe

from ..timing import MISSED_TARGET, STARTUP_TARGET_S, dominant_cause

__all__ = ["timing_rows", "cause_rows", "estimates_line", "print_summary", "print_results"]


def timing_rows(report: dict) -> list[tuple[str, str]]:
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
        met = "met" if t["startup_s"] < STARTUP_TARGET_S else "NOT MET"
        rows.append(("start-up", f"{t['startup_s']:.2f} s from the launch to the first tick (target < {STARTUP_TARGET_S:g} s: {met})"))
    if t.get("realtime_factor"):
        simulated = report["duration_s"]
        line = f"{t['realtime_factor']:.3f} (simulated over the {simulated / t['realtime_factor']:.2f} s the ticks took"
        if report.get("wall_s"):
            line += f"; {simulated / report['wall_s']:.3f} over the {report['wall_s']:.2f} s wall with the start and stop"
        rows.append(("realtime factor", line + ")"))
    return rows


def cause_rows(report: dict) -> list[tuple[str, str]]:
    """Who stalled or failed, beside the status: the controller's own fault where the plant's word is the status
    (a watchdog trip whose cause is the controller's stall), and in real time how busy the host was during the ticks,
    with the advice when a loaded host may explain a missed target, a trip or a fault that no injected fault did."""
    rows = []
    ctl = report.get("controller_node") or {}
    if ctl.get("fault") and ctl["fault"] not in str(report.get("reason", "")):
        rows.append(("controller fault", f"{ctl['fault']}" + (f" ({ctl['fault_code']})" if ctl.get("fault_code") else "")))
    host = report.get("host")
    if host and report.get("mode") == "realtime":
        line = describe(host)
        t = report.get("timing") or {}
        missed = (t.get("missed_commands") or 0) > MISSED_TARGET * (t.get("ticks") or 0)
        injected = (report.get("faults") or {}).get("injected")
        if (host["cpu_wait_pct"] or 0) >= LOADED_PCT and (missed or report["status"] != "completed") and not injected:
            line += "; a loaded host delays the nodes' ticks: --mode lockstep does not depend on it"
        rows.append(("host", line))
    return rows


def estimates_line(est: dict[str, Any]) -> str:
    """What the law estimated on line at the end, and when an estimate was held at a bound."""
    line = f"payload {est['payload_kg']:+.3f} kg beyond robot.m_p"
    if "friction_scale" in est:
        line += f", friction x{est['friction_scale']:.3f}"
    held = est.get("at_bound")
    if held and held["spans"]:
        first = held["first_spans_s"][0]
        line += (f"; held at a bound {held['ticks']} ticks in {held['spans']} span(s), the first "
                 f"{first[0]:.3f} .. {first[1]:.3f} s")
    elif est.get("clamped_ticks"):
        line += f"; held at a bound {est['clamped_ticks']} ticks"
    else:
        line += "; never at a bound"
    return line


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
    if est := report.get("estimates"):
        rows.append(("estimates", estimates_line(est)))
    rows += timing_rows(report)
    rows += cause_rows(report)
    bus = report.get("bus") or {}
    refused = (bus.get("wire") or {}).get("refused_users")
    if refused:
        rows.append(("bus", "REFUSED connections of other users: " + ", ".join(f"uid {u} {n}x" for u, n in refused.items())
                     + " (delta-hil run --bus-group GROUP lets a group join)"))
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
        count = sum(1 for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))  # not the run-folder mark
        more = f"; {count} files in all, with the nodes' logs, results and row files" \
            if count > len(files) and report.get("mode") != "in-process" else ""
        print(f"{'written':<{width}}  {folder}/ ({', '.join(f.name for f in files)}{more})")


def print_results(args: argparse.Namespace, report: dict[str, Any], files: list[Path]) -> None:
    """The run's summary table, or with ``--json -`` its report as JSON (the one thing on stdout; where the run
    folder is goes to stderr)."""
    if args.json == "-":
        sys.stdout.write(json.dumps(report, indent=2) + "\n")
        if files:
            print(f"written: {files[0].parent}/", file=sys.stderr)
    else:
        print_summary(report, files)
