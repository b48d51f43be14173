"""Lockstep HIL beside the machine's floor: the serial IPC round trip that any two-process lockstep stands on.

    python bench/lockstep.py [--rounds 3] [--duration 15] [--floor-ticks 20000] [--out runs/bench-lockstep]

In each of ``--rounds`` interleaved rounds (a figure from this noisy 2-core VM
means something only beside the baseline of the same minutes):

- **the floor**: two Python processes, one sending two 16-byte datagrams (the
  feedback pair) and the other answering with one (the command), over a Unix
  datagram socket pair, tick after tick; with both processes on one CPU and with
  one CPU each (a wake-up across CPUs costs tens of microseconds on a VM). The
  better placement is the floor every lockstep figure is a fraction of;
- a lockstep ``delta-hil run`` of ``--duration`` simulated seconds over
  ``--bus loopback`` and over the default emulated wire, each as the nodes place
  themselves (one CPU each) and with the whole run on one CPU: its realtime
  factor, its fraction of the floor, and each process's CPU per tick (the
  process's CPU time over a window of the tick loop, over the ticks the run's
  mean rate puts in that window);
- the loopback lockstep again with the two nodes alone, started as the launcher
  starts them but without it: no recorder, which receives every frame as a
  third member of the bus, and no supervision;

then, once, the frames' path without a bus: a frame encoded and decoded by
cantools and by the codec generated from its objects, and the passive checker
of ``delta-hil check --log`` reading the loopback run's BLF log and the same
frames as a candump log, per frame, beside python-can's bare ``LogReader`` pass
over the same file (the median of interleaved pairs). Prints a Markdown table (medians over the
rounds, every round's figure in brackets).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import time
import timeit
from pathlib import Path

import can
import numpy as np

from delta_hil.app.checker import CheckOptions, PassiveChecker
from delta_hil.bus.protocol import Codec, load_database

#: the launcher as a user starts it (``delta-hil``), in this interpreter
LAUNCH = "import sys; from delta_hil.app.entry import main; sys.argv[0] = 'delta-hil'; sys.exit(main())"
PACKET = 16  # bytes of each datagram: a CAN frame's ID, DLC and 8 data bytes, padded


def floor(ticks: int, one_cpu: bool) -> float:
    """Seconds a tick of the bare serial exchange takes: the parent sends two datagrams and waits for one answer."""
    cpus = sorted(os.sched_getaffinity(0))
    if not one_cpu and len(cpus) < 2:
        return float("nan")
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    pid = os.fork()
    if pid == 0:  # the answering side: reads the pair, answers; an empty datagram ends it
        a.close()
        os.sched_setaffinity(0, {cpus[0] if one_cpu else cpus[1]})
        answer = bytes(PACKET)
        while b.recv(64) and b.recv(64):
            b.send(answer)
        os._exit(0)
    b.close()
    try:
        os.sched_setaffinity(0, {cpus[0]})
        pair = bytes(PACKET)
        t0 = time.perf_counter()
        for _ in range(ticks):
            a.send(pair)
            a.send(pair)
            a.recv(64)
        dt = time.perf_counter() - t0
        a.send(b"")
    finally:
        a.close()
        os.waitpid(pid, 0)
        os.sched_setaffinity(0, set(cpus))
    return dt / ticks


def _descendants(root: int) -> dict[int, str]:
    """The processes below ``root`` (pid: what they run), found through /proc's parent links."""
    parent: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                parent[int(entry)] = int(Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
    found, frontier = {}, [root]
    while frontier:
        p = frontier.pop()
        for child, ppid in parent.items():
            if ppid == p and child not in found:
                found[child] = _role(child)
                frontier.append(child)
    return found


def _role(pid: int) -> str:
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return "?"
    text = b" ".join(argv).decode(errors="replace")
    for module, role in (("plant_emulator", "plant"), ("-m controller", "controller"), ("delta_hil.bus.emulated", "bus")):
        if module in text:
            return role
    return "other"


def _cpu_s(pid: int) -> float | None:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def lockstep(bus: str, duration: float, out: Path, one_cpu: bool = False, env: dict[str, str] | None = None) -> dict:
    """A lockstep run: its report's realtime factor and each process's CPU per tick [s] over its tick loop (sampled
    every 50 ms from the plant's first row on, 0.1 s after it to the sample before the first process ended).
    ``one_cpu``: the launcher and all it starts on the first CPU (the nodes then pin nothing: one CPU for two);
    ``env``: the launcher's environment (the nodes inherit it), this process's by default."""
    shutil.rmtree(out, ignore_errors=True)  # a new folder: its plant.rows appears with this run's first tick
    cmd = [sys.executable, "-c", LAUNCH, "run", "--mode", "lockstep", "--duration", str(duration), "--no-plots",
           "--out", str(out), *(["--bus", bus] if bus != "default" else [])]
    first = {min(os.sched_getaffinity(0))}
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL,
                            preexec_fn=(lambda: os.sched_setaffinity(0, first)) if one_cpu else None, env=env)
    rows = out / "plant.rows"
    samples: list[tuple[float, dict[int, float | None]]] = []
    try:
        deadline = time.monotonic() + 60
        while not (rows.is_file() and rows.stat().st_size) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.005)  # the plant streams its rows from the first tick
        procs = {proc.pid: "launcher", **_descendants(proc.pid)}
        start = time.monotonic()
        while proc.poll() is None:
            got = {p: _cpu_s(p) for p in procs}
            if any(v is None for v in got.values()):
                break
            samples.append((time.monotonic() - start, got))
            time.sleep(0.05)
        proc.wait(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    report = json.loads((out / "report.json").read_text())
    factor = float(report["timing"]["realtime_factor"])
    window = [s for s in samples[:-1] if s[0] >= 0.1]  # the last sample may already be the run's wind-down
    cpu: dict[str, float] = {}
    if len(window) >= 2:
        (t1, c1), (t2, c2) = window[0], window[-1]
        ticks = (t2 - t1) * factor / float(report["config"]["timing"]["sample_time_s"])
        for p, role in procs.items():
            if role != "other":
                cpu[role] = cpu.get(role, 0.0) + (c2[p] - c1[p]) / ticks  # type: ignore[operator]
    return {"status": report["status"], "factor": factor, "cpu": cpu}


def codec_figures(n: int = 20000) -> dict[str, tuple[float, float]]:
    """us a frame, cantools against the generated codec, for the per-tick messages: (encode, decode) pairs."""
    db = load_database()
    codecs = Codec(db).codecs
    out = {}
    for name, values in (("Command", {"CRC": 0, "Counter": 3, "Tick": 5, "V1": 0.1, "V2": -0.2, "V3": 0.3}),
                         ("Feedback1", {"CRC": 0, "Counter": 3, "Tick": 5, "Count1": 1234}),
                         ("Feedback2", {"CRC": 0, "Counter": 3, "Count2": 99, "Count3": 1 << 23})):
        m, fast = db.get_message_by_name(name), codecs[name]
        data = m.encode(values, strict=False)
        for who, c in (("cantools", m), ("generated", fast)):
            enc = timeit.timeit(lambda c=c, values=values: c.encode(values, strict=False), number=n) / n * 1e6
            dec = timeit.timeit(lambda c=c, data=data: c.decode(data, decode_choices=True), number=n) / n * 1e6
            out[f"{name} {who}"] = (enc, dec)
    return out


def checker_figures(log: Path, repeat: int = 9) -> tuple[int, float, float, list[float]]:
    """(frames, us a frame of the passive checker of ``delta-hil check --log`` reading ``log``, us a frame of
    python-can's bare LogReader pass over it, the ratio of each of ``repeat`` interleaved pairs), in this process;
    the times are the pair whose ratio is the median (a single pair's ratio swings with the host)."""
    db = load_database()
    pairs = []
    n = 0
    for _ in range(repeat):
        t = time.perf_counter()
        with can.LogReader(str(log)) as reader:
            n = sum(1 for _ in reader)
        read = time.perf_counter() - t
        t = time.perf_counter()
        with can.LogReader(str(log)) as reader:
            PassiveChecker(db, CheckOptions(timing=False)).feed_all(reader).report()
        pairs.append((time.perf_counter() - t, read))
    pairs.sort(key=lambda p: p[0] / p[1])
    check, read = pairs[len(pairs) // 2]
    return n, check / n * 1e6, read / n * 1e6, [c / r for c, r in pairs]


def nodes_alone(duration: float, out: Path) -> dict:
    """The same lockstep over the loopback bus without the launcher: the two nodes started as ``delta-hil run``
    starts them, with no recorder (no third receiver of every frame) and no supervision. Its realtime factor is the
    launcher's formula: ticks over the plant's wall time."""
    from delta_hil.bus.choose import choose_bus
    from delta_hil.model.params import Config, dump_config
    from delta_hil.runtime.spec import RunSpec

    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    bus, _ = choose_bus("loopback", fresh_loopback_port=True)
    (out / "run.json").write_text(RunSpec(mode="lockstep", duration_s=duration, bus=bus).to_json())  # normal scheduling, as run's
    (out / "config.toml").write_text(dump_config(Config()))
    env = {**os.environ, "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS", "1")}
    procs = [subprocess.Popen([sys.executable, "-P", "-m", module, "--spec", str(out / "run.json"), "--out", str(out),
                               "--config", str(out / "config.toml")], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              stdin=subprocess.DEVNULL, env=env) for module in ("controller", "plant_emulator")]
    try:
        for proc in procs:
            proc.wait(timeout=600)
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    plant = json.loads((out / "plant.json").read_text())
    return {"status": "completed" if all(p.returncode == 0 for p in procs) else "failed",
            "factor": plant["ticks"] * 1e-3 / plant["wall_s"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--duration", type=float, default=15.0, help="simulated s of each lockstep run")
    ap.add_argument("--floor-ticks", type=int, default=20000)
    ap.add_argument("--out", default="runs/bench-lockstep")
    args = ap.parse_args()
    base = Path(args.out)
    rounds = []
    for i in range(args.rounds):
        r = {"one CPU": floor(args.floor_ticks, True), "one CPU each": floor(args.floor_ticks, False)}
        for bus in ("loopback", "default"):
            r[bus] = lockstep(bus, args.duration, base / bus)
            r[f"{bus} on one CPU"] = lockstep(bus, args.duration, base / f"{bus}-one-cpu", one_cpu=True)
        r["nodes alone"] = nodes_alone(args.duration, base / "nodes-alone")
        rounds.append(r)
        print(f"round {i + 1}: floor {r['one CPU'] * 1e6:.1f} / {r['one CPU each'] * 1e6:.1f} us, lockstep "
              f"{r['loopback']['factor']:.2f}x / {r['default']['factor']:.2f}x", file=sys.stderr, flush=True)
    Ts = 1e-3

    def med(xs: list[float], fmt: str) -> str:
        return f"{fmt.format(float(np.median(xs)))} ({', '.join(fmt.format(x) for x in xs)})"

    rows = []
    floors = {p: [Ts / r[p] for r in rounds] for p in ("one CPU", "one CPU each")}
    best = [min(r["one CPU"], r["one CPU each"]) for r in rounds]  # the faster placement's tick [s]
    for p, xs in floors.items():
        rows.append((f"floor: bare serial exchange, {p}", med([r[p] * 1e6 for r in rounds], "{:.1f}") + " us a tick; "
                     + med(xs, "{:.0f}x") + " real time", ""))
    for bus, target in (("loopback", 0.33), ("default", 0.25), ("loopback on one CPU", 0), ("default on one CPU", 0)):
        factors = [r[bus]["factor"] for r in rounds]
        share = [f * b / Ts for f, b in zip(factors, best)]  # realtime factor over the floor's
        name, _, where = bus.partition(" on ")
        label = ("--bus loopback" if name == "loopback" else "the default bus (emulated wire)") + (f", all on {where}" if where else "")
        rows.append((f"lockstep, {label}, {args.duration:g} s", med(factors, "{:.2f}x") + "; " + med(share, "{:.1%}")
                     + " of the floor", f">= {target:.0%} of the floor" if target else ""))
        roles = sorted({role for r in rounds for role in r[bus]["cpu"]})
        rows.append((f"... CPU per tick of each process ({label})",
                     "; ".join(f"{role} " + med([r[bus]["cpu"].get(role, float('nan')) * 1e6 for r in rounds], "{:.0f}") + " us"
                               for role in roles), ""))
        if any(r[bus]["status"] != "completed" for r in rounds):
            rows.append((f"... status ({label})", ", ".join(r[bus]["status"] for r in rounds), "completed"))
    alone = [r["nodes alone"]["factor"] for r in rounds]
    rows.append((f"lockstep, --bus loopback, the nodes alone (no launcher: no recorder), {args.duration:g} s",
                 med(alone, "{:.2f}x") + "; with the recorder " + med([r["loopback"]["factor"] / a for r, a in zip(rounds, alone)],
                                                                     "{:.0%}") + " of that", ""))
    for name, (enc, dec) in codec_figures().items():
        rows.append((f"frame codec: {name}, encode / decode", f"{enc:.2f} / {dec:.2f} us", ""))
    blf = base / "loopback" / "bus.blf"
    candump = blf.with_name("bus-candump.log")
    with can.LogReader(str(blf)) as reader, can.Logger(str(candump)) as logger:
        for frame in reader:
            logger(frame)
    for log, what in ((blf, "BLF"), (candump, "candump log")):
        n, check, read, ratios = checker_figures(log)
        rows.append((f"`check --log`'s checker on the loopback run's {what} ({n} frames) / python-can's bare LogReader, per frame "
                     f"(the median of {len(ratios)} interleaved pairs)",
                     f"{check:.2f} / {read:.2f} us: {check / read:.2f}x ({min(ratios):.2f}-{max(ratios):.2f}x)", "<= 1.5x"))
    print("| figure | measured | target |")
    print("|---|---|---|")
    for row in rows:
        print("| " + " | ".join(row) + " |")


if __name__ == "__main__":
    main()
