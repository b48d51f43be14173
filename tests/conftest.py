"""Shared fixtures: parameter sets used across the tests, and programs' mains in forked processes."""
import multiprocessing
import os
import signal
import subprocess
import sys
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from delta_hil.model.params import Config

pytest_plugins = ("hostload",)  # a failing test says how busy the host was meanwhile

# A suite started in the background (`nohup python -m pytest ... &`, a CI runner's job) inherits SIGINT ignored, and
# an ignored signal stays ignored across exec: every process a test starts (python-can's logger, `delta-hil run`) would
# then ignore the SIGINT the test stops it with, and outlive it. Python's own handler is reset at exec, so with it
# here each child starts with SIGINT's default disposition, as it would from a terminal.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


#: helpers the standard library starts once and keeps for the session (not a test's to reap)
SESSION_HELPERS = (b"multiprocessing.resource_tracker", b"multiprocessing.forkserver")
#: how long a test's processes may take to exit by themselves after it ended [s]
REAP_GRACE_S = 3.0


def _pids() -> set[int]:
    return {int(name) for name in os.listdir("/proc") if name.isdigit()}


def _process(pid: int) -> tuple[int, bytes] | None:
    """(parent pid, command line) of a live process; None for one that is gone or a zombie."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            stat = f.read()
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            cmd = f.read().replace(b"\0", b" ").strip()
    except OSError:
        return None
    state, ppid = stat[stat.rfind(b")") + 2:].split()[:2]  # after the command name, which may hold anything
    return None if state == b"Z" else (int(ppid), cmd)


def _started_here(before: set[int]) -> dict[int, bytes]:
    """The processes this test process started since ``before`` was taken, and theirs: new children of ours and
    everything under them (not the new children of a process that was already there, such as the renderer of a
    browser a module's fixture started)."""
    procs = {pid: info for pid in _pids() - before if (info := _process(pid)) is not None}
    new: dict[int, bytes] = {}
    grew = True
    while grew:
        grew = False
        for pid, (ppid, cmd) in procs.items():
            if pid not in new and (ppid == os.getpid() or ppid in new) and not any(h in cmd for h in SESSION_HELPERS):
                new[pid] = cmd
                grew = True
    return new


@pytest.fixture(autouse=True)
def _reaps_what_it_starts(request) -> Iterator[None]:
    """Whatever a test started and left running when it ended, pass or fail (a child it did not stop, a bus process
    of a run it abandoned), is killed after REAP_GRACE_S, with a warning naming the test and the processes: nothing
    outlives its test, and a leak shows in the summary."""
    if not os.path.isdir("/proc"):
        yield
        return
    before = _pids()
    yield
    deadline = time.monotonic() + REAP_GRACE_S
    while (left := _started_here(before)) and time.monotonic() < deadline:
        time.sleep(0.05)
    if left:
        for pid in left:
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass
        names = "; ".join(f"{pid} {cmd.decode(errors='replace')[:120]}" for pid, cmd in left.items())
        warnings.warn(f"{request.node.nodeid} left {len(left)} process(es) running, killed: {names}", stacklevel=1)


@pytest.fixture
def cfg() -> Config:
    return Config()


@pytest.fixture
def ideal_cfg() -> Config:
    """No friction, no ripple, no back EMF (for energy conservation)."""
    return Config().replace(
        drive={"coulomb": 0.0, "stribeck_peak": 0.0, "viscous": 0.0, "ripple_amplitude": 0.0, "K2": 0.0},
    )


@pytest.fixture
def tolerant() -> tuple[str, ...]:
    """`delta-hil run` arguments for a real-time run whose subject is not the watchdog: the plant's 20 ms watchdog
    (and the controller's backlog limit, which follows it) would trip on a loaded machine's 20 ms stall and end the
    run in its safe state; 0.5 s does not (test_third_party gives the node itself the same, by a config file)."""
    return ("--set", "safety.watchdog_s=0.5")


class Forked:
    """``main(argv)`` in a process forked from the test process, its imports done (a process of its own spends
    seconds importing first, about 25 s in the vcan guest); its stdout and stderr into ``log`` (the test process's
    without one). Waited for as a Popen."""

    def __init__(self, main: Callable[[list[str]], int], argv: list[str], log: Path | None = None) -> None:
        self.name = f"{main.__module__}.{main.__name__}"
        self.proc = multiprocessing.get_context("fork").Process(target=self._run, args=(main, argv, log))
        self.proc.start()

    @staticmethod
    def _run(main: Callable[[list[str]], int], argv: list[str], log: Path | None) -> None:
        if log is not None:
            fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            os.dup2(fd, 1)
            os.dup2(fd, 2)
            os.close(fd)
            sys.stdout = sys.stderr = open(1, "w", buffering=1, closefd=False)
        sys.argv = [main.__module__, *argv]
        sys.exit(main(argv))

    def wait(self, timeout: float) -> int:
        self.proc.join(timeout)
        if self.proc.exitcode is None:
            raise subprocess.TimeoutExpired(self.name, timeout)
        return self.proc.exitcode

    def poll(self) -> int | None:
        return self.proc.exitcode

    def terminate(self) -> None:
        self.proc.terminate()

    def kill(self) -> None:
        self.proc.kill()
        self.proc.join()


@pytest.fixture
def forked() -> Iterator[Callable[..., Forked]]:
    """Start ``main(argv)`` in a forked process: ``forked(main, argv, log=None)`` gives its :class:`Forked`; what is
    still running when the test ends is killed."""
    started: list[Forked] = []

    def start(main: Callable[[list[str]], int], argv: list[str], log: Path | None = None) -> Forked:
        started.append(process := Forked(main, argv, log))
        return process

    yield start
    for process in started:
        if process.poll() is None:
            process.kill()


@pytest.fixture
def can_logger() -> Iterator[Callable[..., subprocess.Popen]]:
    """Start python-can's own logger (``python -m can.logger ARGS``) and return once it says it listens (its
    "Can Logger (Started on ...)" line comes after it joined the bus): its import takes 1-2 s on a quiet host and far
    longer on a loaded one, so a fixed wait loses the first frames. What is still running at the end is stopped."""
    started: list[subprocess.Popen] = []

    def start(*args: str) -> subprocess.Popen:
        proc = subprocess.Popen([sys.executable, "-m", "can.logger", *args], stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)
        started.append(proc)
        said = []
        for line in proc.stdout:
            said.append(line)
            if line.startswith("Can Logger (Started on"):
                return proc
        raise AssertionError("python-can's logger ended before it listened:\n" + "".join(said))

    yield start
    for proc in started:
        stop_can_logger(proc)


def stop_can_logger(proc: subprocess.Popen) -> None:
    """SIGINT, as a user stops python-can's logger (it then closes its file); killed if it has not ended in 60 s."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    if proc.stdout is not None:
        proc.stdout.close()


def nodes_said(folder: Path, names: tuple[str, ...] = ("controller.log", "plant.log", "controller.json",
                                                      "plant.json")) -> str:
    """The ends of the nodes' logs and results in ``folder``, for a failure's message: what the nodes said."""
    parts = []
    for name in names:
        f = folder / name
        text = f.read_text(errors="replace") if f.exists() else "(none)"
        parts.append(f"--- {name}: {text[-600:]}")
    return "\n".join(parts)


def pytest_configure(config):
    """The project's modules compiled to bytecode once, before the first test, where the environment asks Python not
    to write it (``PYTHONDONTWRITEBYTECODE``, as on the CI machines): the suite starts some hundreds of launchers and
    node processes, and each would compile every module it imports from source again. Python reads bytecode that
    is there whatever that setting says, and recompiles a module whose source changed since. An installed wheel has
    its bytecode from pip; a folder that cannot be written is left as it is."""
    if not sys.dont_write_bytecode or hasattr(config, "workerinput"):  # once, in the process that starts the workers
        return
    import compileall

    import controller
    import delta_hil
    import plant_emulator

    for package in (delta_hil, controller, plant_emulator):
        compileall.compile_dir(Path(package.__file__).parent, quiet=2)


def pytest_collection_modifyitems(config, items):
    """vcan (sja1000) tests skip where vcan0 (can0 and can1) are not up; with DELTA_HIL_REQUIRE_VCAN=1
    (DELTA_HIL_REQUIRE_SJA1000=1), inside the VM, they must run."""
    import os
    from pathlib import Path

    from delta_hil.bus.choose import vcan_is_up

    need = {"vcan": (vcan_is_up("vcan0"), "DELTA_HIL_REQUIRE_VCAN", "no SocketCAN vcan0 here (run them with tools/vcan-vm)"),
            "sja1000": (all(Path(f"/sys/class/net/{i}/type").exists() for i in ("can0", "can1")), "DELTA_HIL_REQUIRE_SJA1000",
                        "no CAN controllers can0 and can1 here (run them with tools/vcan-vm --sja1000)")}
    for marker, (up, required, why) in need.items():
        if up:
            continue
        if os.environ.get(required) == "1":
            raise pytest.UsageError(f"{required}=1 but the interfaces of the {marker} tests are not up")
        for item in items:
            if marker in item.keywords:
                item.add_marker(pytest.mark.skip(reason=why))
