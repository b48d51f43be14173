"""A pytest plugin: a test that fails says how busy the host was while it ran, so a failure on a loaded machine can
be told from a defect in one reading.

Two counters of the Linux kernel, read when the test's call starts and ends: the pressure-stall figure
``/proc/pressure/cpu`` ``some total`` (the time, in microseconds, during which at least one runnable task waited for
a CPU) and the ``steal`` column of ``/proc/stat`` (CPU time the hypervisor gave to other guests, in clock ticks).
Where the kernel has neither, the section says so.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

SECTION = "host during the test"


@dataclass(frozen=True)
class HostCounters:
    """The host's stall counters at one instant [s since boot]; None where this kernel does not have one."""

    cpu_wait_s: float | None  # /proc/pressure/cpu "some total": some runnable task waited for a CPU
    steal_s: float | None  # /proc/stat steal, summed over the CPUs
    wall_s: float  # time.monotonic()

    @classmethod
    def now(cls, pressure: Path = Path("/proc/pressure/cpu"), stat: Path = Path("/proc/stat")) -> HostCounters:
        wait = steal = None
        try:
            some = pressure.read_text().splitlines()[0]
            wait = int(some.rsplit("total=", 1)[1]) / 1e6
        except (OSError, IndexError, ValueError):
            pass
        try:
            steal = int(stat.read_text().splitlines()[0].split()[8]) / os.sysconf("SC_CLK_TCK")
        except (OSError, IndexError, ValueError):
            pass
        return cls(wait, steal, time.monotonic())


_BEFORE = pytest.StashKey[HostCounters]()


def describe(before: HostCounters, after: HostCounters) -> str:
    """One line on what the host did between two readings: the share of the time some task waited for a CPU, the
    CPU time stolen, and the load average at the end."""
    wall = max(after.wall_s - before.wall_s, 1e-9)
    parts = [f"over {wall:.1f} s"]
    if before.cpu_wait_s is None or after.cpu_wait_s is None:
        parts.append("CPU pressure not available (no /proc/pressure/cpu)")
    else:
        parts.append(f"some task waited for a CPU {100 * (after.cpu_wait_s - before.cpu_wait_s) / wall:.0f} % of the time")
    if before.steal_s is not None and after.steal_s is not None:
        parts.append(f"the hypervisor stole {after.steal_s - before.steal_s:.2f} s of CPU time")
    try:
        parts.append(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    except OSError:
        pass
    return ", ".join(parts)


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item: pytest.Item):
    item.stash[_BEFORE] = HostCounters.now()
    return (yield)


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo):
    report = yield
    before = item.stash.get(_BEFORE, None)
    if report.when == "call" and report.failed and before is not None:
        report.sections.append((SECTION, describe(before, HostCounters.now())))
    return report

