"""Reliability table: each fault kind injected into a lockstep HIL run, and what the system did.

    python bench/reliability.py [--out runs/reliability]

Prints the Markdown table of README. "Safe state after" is the simulated time from
the last valid command to the plant's watchdog trip (0 V). "Lost" compares the
frames the bus recorder logged with the frames the nodes (and the flood) sent.
Then a second table: hostile clients of the emulated bus, a user's law that fails,
the bus process killed, a full disk and Ctrl-C during the start, each reproduced
and what it ended as (``--hostile-only`` for that table alone).
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import can

from delta_hil.app.cli import main as delta_hil
from delta_hil.runtime.telemetry import read_rows

SCENARIOS = [
    ("kill:node=controller,at=1.0", "lockstep", "SIGKILL of the controller at 1 s"),
    ("stall:node=controller,at=1.0,ms=100", "realtime", "controller stalls 100 ms at 1 s"),
    ("drop:msg=Command,p=1,at=1.0", "lockstep", "every Command dropped from 1 s"),
    ("drop:msg=Command,p=0.05", "lockstep", "5 % of Commands dropped"),
    ("delay:msg=Command,ms=2,at=1.0", "realtime", "Commands 2 ms late from 1 s"),
    ("delay:msg=Command,ms=0-0.5", "realtime", "Commands delayed 0-0.5 ms (random)"),
    ("duplicate:msg=Command,p=0.1", "lockstep", "10 % of Commands sent twice"),
    ("reorder:msg=Command,p=0.02", "lockstep", "2 % of Commands swapped with the next"),
    ("reorder:msg=Feedback2,p=0.02", "lockstep", "2 % of Feedback2 swapped with the next"),
    ("bitflip:msg=Command,p=0.02", "lockstep", "one bit flipped in 2 % of Commands"),
    ("bitflip:msg=Command,p=0.02,fix_crc=1", "lockstep", "2 % of Commands corrupted with a valid CRC"),
    ("bitflip:msg=Feedback1,p=1,fix_crc=1,at=1.0,for=0.01", "lockstep", "Feedback1 corrupted with a valid CRC at 1 s"),
    ("freeze_counter:msg=Feedback1,at=1.0", "lockstep", "Feedback1 alive counter frozen from 1 s"),
    ("flood:rate=2000,at=0.5,for=1", "lockstep", "2000 random frames/s for 1 s from a third node"),
    ("forge:v=5.3,at=1,for=2", "lockstep", "a second sender of Command from 1 s: valid CRC, counter one ahead, 5.3 V"),
    # on the emulated 1 Mbit/s wire (the bus process applies these)
    ("disconnect:node=controller,at=1.0", "lockstep", "the controller's wire cut at 1 s: no ACK, it hears nothing"),
    ("disconnect:node=controller,at=1.0,for=0.05", "lockstep", "the controller's wire cut for 50 ms, then back"),
    ("biterror:burst=40,node=controller,at=1.0", "lockstep", "40 bit errors in a row on the controller's frames: bus-off"),
    ("biterror:p=0.15,node=controller", "lockstep", "bit errors on 15 % of the controller's frames: error-passive"),
    ("encoder:joint=1,at=1.0", "lockstep", "the rig's joint-1 encoder stops counting at 1 s (the arm moves on)"),
    ("busload:rate=2000", "realtime", "2000 background 8-byte frames/s from a third node (a quarter of the wire more)"),
]
WIRE = {"biterror", "disconnect", "busload"}  # fault kinds that need the run's own emulated bus


def reaction(r: dict) -> str:
    parts = []
    ctl = r.get("controller_node") or {}
    if ctl.get("fault"):
        parts.append(f"controller fault: {ctl['fault'].split(' at tick')[0].split(' (reported')[0].rstrip(',')}, 0 V")
    if ctl.get("exit_status") not in (0, None, 1):
        parts.append(f"controller exited {ctl['exit_status']}")
    trips = r["watchdog"]["trips"]
    if trips:
        parts.append("plant watchdog tripped, 0 V" + (" until re-enabled" if trips[-1].get("reenabled_at_s") is None else ""))
    seen = (r.get("id_conflict") or {}).get("plant")  # the controller's is its fault, above
    if seen:
        parts.append(f"plant: ID conflict at {seen['at_s']:.3f} s ({seen['reason'].split(':')[0]}), 0 V to the end")
    rej = {**{f"plant {k}": v for k, v in r["bus"]["rejected"]["plant"].items()},
           **{f"controller {k}": v for k, v in r["bus"]["rejected"]["controller"].items()}}
    if rej:
        parts.append("rejected " + ", ".join(f"{v} {k}" for k, v in sorted(rej.items())))
    for node, health in r["bus"].get("health", {}).items():
        said = {**{f"tx {k}": v for k, v in (health.get("tx_errors") or {}).items()},
                **{f"rx {k}": v for k, v in (health.get("rx_errors") or {}).items()},
                **{k: v for k, v in (health.get("error_frames") or {}).items() if k in ("error_passive", "bus_off", "ack_error")}}
        if said:
            parts.append(f"{node} interface: " + ", ".join(f"{v} {k}" for k, v in sorted(said.items())))
    if r["timing"].get("late_commands"):
        parts.append(f"{r['timing']['late_commands']} Commands for past ticks refused")
    if r["timing"]["missed_commands"]:
        parts.append(f"{r['timing']['missed_commands']} missed ticks held the last command")
    return "; ".join(parts) or "nothing to do"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/reliability")
    ap.add_argument("--hostile-only", action="store_true", help="only the table of hostile input")
    args = ap.parse_args()
    if not args.hostile_only:
        fault_table(Path(args.out))
    print()
    hostile_table(Path(args.out) / "hostile")


def fault_table(root: Path) -> None:
    print("| fault (`--fault`) | mode | what the system did | safe state after | run status | lost |")
    print("|---|---|---|---|---|---|")
    for i, (spec, mode, what) in enumerate(SCENARIOS):
        out = root / f"{i:02d}"
        bus = "emulated" if spec.split(":")[0] in WIRE else "loopback"
        with contextlib.redirect_stdout(io.StringIO()):
            delta_hil(["run", "--mode", mode, "--bus", bus, "--duration", "2", "--out", str(out), "--no-plots", "--overwrite",
                       "--command-timeout", "0.02", "--fault", spec])
        r = json.loads((out / "report.json").read_text())
        trips = r["watchdog"]["trips"]
        safe = f"{1e3 * trips[0]['reaction_s']:.0f} ms" if trips else "-"
        where = f"{mode}{', emulated wire' if bus == 'emulated' else ''}"
        print(f"| `{spec}` ({what}) | {where} | {reaction(r)} | {safe} | {r['status']} | {lost_anything(r, out)} |", flush=True)


# -- hostile input: each case reproduces one finding and says what it ended as ---------------------------------

def _bus_process(name: str, *options: str) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-m", "delta_hil.bus.emulated", "-c", name, *options],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    for _ in range(200):
        try:
            can.Bus(interface="emulated", channel=name, listen_only=True).shutdown()
            return proc
        except can.CanInitializationError:
            time.sleep(0.05)
    raise RuntimeError("the bus process did not start")


def _raw(name: str) -> socket.socket:
    from delta_hil.bus.emulated.server import address
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    sock.connect(address(name))
    sock.settimeout(3.0)
    return sock


def _serves(name: str) -> str:
    """'serves on' when two fresh clients still exchange a frame, with how long it took."""
    t = time.perf_counter()
    with can.Bus(interface="emulated", channel=name, node="a") as a, can.Bus(interface="emulated", channel=name, node="b") as b:
        a.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=bytes(8)), timeout=1.0)
        ok = b.recv(2.0) is not None
    return f"the bus serves on ({1e3 * (time.perf_counter() - t):.1f} ms for a fresh exchange)" if ok else "THE BUS STOPPED SERVING"


def _on_a_bus(case: Callable[[str], str], *options: str) -> str:
    name = f"bench-{os.getpid()}-{time.monotonic_ns() % 10**9}"
    proc = _bus_process(name, *options)
    try:
        said = f"{case(name)}; {_serves(name)}"
    finally:
        proc.terminate()
        try:
            code: object = proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            code = "none (SIGTERM ignored: killed)"
    return f"{said}; exit {code} on SIGTERM"


def _packet(payload: bytes, hello: bool = False) -> Callable[[str], str]:
    def case(name: str) -> str:
        sock = _raw(name)
        if hello:
            sock.send(b'H{"node": "raw"}')
            sock.recv(8192)
        sock.send(payload)
        reply = sock.recv(8192)
        sock.close()
        return f"told `{reply[:1].decode()}` \"{reply[1:].decode()[:110]}\", connection closed" if reply[:1] == b"E" else f"reply {reply[:20]!r}"
    return case


def _python_can_send(message: can.Message) -> Callable[[str], str]:
    def case(name: str) -> str:
        with can.Bus(interface="emulated", channel=name, node="peer") as peer:
            try:
                peer.send(message)
            except can.CanError as exc:
                return f"{type(exc).__name__}: {str(exc)[:80]}"
        return "sent"
    return case


def _lockstep_times(name: str) -> str:
    from delta_hil.bus.emulated.server import RECORD, SENT, record
    sock = _raw(name)
    sock.send(b'H{"node": "raw"}')
    sock.recv(8192)
    bad = (math.nan, math.inf, -1.0, 1e9)
    sock.send(b"".join(record(b"T", t, 0x100, 0, 8, bytes(8)) + SENT.pack(0.0) for t in bad))
    got = b""
    while len(got) < RECORD * len(bad):
        got += sock.recv(8192)
    sock.close()
    kinds = [got[k * RECORD:k * RECORD + 1].decode() for k in range(len(bad))]
    return f"ready times NaN, inf, -1 s and 1e9 s in lockstep: {kinds.count('c')} of {len(bad)} refused (a c record each, counted)"


def _deaf(name: str) -> str:
    from delta_hil.bus.emulated.server import DEAF_DROP_S
    deaf = _raw(name)
    deaf.send(b'H{"node": "deaf"}')
    deaf.recv(8192)
    t0, sent, got = time.perf_counter(), 0, 0
    with can.Bus(interface="emulated", channel=name, node="a") as a, can.Bus(interface="emulated", channel=name, node="b") as b:
        while time.perf_counter() - t0 < DEAF_DROP_S + 1.0:
            a.send(can.Message(arbitration_id=0x100, is_extended_id=False, data=bytes(8)), timeout=1.0)
            sent += 1
            got += b.recv(1.0) is not None
    deaf.settimeout(3.0)
    closed_after = None
    try:
        while deaf.recv(65536):
            pass
        closed_after = time.perf_counter() - t0
    except OSError:
        pass
    deaf.close()
    return (f"a client that never reads: the others got {got} of {sent} frames; it was dropped"
            + (f" (its connection closed, found {closed_after:.1f} s after the first frame)" if closed_after else " NOT"))


class Broken:
    """A user's law (``--controller bench.reliability:Broken`` style) that fails at tick 50 as ``how`` says."""

    how = "raise"

    @staticmethod
    def make():
        from controller.laws import ControlLaw

        class _Broken(ControlLaw):
            name = "broken"

            def volts(self, k, theta, est):
                if k < 50:
                    return [0.0] * 3, [0.0] * 3
                if Broken.how == "raise":
                    raise RuntimeError("division by zero in my law")
                if Broken.how in ("nan", "inf"):
                    return [float(Broken.how), 0.0, 0.0], [0.0] * 3
                return [1.0, 2.0], [0.0, 0.0]
        return _Broken


def _law(how: str) -> str:
    from delta_hil.app.experiment import simulate, summarise
    from delta_hil.model.params import Config

    Broken.how = how
    module = type(sys)("_bench_laws")
    setattr(module, "Broken", Broken.make())  # importable by name, as a user's module:Class is
    sys.modules["_bench_laws"] = module
    run = simulate(Config().replace(controller={"law": "_bench_laws:Broken"}), 0.5)
    v = summarise(run)["voltage"]
    return (f"`sim`: {run.status} at {run.ended_at_s:.3f} s: {run.reason[:100]}; 0 V from then on; "
            f"non_finite_ticks {v['non_finite_ticks']}")


def _run(argv: list[str]) -> tuple[int, dict]:
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        code = delta_hil(argv)
    out = Path(argv[argv.index("--out") + 1])
    return code, json.loads((out / "report.json").read_text()) if (out / "report.json").exists() else {}


def _bus_killed(root: Path) -> str:
    out = root / "bus-killed"
    shutil.rmtree(out, ignore_errors=True)
    proc = subprocess.Popen([sys.executable, "-m", "delta_hil", "run", "--bus", "emulated", "--duration", "20", "--out", str(out),
                             "--no-plots"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    while not (out / "plant.rows").exists() or (out / "plant.rows").stat().st_size == 0:
        time.sleep(0.1)
    time.sleep(1.0)
    marker = str(out / "bus_wire.json")
    pid = next(int(d) for d in os.listdir("/proc") if d.isdigit() and marker.encode() in _cmdline(d))
    os.kill(pid, signal.SIGKILL)
    code = proc.wait(timeout=60)
    r = json.loads((out / "report.json").read_text())
    failed = sum(sum(h["tx_errors"].values()) for h in r["bus"]["health"].values())
    return (f"exit {code}, {r['status']}: {r['reason'][:70]}; {failed} failed sends counted as failed, "
            f"{sum(r['bus']['not_in_log'].values())} in flight not in the log")


def _cmdline(pid: str) -> bytes:
    try:
        return open(f"/proc/{pid}/cmdline", "rb").read()
    except OSError:
        return b""


def _full_disk(root: Path, checked: bool) -> str:
    """A 2 s lockstep run on a 1.5 MB tmpfs: refused by the free-space check, or (the check bypassed, as if the disk
    filled from elsewhere during the run) written as far as it fits."""
    from delta_hil.app.runfolder import RunFolder

    mount = Path(tempfile.mkdtemp(prefix="full-disk-"))
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1500k", "tmpfs", str(mount)], capture_output=True).returncode:
        mount.rmdir()
        return "not measured (mounting a small tmpfs needs root)"
    check = RunFolder.check_space
    if not checked:
        RunFolder.check_space = lambda self, command, duration_s: None  # type: ignore[method-assign]
    err = io.StringIO()
    try:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
            code = delta_hil(["run", "--mode", "lockstep", "--duration", "2", "--out", str(mount / "run"), "--no-plots"])
        report = mount / "run" / "report.json"
        said = err.getvalue().strip().splitlines()[-1:] or [""]
        if not report.exists():
            return f"exit {code}, no report.json; {said[0][:150]}"
        r = json.loads(report.read_text())
        return f"exit {code}, report.json whole: {r['status']} ({r.get('reason', '')[:110]})"
    finally:
        RunFolder.check_space = check  # type: ignore[method-assign]
        subprocess.run(["umount", str(mount)], check=False)
        mount.rmdir()


def _signal(root: Path, sig: signal.Signals, after_s: float) -> str:
    out = root / f"{sig.name}-{after_s:g}"
    shutil.rmtree(out, ignore_errors=True)
    proc = subprocess.Popen([sys.executable, "-m", "delta_hil", "run", "--duration", "5", "--out", str(out), "--no-plots"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    time.sleep(after_s)
    proc.send_signal(sig)
    err = proc.communicate(timeout=60)[1].strip().splitlines()
    folder = (f"a whole aborted run ({json.loads((out / 'report.json').read_text())['status']})" if out.exists()
              else "no folder")
    return f"exit {proc.returncode}, {folder}" + (f"; stderr: {err[-1]}" if err else "")


def _refused(root: Path, argv: list[str], files: dict[str, str] | None = None, bus: bool = False) -> str:
    """A command given bad input: its exit status, the line it printed, and whether its --out folder was left.
    ``files`` are written under ``root`` first ({name: text}; "{root}" in argv names that folder); ``bus``: a bus
    process already serves the channel "{bus}"."""
    for name, text in (files or {}).items():
        (root / name).write_bytes(text.encode() if not text.startswith("BOM") else b"\xef\xbb\xbf" + text[3:].encode())
    name, proc = f"run-busy-{os.getpid()}", None  # run-*: a channel a run would start its own wire on
    argv = [a.replace("{root}", str(root)).replace("{bus}", name) for a in argv]
    out = Path(argv[argv.index("--out") + 1])
    shutil.rmtree(out, ignore_errors=True)
    if bus:
        proc = _bus_process(name)
    err = io.StringIO()
    try:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
            code = delta_hil(argv)
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(timeout=10)
    lines = err.getvalue().strip().splitlines()
    return (f"exit {code}, {len(lines)} line{'s' if len(lines) != 1 else ''}: {lines[-1][:160] if lines else ''}; "
            f"{'a folder left' if out.exists() else 'no folder'}")


def hostile_table(root: Path) -> None:
    root.mkdir(parents=True, exist_ok=True)
    cases: list[tuple[str, Callable[[], str]]] = [
        ("bus: a hello that is not a JSON object (`Hx`)", lambda: _on_a_bus(_packet(b"Hx"))),
        ("bus: a hello of 5 KB", lambda: _on_a_bus(_packet(b'H{"node": "' + b"n" * 5000 + b'"}'))),
        ("bus: a transmit packet of 6 bytes after the hello", lambda: _on_a_bus(_packet(b"T" + bytes(5), hello=True))),
        ("bus: a second hello on one connection", lambda: _on_a_bus(_packet(b'H{"node": "again"}', hello=True))),
        ("bus: python-can sends ID 0x18FF50E5 as a standard frame",
         lambda: _on_a_bus(_python_can_send(can.Message(arbitration_id=0x18FF50E5, is_extended_id=False, data=bytes(8), check=False)))),
        ("bus: lockstep ready times not finite, negative or running away", lambda: _on_a_bus(_lockstep_times, "--mode", "virtual")),
        ("bus: a client that never reads", lambda: _on_a_bus(_deaf)),
        ("run: the emulated bus process SIGKILLed 1 s in", lambda: _bus_killed(root)),
        ("law: raises at tick 50", lambda: _law("raise")),
        ("law: returns NaN at tick 50", lambda: _law("nan")),
        ("law: returns inf at tick 50", lambda: _law("inf")),
        ("law: returns 2 volts", lambda: _law("shape")),
        ("run: 1.5 MB of disk for a 2 s run", lambda: _full_disk(root, checked=True)),
        ("run: 1.5 MB of disk, the disk fills during the run (free-space check bypassed)", lambda: _full_disk(root, checked=False)),
        ("run: Ctrl-C 0.3 s after the launch", lambda: _signal(root, signal.SIGINT, 0.3)),
        ("run: Ctrl-C 1.0 s after the launch", lambda: _signal(root, signal.SIGINT, 1.0)),
        ("run: SIGTERM 0.3 s after the launch", lambda: _signal(root, signal.SIGTERM, 0.3)),
        ("run: SIGTERM 1.0 s after the launch", lambda: _signal(root, signal.SIGTERM, 1.0)),
        ("run: its own emulated bus on a channel another bus serves",
         lambda: _refused(root, ["run", "--bus", "emulated", "-c", "{bus}", "--duration", "1", "--out", "{root}/busy"], bus=True)),
        ("run: `--bitrate -5` / `--bitrate 0`", lambda: " / ".join(
            _refused(root, ["run", "--bus", "emulated", "--bitrate", b, "--duration", "1", "--out", "{root}/br"]) for b in ("-5", "0"))),
        ("run: a configuration with a UTF-8 byte-order mark",
         lambda: _refused(root, ["run", "--config", "{root}/bom.toml", "--duration", "1", "--out", "{root}/bom"],
                          {"bom.toml": 'BOM[controller]\nlaw = "pd"\n'})),
        ("sweep: a fault spec that does not parse",
         lambda: _refused(root, ["sweep", "{root}/f.toml", "--out", "{root}/sw", "--no-progress"],
                          {"f.toml": '[sweep]\nkind = "lockstep"\nfaults = ["drop:msg=Nope,p=0.1"]\n[axes]\n"timing.delay_s" = [0.0]\n'})),
        ("sweep: a grid of 10^9 points", lambda: _refused(root, ["sweep", "{root}/g.toml", "--out", "{root}/sw", "--no-progress"],
                                                          {"g.toml": '[axes]\n"predictor.omega_c" = { range = [0, 1, 1e-9] }\n'})),
        ("sweep: a range bound of nan", lambda: _refused(root, ["sweep", "{root}/n.toml", "--out", "{root}/sw", "--no-progress"],
                                                         {"n.toml": '[axes]\n"predictor.omega_c" = { range = [1, nan, 1] }\n'})),
        ("sweep: `--scheduler garbage://x`",
         lambda: _refused(root, ["sweep", "{root}/ok.toml", "--out", "{root}/sw", "--no-progress", "--scheduler", "garbage://x"],
                          {"ok.toml": '[axes]\n"timing.delay_s" = [0.0]\n'})),
        ("sweep: a bad law on an axis", lambda: _refused(root, ["sweep", "{root}/l.toml", "--out", "{root}/sw", "--no-progress"],
                                                         {"l.toml": '[axes]\n"controller.law" = [1]\n'})),
    ]
    print("| hostile input | what it ended as |")
    print("|---|---|")
    for what, case in cases:
        try:
            said = case()
        except Exception as exc:  # a case that breaks is a finding, printed as such
            said = f"BENCH CASE FAILED: {type(exc).__name__}: {exc}"
        print(f"| {what} | {said} |", flush=True)


def lost_anything(r: dict, out: Path) -> str:
    """Frames the nodes sent but the bus log lacks, and telemetry rows a killed node did not write."""
    logged = r["bus"]["frames"]
    notes = []
    for node in ("plant", "controller"):
        path = out / f"{node}.json"
        if path.exists():
            sent = json.loads(path.read_text())["rx"]["sent"]
            missing = sum(max(0, n - logged.get(name, 0)) for name, n in sent.items())
            if missing:
                notes.append(f"{missing} {node} frames missing from the log")
        else:  # killed: its last telemetry rows may not have reached the disk
            ticks, _ = read_rows(out / f"{node}.rows")
            answered = logged.get("Command" if node == "controller" else "Feedback1", 0)
            notes.append(f"{node} killed: {max(0, answered - len(ticks))} of its {answered} telemetry rows lost")
    return "; ".join(notes) or "nothing"


if __name__ == "__main__":
    main()
