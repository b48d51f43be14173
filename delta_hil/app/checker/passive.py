"""The passive check: every frame seen, live on a bus or from a log file, against the DBC and the protocol's
rules (the per-frame rules compiled in :mod:`delta_hil.app.passive`)."""
from __future__ import annotations

import time
from collections.abc import Iterable
from typing import Any

import can
from cantools.database.can import Database

from delta_hil.bus.choose import InTimeOrder
from delta_hil.system.compiled import choose
from delta_hil.system.hostload import LOADED_PCT

from .report import Check, CheckOptions, Report

#: the per-frame pass, compiled at install (the same source runs interpreted)
_passive = choose("delta_hil.app.passive")


BACKWARDS_S = _passive.BACKWARDS_S

#: PlantStatus modes that end a run
RUN_OVER = ("finished", "fault", "aborted")


class PassiveChecker(can.Listener):
    """Feed frames with :meth:`feed` (timestamps in seconds; as a python-can listener, each frame it receives), then
    :meth:`report`."""

    def __init__(self, db: Database, options: CheckOptions | None = None, judge: set[str] | None = None,
                 reactive: frozenset[str] = frozenset()) -> None:
        """``judge``: the DBC nodes whose timing is judged (active mode: the node under test); default all.
        ``reactive``: messages whose pace the checker itself sets (their cycle is not judged)."""
        self.db, self.opt = db, options or CheckOptions()
        self.judge, self.reactive = judge, reactive
        self.state = _passive.Pass(db, self.opt.gap_factor, self.opt.command_deadline_ms * 1e-3)
        #: one frame through every per-frame rule (the compiled pass's own method)
        self.feed = self.state.feed

    @property
    def frames(self) -> int:
        """Frames fed."""
        return self.state.frames

    @property
    def violations(self) -> dict[str, list[str]]:
        """The first EXAMPLES_KEPT violations of each check, by check."""
        return self.state.violations

    @property
    def violation_count(self) -> dict[str, int]:
        """How many violations of each check."""
        return self.state.violation_count

    @property
    def mode(self) -> dict[str, str]:
        """Each status message's last Mode."""
        return self.state.mode

    def feed_all(self, frames: Iterable[can.Message]) -> PassiveChecker:
        self.state.feed_all(frames)
        return self

    def on_message_received(self, msg: can.Message) -> None:
        self.state.feed(msg)

    # -- report ------------------------------------------------------------
    def complete_run(self) -> Check:
        """A log of a whole run ends with the plant's final status (finished, fault or aborted): one that stops
        before it was cut short (a killed launcher, a full disk) and says nothing of how the run ended."""
        last = self.mode.get("PlantStatus")
        if last in RUN_OVER:
            return Check("complete log", "pass", f"the log ends after the plant's final status ({last})")
        seen = f"the last PlantStatus says {last!r} at SimTime {self.state.sim_time:g} s" if last else "no PlantStatus at all"
        return Check("complete log", "fail", f"incomplete log: it stops before the run's final status frames ({seen})")

    def report(self) -> Report:
        checks = [self._from_violations(name, what) for name, what in (
            ("timestamps", f"every frame's timestamp finite, none more than {BACKWARDS_S:g} s before the latest before it"),
            ("known IDs", "every ID is in the DBC, standard or extended as defined"),
            ("frame format", "no remote or error frames"),
            ("DLC", "every frame has its DBC length"),
            ("signal ranges", "every signal within its DBC range"),
            ("E2E CRC", "every profile-2 CRC valid"),
            ("alive counters", "every alive counter advances by exactly one"),
            ("single sender", "one sender per ID: no second E2E stream interleaved with the first"),
            ("ticks", "feedback ticks advance by one, never backwards"),
            ("status modes", "status modes change only forwards; SimTime never goes back"),
        )]
        checks.append(self._command_check())
        checks += self._cycle_checks()
        return Report(checks, self.frames, self._span())

    def _span(self) -> float:
        """Seconds from the first frame to the last."""
        first, last = self.state.first, self.state.last
        return last - first if first is not None and last is not None else 0.0

    def _from_violations(self, name: str, what: str) -> Check:
        count = self.violation_count.get(name, 0)
        if not count:
            return Check(name, "pass", what, {"violations": 0})
        examples = self.violations[name][:3]
        return Check(name, "fail", f"{count} violations, e.g. {examples[0]}", {"violations": count, "examples": examples})

    def _command_check(self) -> Check:
        if self.judge is not None and "Controller" not in self.judge:
            return Check("command answers", "skip", "the commands are the checker's own")
        unanswered = self.violation_count.get("command answers", 0)
        latency = self.state.cmd_latency
        latency.flush()
        answered, late = latency.n, self.state.cmd_late
        if not answered and not unanswered:
            return Check("command answers", "skip", "no Command/Feedback traffic seen")
        figures: dict[str, Any] = {"answered": answered, "unanswered_commands": unanswered, "late": late}
        if answered:
            figures["latency_us"] = latency.summary_us()
        if unanswered:
            return Check("command answers", "fail", f"{unanswered} commands answer no feedback, e.g. "
                         f"{self.violations['command answers'][0]}", figures)
        if not self.opt.timing or self.state.lockstep:
            return Check("command answers", "pass", f"{answered} commands each answer a feedback tick (deadline not checked: "
                         f"{'lockstep' if self.state.lockstep else 'timing off'})", figures)
        if late > self.opt.late_tolerance_pct / 100 * answered:
            return Check("command answers", "fail", f"{late} of {answered} commands later than "
                         f"{self.opt.command_deadline_ms:g} ms after their feedback as the log timestamps both "
                         f"(tolerance {self.opt.late_tolerance_pct:g} %; p99 {figures['latency_us']['p99']:.0f} us)", figures)
        return Check("command answers", "pass", f"{answered} commands, {late} later than {self.opt.command_deadline_ms:g} ms "
                     f"after their feedback as the log timestamps both (tolerance {self.opt.late_tolerance_pct:g} %; "
                     f"p99 {figures['latency_us']['p99']:.0f} us)", figures)

    def _cycle_checks(self) -> list[Check]:
        out = []
        span, lockstep = self._span(), self.state.lockstep
        for m in self.db.messages:
            if not m.cycle_time or (self.judge is not None and not set(m.senders) & self.judge):
                continue
            if m.name in self.reactive:
                out.append(Check(f"cycle {m.name}", "skip", "paced by the checker's own frames (see command timing)"))
                continue
            name, cycle = f"cycle {m.name}", m.cycle_time * 1e-3
            a = self.state.streams[m.name]
            if a.n < 2:
                if span > 5 * cycle and self.opt.timing and not lockstep:
                    out.append(Check(name, "fail", f"{a.n} frames in {span:.3f} s, expected one every {m.cycle_time} ms",
                                     {"frames": a.n}))
                else:
                    out.append(Check(name, "skip", f"{a.n} frames: too few to judge"))
                continue
            # jitter on the late side: a frame may come early (status frames are also sent on a change of mode,
            # a control frame after a late one catches up), but not late
            mean, jitter, gaps, longest = a.mean, a.late.percentile(99), a.gaps, a.longest
            fig = {"frames": a.n, "mean_ms": round(mean * 1e3, 4), "jitter_p99_ms": round(jitter * 1e3, 4),
                   "gaps": gaps, "max_interval_ms": round(longest * 1e3, 3)}
            if not self.opt.timing or lockstep:
                out.append(Check(name, "skip", f"wall-clock timing not judged ({'lockstep' if lockstep else 'timing off'})", fig))
                continue
            problems = []
            if abs(mean - cycle) > self.opt.cycle_tolerance_pct / 100 * cycle:
                problems.append(f"mean {mean * 1e3:.3f} ms vs {m.cycle_time} ms")
            if jitter > self.opt.jitter_fraction * cycle:
                problems.append(f"jitter p99 {jitter * 1e3:.3f} ms")
            if gaps:
                problems.append(f"{gaps} gap{'' if gaps == 1 else 's'} (longest {longest * 1e3:.1f} ms)")
            out.append(Check(name, "fail" if problems else "pass",
                             "; ".join(problems) or f"mean {mean * 1e3:.3f} ms, jitter p99 {jitter * 1e3:.3f} ms, no gaps", fig))
        return out


def explain_timing(report: Report, run: dict[str, Any] | None) -> None:
    """Add to each failing timing check (a message's cycle, the command answers) whether host stalls explain it, from
    the run's own ``report.json`` (``run``; None for a log without one): the plant's overruns (its own late wake-ups)
    against the longest gap, and the host's load during the run; and what to pass to judge the rest without timing.
    A gap or a late answer in a log is a sender that did not run for that long: on a machine that also runs other
    work, the scheduler's, not the protocol's."""
    timing = (run or {}).get("timing") or {}
    over, host = timing.get("plant_overruns") or {}, (run or {}).get("host") or {}
    for c in report.checks:
        if c.status != "fail" or not (c.name.startswith("cycle ") or c.name == "command answers"):
            continue
        why = []
        if over.get("count"):
            why.append(f"the run's report.json counts {over['count']} plant overruns (the plant itself woke late, "
                       f"max {over['max_ms']:.1f} ms)")
            longest, cycle = c.figures.get("max_interval_ms"), c.figures.get("mean_ms")
            if longest is not None and cycle is not None and longest > over["max_ms"] + 2 * cycle:
                why[-1] += f", which do not explain a {longest:.1f} ms gap"
        if (host.get("cpu_wait_pct") or 0) >= LOADED_PCT:
            why.append(f"its host was loaded (some task waited for a CPU {host['cpu_wait_pct']:.0f} % of the time)")
        cause = ("; " + " and ".join(why)) if why else \
            "; a sender that did not run for that long makes these (a loaded machine in a real-time run)"
        c.detail += cause + "; --no-timing judges the rest"


def listen(bus: can.BusABC, seconds: float, checker: PassiveChecker, until_finished: bool = False) -> PassiveChecker:
    """Feed ``seconds`` of live traffic (or until a PlantStatus says the run ended) into ``checker``, in the order of
    the frames' receive timestamps, as a run's log is written (:class:`~delta_hil.bus.choose.InTimeOrder`: on the
    loopback bus two senders' frames can arrive out of it); what is held goes in after 0.2 s of silence."""
    order = InTimeOrder(checker)
    end = time.monotonic() + seconds
    while (remaining := end - time.monotonic()) > 0:
        frame = bus.recv(timeout=min(remaining, 0.2))
        if frame is None:
            order.flush()
        else:
            order.on_message_received(frame)
        if until_finished and checker.mode.get("PlantStatus") in RUN_OVER:
            break
    order.flush()
    return checker
