"""The run's processes: started with the signals held until their handles are kept, watched until the run
ends (with its progress on stderr), and stopped (SIGINT, SIGTERM, SIGKILL, each after a grace period)."""
from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterable
from pathlib import Path

from tqdm import tqdm

from delta_hil.system.rt import LAUNCHER_PID_ENV

from ..runfolder import BUS_PROCESS_LOG
from ..signals import check_interrupted, signals_held
from ..timing import MISSED_TARGET
from .recording import Tap

__all__ = ["spawn", "supervise", "Progress", "stop_all", "node_env"]


def node_env() -> dict[str, str]:
    """The nodes' environment, as it is when they start: one BLAS thread each (OpenBLAS starts a thread per core that
    spins after every call, on the other node's CPU, and reserves a 32-64 MB buffer per thread); a value the user
    set is kept."""
    return {**os.environ, "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS", "1"),
            LAUNCHER_PID_ENV: str(os.getpid())}


def spawn(into: dict[str, subprocess.Popen], name: str, cmd: list[str], log_path: Path) -> subprocess.Popen:
    """Start one of the run's processes, its output into ``log_path``, kept in ``into`` under ``name`` before a signal
    can act: Ctrl-C or SIGTERM inside ``Popen`` (which waits for the child's exec) is raised once the handle that
    stops the child is kept, not before, when the child would run on."""
    with open(log_path, "w") as log, signals_held():
        into[name] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=node_env())
    return into[name]


def supervise(procs: dict[str, subprocess.Popen], tap: Tap, duration: float, Ts: float, realtime: bool,
               wire: subprocess.Popen | None = None, stop: threading.Event | None = None) -> str:
    """Wait for both nodes, printing progress; returns why the run was cut short ('' if it was not).

    A dead controller is the plant's business (its watchdog takes it to the safe state and
    it finishes the run); a dead plant ends the run after the controller had 3 s to notice.
    The run's own emulated bus (``wire``) dying ends the run at once: the nodes have no bus left. ``stop`` set (the
    live page's stop) ends it as Ctrl-C does: the plant goes to its safe state and both nodes write their results.
    """
    progress = Progress(duration, Ts, realtime)
    try:
        while True:
            codes = {n: p.poll() for n, p in procs.items()}
            if all(c is not None for c in codes.values()):
                return ""
            if stop is not None and stop.is_set():
                return f"stopped from the live page at t = {tap.sim_time:.2f} s"
            if wire is not None and (code := wire.poll()) is not None:
                how = f"signal {-code}" if code < 0 else f"exit status {code}"
                return f"the emulated bus process died ({how}) at t = {tap.sim_time:.2f} s (see {BUS_PROCESS_LOG})"
            if codes["plant"] not in (None, 0) and codes["controller"] is None:
                try:
                    procs["controller"].wait(timeout=3.0)
                except subprocess.TimeoutExpired:
                    return f"plant exited with status {codes['plant']}"
            progress.update(tap)
            time.sleep(0.05)
            check_interrupted()  # a Ctrl-C or SIGTERM whose exception C code lost
    finally:
        progress.close()


class Progress:
    """What the user sees while a run goes, on stderr (stdout keeps the results, as a sweep does): on a terminal a
    tqdm bar of simulated seconds with the elapsed and remaining wall time, else a plain line every 5 s; in real
    time with the missed commands so far, in lockstep with its rate (simulated over wall seconds since the first
    tick). A warning line, once each, when the missed commands so far pass the target over at least a second of
    ticks, the plant's watchdog trips or the controller faults, at the simulated time they did."""

    #: the fewest ticks over which a share of missed commands is judged while the run goes
    JUDGED_AFTER_TICKS = 1000

    def __init__(self, duration: float, Ts: float, realtime: bool) -> None:
        self.duration, self.Ts, self.realtime = duration, Ts, realtime
        self.bar = tqdm(total=duration, unit="s", file=sys.stderr, dynamic_ncols=True, leave=False,
                        bar_format="  t = {n:.2f} / {total:g} s |{bar}| {elapsed} elapsed, {remaining} to go{postfix}") \
            if sys.stderr.isatty() else None
        self.last_line = time.perf_counter()
        self.first: tuple[float, float] | None = None  # (wall clock, simulated time) when the ticks were first seen
        self.warned: set[str] = set()

    def _so_far(self, tap: Tap) -> str:
        """The missed commands in real time; the rate in lockstep (empty before it can be told)."""
        if self.realtime:
            return f"{tap.missed} missed commands"
        now = time.perf_counter()
        if self.first is None:
            if tap.sim_time > 0:
                self.first = now, tap.sim_time
            return ""
        wall, sim = now - self.first[0], tap.sim_time - self.first[1]
        return f"{sim / wall:.1f}x real time" if wall > 0.2 and sim > 0 else ""

    def update(self, tap: Tap) -> None:
        t = min(self.duration, tap.sim_time)
        so_far = self._so_far(tap)
        if self.bar is not None:
            self.bar.n = t
            self.bar.set_postfix_str(f", {so_far}" if so_far else "", refresh=False)
            self.bar.refresh()
        elif time.perf_counter() - self.last_line > 5.0:
            print(f"  t = {t:6.2f} s / {self.duration:g} s" + (f", {so_far}" if so_far else ""), file=sys.stderr, flush=True)
            self.last_line = time.perf_counter()
        ticks = tap.sim_time / self.Ts
        if ticks >= self.JUDGED_AFTER_TICKS and tap.missed > MISSED_TARGET * ticks:
            self._warn("misses", f"{tap.missed} missed commands in the first {tap.sim_time:.2f} s "
                                 f"({100 * tap.missed / ticks:.2f} %): above the {100 * MISSED_TARGET:g} % target so far")
        if tap.watchdog == "tripped":
            self._warn("watchdog", f"the plant's watchdog tripped by t = {tap.sim_time:.2f} s: amplifiers off")
        if tap.controller.startswith("fault"):
            self._warn("controller", f"the controller is in its fault state by t = {tap.sim_time:.2f} s: {tap.controller}")

    def _warn(self, key: str, text: str) -> None:
        if key in self.warned:
            return
        self.warned.add(key)
        if self.bar is not None:
            self.bar.write(f"  warning: {text}", file=sys.stderr)
        else:
            print(f"  warning: {text}", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def stop_all(procs: Iterable[subprocess.Popen]) -> None:
    """SIGINT, then SIGTERM, then SIGKILL, each after a grace period."""
    procs = list(procs)
    for sig_method, grace in (("send_signal", 3.0), ("terminate", 2.0), ("kill", 2.0)):
        alive = [p for p in procs if p.poll() is None]
        if not alive:
            return
        for p in alive:
            if sig_method == "send_signal":
                p.send_signal(2)
            else:
                getattr(p, sig_method)()
        deadline = time.perf_counter() + grace
        for p in alive:
            try:
                p.wait(timeout=max(0.0, deadline - time.perf_counter()))
            except subprocess.TimeoutExpired:
                pass
