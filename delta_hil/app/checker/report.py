"""What a check finds: its options, each check's outcome (pass, fail or skip with its figures) and the report
(``--json``, ``--junit``)."""
from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from typing import Any


@dataclass
class CheckOptions:
    """Tolerances of the timing checks."""

    cycle_tolerance_pct: float = 10.0  # mean interval vs GenMsgCycleTime
    jitter_fraction: float = 0.5  # p99 of how much later than the cycle time frames come, as a fraction of it
    gap_factor: float = 3.0  # an interval longer than this many cycles is a gap
    command_deadline_ms: float = 0.8  # Command k must follow Feedback2 of tick k within this
    late_tolerance_pct: float = 1.0  # share of commands that may miss the deadline (a real-time loop on a PC does)
    timing: bool = True  # False: skip wall-clock checks (lockstep runs, replays at another speed)


@dataclass
class Check:
    """One line of the pass/fail table."""

    name: str
    status: str  # "pass", "fail" or "skip"
    detail: str
    figures: dict[str, Any] = field(default_factory=dict)


@dataclass
class Report:
    checks: list[Check]
    frames: int
    seconds: float

    @property
    def passed(self) -> bool:
        """No check failed, and there was traffic to check: silence or an empty log passes nothing."""
        return self.frames > 0 and all(c.status != "fail" for c in self.checks)

    def as_dict(self) -> dict[str, Any]:
        return {"passed": self.passed, "frames": self.frames, "seconds": round(self.seconds, 6),
                "checks": [{"name": c.name, "status": c.status, "detail": c.detail, **c.figures} for c in self.checks]}

    def junit(self, suite: str = "delta-hil check") -> str:
        """The report as JUnit XML, as CI systems read it: one test case per check (a failure with its detail, a
        skip with why), and one for the traffic itself (an empty log or a silent bus fails it)."""
        cases = [*self.checks, Check("traffic", "pass" if self.frames else "fail",
                                     f"{self.frames} frames over {self.seconds:.3f} s" if self.frames else
                                     "no traffic to check (an empty or unreadable log, or a silent bus)")]
        root = ET.Element("testsuite", name=suite, tests=str(len(cases)),
                          failures=str(sum(c.status == "fail" for c in cases)),
                          skipped=str(sum(c.status == "skip" for c in cases)), time=f"{self.seconds:.6f}")
        for c in cases:
            case = ET.SubElement(root, "testcase", classname=suite.replace(" ", "."), name=c.name)
            if c.status == "fail":
                ET.SubElement(case, "failure", message=c.detail).text = c.detail
            elif c.status == "skip":
                ET.SubElement(case, "skipped", message=c.detail)
            else:
                ET.SubElement(case, "system-out").text = c.detail
        return ET.tostring(root, encoding="unicode", xml_declaration=True) + "\n"

    def table(self) -> str:
        width = max(len(c.name) for c in self.checks)
        width = max(width, len("verdict"))
        lines = [f"{'check':<{width}}  result  detail"]
        lines += [f"{c.name:<{width}}  {c.status.upper():<6}  {c.detail}" for c in self.checks]
        lines.append(f"{'verdict':<{width}}  {'PASS' if self.passed else 'FAIL':<6}  {self.frames} frames over {self.seconds:.3f} s"
                     + ("" if self.frames else ": no traffic to check (an empty or unreadable log, or a silent bus)"))
        return "\n".join(lines)
