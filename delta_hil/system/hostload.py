"""How busy the host was between two instants, from two counters of the Linux kernel: the pressure-stall figure
``/proc/pressure/cpu`` ``some total`` (the time during which at least one runnable task waited for a CPU) and the
``steal`` column of ``/proc/stat`` (CPU time the hypervisor gave to other guests). A real-time run's report carries
them for its own seconds, so a miss or a watchdog trip on a loaded machine can be told from a defect in one reading;
the test suite's plugin adds them to a failing test. Where the kernel has neither, they are None.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["HostCounters", "LOADED_PCT", "host_load", "describe"]

#: above this share of the time with a task waiting for a CPU, the host is called loaded [%]: a real-time run's own
#: four processes (two nodes, the launcher, the emulated bus) make 9-15 % of it on a quiet 2-CPU machine
LOADED_PCT = 25.0


@dataclass(frozen=True)
class HostCounters:
    """The host's stall counters at one instant [s since boot]; None where this kernel does not have one."""

    cpu_wait_s: float | None  # /proc/pressure/cpu "some total": some runnable task waited for a CPU
    steal_s: float | None  # /proc/stat steal, summed over the CPUs
    wall_s: float  # time.monotonic()

    @classmethod
    def now(cls, pressure: Path = Path("/proc/pressure/cpu"), stat: Path = Path("/proc/stat")) -> HostCounters:
        """Read both counters now."""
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


def host_load(before: HostCounters, after: HostCounters) -> dict[str, Any]:
    """What the host did between two readings: ``wall_s``, ``cpu_wait_pct`` (the share of the time some task waited
    for a CPU), ``steal_s`` (CPU time stolen), ``load_average`` (1 min, at the end) and ``cpus``; None where unknown."""
    wall = max(after.wall_s - before.wall_s, 1e-9)
    wait = None if before.cpu_wait_s is None or after.cpu_wait_s is None else \
        round(100 * (after.cpu_wait_s - before.cpu_wait_s) / wall, 1)
    steal = None if before.steal_s is None or after.steal_s is None else round(after.steal_s - before.steal_s, 2)
    try:
        load: float | None = round(os.getloadavg()[0], 2)
    except OSError:
        load = None
    return {"wall_s": round(wall, 3), "cpu_wait_pct": wait, "steal_s": steal, "load_average": load, "cpus": os.cpu_count()}


def describe(load: dict[str, Any]) -> str:
    """One line of :func:`host_load`'s figures."""
    parts = [f"over {load['wall_s']:.1f} s"]
    if load["cpu_wait_pct"] is None:
        parts.append("CPU pressure not available (no /proc/pressure/cpu)")
    else:
        parts.append(f"some task waited for a CPU {load['cpu_wait_pct']:.0f} % of the time")
    if load["steal_s"] is not None:
        parts.append(f"the hypervisor stole {load['steal_s']:.2f} s of CPU time")
    if load["load_average"] is not None:
        parts.append(f"load average {load['load_average']:.2f} on {load['cpus']} CPUs")
    return ", ".join(parts)
