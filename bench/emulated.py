"""The emulated CAN bus: what it adds beyond the modelled wire time, and what the HIL does on it.

    python bench/emulated.py [--frames 2000] [--duration 15] [--rounds 5] [--lockstep-duration 6]
                             [--out runs/bench-emulated]

In order: the bus process's added latency per frame (a sender at 1 kHz, a
receiver; send() to recv() minus the frame's wire time, real time), beside
the same through a bare relay process (the floor of a process between
sender and receiver on this machine); the round
trip of a frame and its answer between two python-can clients over the
emulated bus (lockstep) and over the loopback bus, beside the floor of a bus
process: two processes exchanging the same packets over Unix sockets
directly and through a bare relay process that only forwards them; lockstep
HIL speed over the emulated bus beside the same run over the loopback bus,
in ``--rounds`` interleaved pairs (the target holds when the median of their
ratios does: single pairs on this host scatter by +-15 %);
real-time HIL runs over the emulated bus at 1 Mbit/s and 500 kbit/s (load,
misses, feedback-to-command latency beside the three frames' wire time).
Prints a Markdown table; a figure from this noisy 2-core VM means something
only beside the baseline of the same run.
"""
from __future__ import annotations

import argparse
import json
import os
import select
import socket
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np

from delta_hil.app.cli import main as delta_hil
from delta_hil.bus.emulated.server import TRANSMIT
from delta_hil.bus.emulated.wire import frame_bits


def added_latency(frames: int, kind: str = "emulated") -> dict:
    """p50/p99/max [us] of recv time minus send time minus wire time, one frame per millisecond, sender and receiver
    in this thread: over the emulated bus, or through a process that only forwards the packets, the floor of any bus
    process on this machine (its two wake-ups), the same frames' wire times subtracted: ``relay`` where the scheduler
    puts it (a forked process stays on its parent's CPU), ``relay-apart`` pinned to another CPU than this process."""
    pids, server, cpus = [], None, os.sched_getaffinity(0)
    if kind == "emulated":
        name = f"bench-{os.getpid()}"
        server = subprocess.Popen([sys.executable, "-m", "delta_hil.bus.emulated", "-c", name], stdout=subprocess.DEVNULL)
        a, b = _connect("emulated", name, "a"), _connect("emulated", name, "b")

        def exchange(data: bytes, end: float) -> float | None:
            a.send(can.Message(arbitration_id=0x110, is_extended_id=False, data=data))
            return time.time() if b.recv(1.0) is not None else None
    else:
        pids.append(_relay(*(pair := socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)),
                           *(other := socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET))))
        tx, rx = pair[0], other[1]
        packet = bytearray(TRANSMIT)
        if kind == "relay-apart":
            mine, theirs = sorted(cpus)[:2]
            os.sched_setaffinity(0, {mine})
            os.sched_setaffinity(pids[0], {theirs})

        # received no sooner than its end of frame, as the bus's clients hold a frame
        def exchange(data: bytes, end: float) -> float | None:
            packet[1:9] = data
            tx.send(packet)
            return max(time.time(), end) if select.select([rx], [], [], 1.0)[0] and rx.recv(4096) else None
    try:
        rng = np.random.default_rng(1)
        extra = []
        for _ in range(frames):
            data = bytes(rng.integers(0, 256, 8, dtype=np.uint8).tobytes())
            wire = frame_bits(0x110, dlc=8, data=data) * 1e-6
            t0 = time.time()
            if (got := exchange(data, t0 + wire)) is not None:
                extra.append(got - t0 - wire)
            time.sleep(max(0.0, t0 + 1e-3 - time.time()))
    finally:
        if server is not None:
            a.shutdown()
            b.shutdown()
            server.terminate()
            server.wait()
        else:
            tx.close(), rx.close()
        for pid in pids:
            os.waitpid(pid, 0)
        os.sched_setaffinity(0, cpus)
    x = np.array(extra) * 1e6
    return {"p50": float(np.percentile(x, 50)), "p99": float(np.percentile(x, 99)), "max": float(x.max()), "n": len(x)}


def _relay(a: socket.socket, x: socket.socket, y: socket.socket, b: socket.socket) -> int:
    """Fork a process that forwards x's packets to y and y's to x until either closes (or 2 s idle); the caller keeps
    a and b (x's and y's peers). Returns its pid."""
    if (pid := os.fork()) == 0:
        a.close(), b.close()
        while ready := select.select([x, y], [], [], 2.0)[0]:
            for s in ready:
                if not (packet := s.recv(4096)):
                    os._exit(0)
                (y if s is x else x).send(packet)
        os._exit(0)
    x.close(), y.close()
    return pid


def _connect(kind: str, name: str, node: str) -> can.BusABC:
    """A client of the emulated bus ``name`` (waiting for it to come up) or of a loopback group."""
    for _ in range(100):
        try:
            return (can.Bus(interface="emulated", channel=name, node=node) if kind == "emulated" else
                    can.Bus(interface="udp_loopback", channel="239.255.74.9:43119"))
        except can.CanInitializationError:
            time.sleep(0.05)
    raise SystemExit(f"no {kind} bus {name!r} came up")


def round_trip(kind: str, n: int) -> float:
    """Mean us for a frame from A to B and B's answer back to A, ``n`` times, over a python-can bus (``emulated``,
    its bus process in lockstep mode; ``loopback``) or over bare Unix sockets (``direct``; ``relay``: through a
    process that only forwards packets, the least a bus process can cost)."""
    name, server, pids = f"bench-rt-{os.getpid()}", None, []
    if kind == "emulated":
        server = subprocess.Popen([sys.executable, "-m", "delta_hil.bus.emulated", "-c", name, "--mode", "virtual"],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    if kind in ("direct", "relay"):
        a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        if kind == "relay":
            (a, x), (y, b) = (a, b), socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
            pids.append(_relay(a, x, y, b))
        if (pid := os.fork()) == 0:
            a.close()
            while select.select([b], [], [], 2.0)[0] and (packet := b.recv(4096)):
                b.send(packet)
            os._exit(0)
        pids.append(pid)
        b.close()
        packet = bytes(TRANSMIT)
        t0 = time.perf_counter()
        for _ in range(n):
            a.send(packet)
            select.select([a], [], [], 1.0)
            a.recv(4096)
        dt = time.perf_counter() - t0
        a.close()
    else:
        if (pid := os.fork()) == 0:
            echo = _connect(kind, name, "b")
            while (m := echo.recv(2.0)) is not None:
                if m.arbitration_id == 0x10:
                    echo.send(can.Message(arbitration_id=0x20, data=m.data, is_extended_id=False, timestamp=m.timestamp))
            os._exit(0)
        pids.append(pid)
        a = _connect(kind, name, "a")
        time.sleep(0.5)  # the echo is up
        t0 = time.perf_counter()
        for k in range(n):
            a.send(can.Message(arbitration_id=0x10, data=bytes(8), is_extended_id=False, timestamp=k * 1e-3))
            while (m := a.recv(1.0)) is not None and m.arbitration_id != 0x20:
                pass
        dt = time.perf_counter() - t0
        a.shutdown()
    for pid in pids:
        os.waitpid(pid, 0)
    if server is not None:
        server.terminate()
        server.wait()
    return dt / n * 1e6


def run(argv: list[str], out: Path) -> dict:
    delta_hil([*argv, "--out", str(out), "--no-plots", "--overwrite"])
    return json.loads((out / "report.json").read_text())


def _hops(report: dict) -> str:
    """A lockstep run's two hops per tick [us, p50 of each part, summed]: from the plant's feedback to the controller
    having read it, and from the controller's command to the plant having read it (the bus's passes are in them)."""
    c = report["timing"]["components_us"]
    return (f"{c['feedback_transport']['p50'] + c['controller_wake']['p50']:.0f} / "
            f"{c['command_transport']['p50'] + c['plant_pickup']['p50']:.0f} us")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--duration", type=float, default=15.0, help="simulated s of each real-time run")
    ap.add_argument("--round-trips", type=int, default=5000)
    ap.add_argument("--rounds", type=int, default=5, help="interleaved lockstep pairs, loopback then emulated")
    ap.add_argument("--lockstep-duration", type=float, default=6.0, help="simulated s of each lockstep run")
    ap.add_argument("--out", default="runs/bench-emulated")
    args = ap.parse_args()
    base, d = Path(args.out), str(args.duration)
    lat = added_latency(args.frames)
    floor = added_latency(args.frames, "relay")
    apart = added_latency(args.frames, "relay-apart") if len(os.sched_getaffinity(0)) > 1 else None
    rt = {kind: round_trip(kind, args.round_trips) for kind in ("emulated", "loopback", "relay", "direct")}
    lockstep = ["run", "--mode", "lockstep", "--duration", str(args.lockstep_duration)]
    pairs = [(run(lockstep, base / "lockstep-loopback"), run([*lockstep, "--bus", "emulated"], base / "lockstep-emulated"))
             for _ in range(args.rounds)]
    speed = np.array([[r["timing"]["realtime_factor"] for r in pair] for pair in pairs])  # rounds x (loopback, emulated)
    ratio = speed[:, 1] / speed[:, 0]
    loop, emu = pairs[int(np.argsort(ratio)[len(ratio) // 2])]  # the median round's runs, for their hops
    def figures(x: dict) -> str:
        return f"p50 {x['p50']:.0f} / p99 {x['p99']:.0f} / max {x['max']:.0f} us ({x['n']} frames)"

    rows = [("added latency per frame beyond its wire time (real time)", figures(lat), "p99 <= 100 us"),
            ("... the floor: the same frames through a bare relay process (its wake-ups), the same wire times "
             "subtracted; the relay on the bench's CPU", figures(floor), ""),
            *([("... the same relay pinned to the other CPU (a bus process between nodes on two CPUs)", figures(apart), "")]
              if apart else []),
            ("round trip, frame and answer: emulated (lockstep) / loopback bus",
             f"{rt['emulated']:.0f} / {rt['loopback']:.0f} us: the bus process adds {rt['emulated'] - rt['loopback']:.0f} us", ""),
            ("... the floor: Unix sockets through a bare relay / direct",
             f"{rt['relay']:.0f} / {rt['direct']:.0f} us: a process in between costs {rt['relay'] - rt['direct']:.0f} us", ""),
            (f"lockstep speed: emulated / loopback, median of {len(ratio)} interleaved pairs "
             f"({args.lockstep_duration:g} s runs)",
             f"{np.median(speed[:, 1]):.2f}x / {np.median(speed[:, 0]):.2f}x; ratio {np.median(ratio):.0%} "
             f"(pairs {', '.join(f'{r:.0%}' for r in ratio)})", ">= 80 % (the median)"),
            ("... a lockstep tick's two hops, p50: feedback sent to read by the controller / command sent to read by "
             "the plant, emulated vs loopback (the median pair)", f"{_hops(emu)} vs {_hops(loop)}", "")]
    three = sum(frame_bits(i, dlc=8, data=bytes(8)) for i in (0x110, 0x111, 0x100)) * 1e-6
    for bitrate in (1_000_000, 500_000):
        r = run(["run", "--duration", d, "--bus", "emulated", "--bitrate", str(bitrate)], base / f"realtime-{bitrate}")
        t, w = r["timing"], r["bus"].get("wire", {})
        rows.append((f"real time at {bitrate // 1000} kbit/s: status, load, missed",
                     f"{r['status']}, {w.get('load_pct')} %, {t['missed_commands']} of {t['ticks']} "
                     f"({100 * t['missed_commands'] / max(1, t['ticks']):.2f} %)", "1 Mbit/s: <= 0.5 % missed"))
        fc = t.get("feedback_to_command_us") or {}
        rows.append((f"real time at {bitrate // 1000} kbit/s: feedback to command",
                     f"p50 {fc.get('p50')} / p99 {fc.get('p99')} us (three frames on the wire: "
                     f"{three * 1e6 * 1e6 / bitrate:.0f} us)", ""))
    print("| figure | measured | target |")
    print("|---|---|---|")
    for row in rows:
        print("| " + " | ".join(row) + " |")


if __name__ == "__main__":
    main()
