"""Real-time discipline for a node's tick loop: scheduling, CPU, memory, garbage collector.

Each step is tried where it is permitted and reported in words (the node's log
and its results file, then ``report.json`` ``realtime``), never assumed:

- SCHED_FIFO at the requested priority (Linux keeps 5 % of each second for
  other tasks: ``kernel.sched_rt_runtime_us``);
- the node pinned to a CPU of its own, when the machine has a core per node
  (plant on the first allowed CPU, controller on the second);
- ``mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT)``: what the process has
  touched stays in memory (no page faults on the tick path), and what it only
  reserved is not forced in: without ``MCL_ONFAULT`` the BLAS libraries'
  reserved buffers and every thread's 8 MB stack become resident;
- the cyclic garbage collector: everything built before the loop (the
  reference table, the observer, the codec, python-can's machinery) is moved
  to the permanent generation with ``gc.freeze()`` and the collector is off
  for the loop (``gc.disable()``): a full collection walks the hundred
  thousand objects of the reference table, longer than the watchdog. The loop creates no reference cycles that
  matter (frames, tuples and floats are freed by reference counting); the
  collector is switched back on when the loop ends;
- the interpreter's thread switch interval cut from 5 ms to 0.1 ms, and the
  helper threads (the row writer, the controller's reference sampler) run at
  normal priority on the tick thread's CPU (:func:`follow_main_thread`): a
  helper holding the GIL is never starved on the other node's CPU, and hands
  the GIL back within 0.1 ms when the tick thread wakes up. (A helper that
  inherited SCHED_FIFO at the tick thread's priority could not be preempted
  by it: it would keep the GIL until it blocked.)

Lockstep takes the same steps, with SCHED_FIFO only where each node has a CPU
of its own, and the nodes block on their sockets instead of polling: a node
that waits gives its CPU to the recorder and the helper threads, and takes it
back the moment its frame arrives (docs/timing.md, "Lockstep speed", has the
measurements).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import fcntl
import gc
import os
import stat
import sys
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

__all__ = ["RealtimeSetup", "RealtimeSlot", "enter_realtime", "leave_realtime", "follow_main_thread",
           "stop_with_launcher", "LAUNCHER_PID_ENV"]

_MCL_CURRENT, _MCL_FUTURE, _MCL_ONFAULT = 1, 2, 4
#: the CPU index each process of a run asks for (among the CPUs this process may use); the emulated bus process
#: shares the controller's: a Command then reaches it without waking another CPU, and the plant's CPU stays the
#: plant's (docs/buses.md, "Measured")
CPU_SLOT = {"plant": 0, "controller": 1, "bus": 1}
#: the thread switch interval in the loop [s] (CPython's default is 5 ms)
SWITCH_INTERVAL_S = 1e-4
_DEFAULT_SWITCH_S = sys.getswitchinterval()


@dataclass
class RealtimeSetup:
    """What was done for the loop, in words, per step."""

    scheduling: str = "normal scheduling"
    cpu: str = "not pinned"
    memory: str = "not locked"
    gc: str = "on"
    threads: str = "switch interval 5 ms"

    def as_dict(self) -> dict[str, str]:
        return {"scheduling": self.scheduling, "cpu": self.cpu, "memory": self.memory, "gc": self.gc, "threads": self.threads}

    def summary(self) -> str:
        return f"{self.scheduling}; {self.cpu}; memory {self.memory}; gc {self.gc}; threads {self.threads}"


def _scheduling(priority: int) -> str:
    if priority == 0:
        return "normal scheduling"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, AttributeError, OSError) as exc:
        return f"normal scheduling (SCHED_FIFO {priority} refused: {exc})"
    return f"SCHED_FIFO priority {priority}"


def _pin(node: str, nodes: int = 2) -> tuple[bool, str]:
    """(pinned to the CPU of ``node``'s slot, a CPU of its own for a node; what was done)."""
    try:
        allowed = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError) as exc:
        return False, f"not pinned ({exc})"
    if len(allowed) < nodes:
        return False, f"not pinned ({len(allowed)} CPU for {nodes} nodes)"
    cpu = allowed[CPU_SLOT.get(node, 0) % len(allowed)]
    try:
        os.sched_setaffinity(0, {cpu})
    except OSError as exc:
        return False, f"not pinned (CPU {cpu} refused: {exc})"
    return True, f"pinned to CPU {cpu}"


def _lock_memory() -> str:
    name = ctypes.util.find_library("c")
    if not name:
        return "not locked (no libc found)"
    libc = ctypes.CDLL(name, use_errno=True)
    if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE | _MCL_ONFAULT) != 0:
        return f"not locked (mlockall: {os.strerror(ctypes.get_errno())})"
    return "locked on fault (mlockall)"


class RealtimeSlot:
    """The machine's real-time CPUs, held by one real-time run at a time: an exclusive ``flock`` on a file of this
    user's (in ``$XDG_RUNTIME_DIR``, else the system's temporary folder). Two runs whose nodes are pinned to the same
    CPUs at the same SCHED_FIFO priority starve each other's ticks, so a second real-time run waits for the first
    to end; the kernel releases the lock when its holder ends, however it ends. Runs of other users, and nodes
    started alone, do not take it (an assumption: one user drives a machine's HIL runs)."""

    def __init__(self, path: Path | None = None) -> None:
        folder = os.environ.get("XDG_RUNTIME_DIR") or tempfile.gettempdir()
        self.path = path if path is not None else Path(folder) / f"delta-hil-realtime-{os.getuid()}.lock"
        self._fd: int | None = None

    def acquire(self, holder: str, say: Callable[[str], None]) -> bool:
        """Take the slot, waiting (interruptibly) while another run holds it; ``holder`` (who takes it, for the
        next one's message) is written into the file, ``say`` tells the user once that this run waits and for whom.
        False, and said, where the file cannot be used (not this user's, not a regular file): the run goes on
        without the slot."""
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
        except OSError as exc:
            say(f"running without the machine's real-time slot: cannot open {self.path}: {exc.strerror}")
            return False
        info = os.fstat(fd)
        if info.st_uid != os.getuid() or not stat.S_ISREG(info.st_mode):
            os.close(fd)
            say(f"running without the machine's real-time slot: {self.path} is not a file of this user's")
            return False
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                other = os.pread(fd, 512, 0).decode(errors="replace").strip() or "another process"
                say(f"waiting for the real-time run already on this machine to end ({other}); "
                    "--mode lockstep does not wait")
                fcntl.flock(fd, fcntl.LOCK_EX)
            os.ftruncate(fd, 0)
            os.pwrite(fd, holder.encode(), 0)
        except BaseException:
            os.close(fd)  # a Ctrl-C while waiting: nothing held
            raise
        self._fd = fd
        return True

    def release(self) -> None:
        """Give the slot back (nothing when it is not held)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


#: set by ``delta-hil run`` for the processes it starts: its process id
LAUNCHER_PID_ENV = "DELTA_HIL_LAUNCHER_PID"
_PR_SET_PDEATHSIG = 1


def stop_with_launcher(signum: int) -> int | None:
    """In a process started by ``delta-hil run``: ask the kernel for signal ``signum`` when the launcher dies
    (``PR_SET_PDEATHSIG``: a SIGKILLed launcher would otherwise leave its nodes running under SCHED_FIFO to the
    end of the run). The kernel sends it when the launcher's *thread* that started this process ends, so the
    launcher starts its processes from its main thread. Returns the launcher's process id (None when not started
    by one); the caller compares it with ``os.getppid()`` in case the launcher died before the request took
    effect."""
    launcher = os.environ.get(LAUNCHER_PID_ENV, "")
    if not launcher.isdigit():
        return None
    name = ctypes.util.find_library("c")
    if name:
        ctypes.CDLL(name, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signum), 0, 0, 0)
    return int(launcher)


def follow_main_thread() -> None:
    """For a helper thread, before each job: normal scheduling, and the CPU set of the process's main thread."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        os.sched_setaffinity(0, os.sched_getaffinity(os.getpid()))
    except (AttributeError, OSError):
        pass


def enter_realtime(node: str, priority: int, lockstep: bool = False, pin: bool = True, lock: bool = True) -> RealtimeSetup:
    """Prepare this process for its tick loop: pin, SCHED_FIFO at ``priority`` (0: normal scheduling), lock memory,
    freeze the collector, shorten the switch interval.

    Lockstep gets the same discipline (it is what makes it fast: a node that waits for a frame blocks, and its
    CPU serves the recorder and the helper threads until the frame wakes it), but SCHED_FIFO only when each node
    has a CPU of its own: in lockstep a node never waits for the wall clock, so two FIFO nodes sharing one CPU
    would leave every other process only the kernel's 5 % (``kernel.sched_rt_runtime_us``)."""
    setup = RealtimeSetup()
    own_cpu = False
    if pin:
        own_cpu, setup.cpu = _pin(node)
    if lockstep and priority and not own_cpu:
        setup.scheduling = f"normal scheduling (SCHED_FIFO {priority} not used in lockstep without a CPU per node)"
    else:
        setup.scheduling = _scheduling(priority)
    if lock:
        setup.memory = _lock_memory()
    gc.collect()
    gc.freeze()
    gc.disable()
    setup.gc = f"frozen ({gc.get_freeze_count()} objects) and off for the loop"
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    setup.threads = f"switch interval {sys.getswitchinterval() * 1e3:g} ms"
    return setup


def leave_realtime() -> None:
    """The loop is over: the collector back on (the frozen objects stay out of its way), the default switch interval."""
    gc.enable()
    sys.setswitchinterval(_DEFAULT_SWITCH_S)
