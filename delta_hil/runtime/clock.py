"""The tick clock: absolute 1 kHz deadlines in real time (sleep, then spin), or none in lockstep."""
from __future__ import annotations

import time

__all__ = ["TickClock"]


class TickClock:
    """Deadline k is t0 + k * period on ``time.perf_counter``.

    In real time :meth:`wait_until` sleeps until ``spin_s`` before the deadline and
    spins the rest (the platform notes: p99 lateness 0.14-0.16 ms on these
    machines, against 0.6-1.0 ms with sleep alone). In lockstep it returns at once.
    """

    def __init__(self, period_s: float, realtime: bool, spin_s: float = 200e-6) -> None:
        self.period = period_s
        self.realtime = realtime
        self.spin = spin_s
        self.t0 = time.perf_counter()

    def start(self) -> None:
        """Tick 0 is now."""
        self.t0 = time.perf_counter()

    def reanchor(self, k: int) -> None:
        """Tick k is now: after a stall of this process its schedule slips instead of running ticks back to back."""
        self.t0 = time.perf_counter() - k * self.period

    def deadline(self, k: int) -> float:
        """perf_counter time of tick k [s]."""
        return self.t0 + k * self.period

    def wait_until(self, t: float) -> float:
        """Block until t (real time only); returns the lateness now - t [s]."""
        if self.realtime:
            rest = t - self.spin - time.perf_counter()
            if rest > 0:
                time.sleep(rest)
            while time.perf_counter() < t:
                pass
        return time.perf_counter() - t

    def elapsed(self) -> float:
        """Wall seconds since tick 0."""
        return time.perf_counter() - self.t0
