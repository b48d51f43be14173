"""A controller for the delta-hil rig written from docs/protocol.md and the DBC alone.

It uses python-can, cantools and the DBC file, nothing of delta-hil, as a lab's
own controller (or one on another platform) would. It holds each joint where it
starts with a PID on the encoder counts (the arms sag about 11 deg in the first
0.3 s while the integral takes up their weight, then come back), and it follows
the protocol's rules:
it announces itself and repeats its enable until the first feedback, answers
every feedback pair with one Command, sends its status every 10 ticks, faults
(0 V) on an implausible counter step or when the feedback stops, and ends when
the plant says the run is over.

    python examples/minimal_controller.py -i udp_loopback -c 239.255.74.1:43114 --dbc dbc/delta_hil.dbc

Exit status 0 when the plant finished the run, 1 otherwise.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import can
import cantools
from cantools.autosar.end_to_end import check_profile2_crc, compute_profile2_crc

TS = 0.001  # the sample time [s] (docs/protocol.md: ticks are 1 ms samples)
COUNTS_PER_RAD = 8000 / (2 * math.pi)  # the rig's encoders: 8000 counts per revolution of the link
WRAP = 1 << 24  # the counters are 24 bits
KP, KI, KD = 23.0, 115.0, 1.6  # V/rad, V/(rad s), V s/rad: about 20 rad/s with the rig's 17.5 rad/s^2 per volt
V_MAX = 9.0  # stay inside the rails [V]
MAX_STEP = 64  # counts in one sample: faster than 50 rad/s is not a real arm (a broken encoder, a bad frame)
FEEDBACK_TIMEOUT_S = 2.0  # no feedback this long once running: fault


class Protocol:
    """The DBC's messages by name, with their E2E profile 2: CRC in byte 0, alive counter in byte 1, data ID =
    the message's E2EDataID attribute + the counter."""

    def __init__(self, dbc: str) -> None:
        self.db = cantools.database.load_file(dbc)
        self.by_id = {m.frame_id: m for m in self.db.messages}
        self.counter: dict[str, int] = {}

    def data_id(self, msg: cantools.database.Message, counter: int) -> int:
        return (int(msg.dbc.attributes["E2EDataID"].value) + counter) & 0xFF

    def encode(self, name: str, signals: dict) -> can.Message:
        msg = self.db.get_message_by_name(name)
        c = (self.counter.get(name, -1) + 1) % 16
        self.counter[name] = c
        data = bytearray(msg.encode({"CRC": 0, "Counter": c, **signals}))
        data[0] = compute_profile2_crc(bytes(data), self.data_id(msg, c))
        return can.Message(arbitration_id=msg.frame_id, is_extended_id=False, data=bytes(data))

    def decode(self, frame: can.Message) -> tuple[str, dict] | None:
        """(name, signals) of a valid frame of the DBC; None for anything else (foreign, bad length, bad CRC)."""
        msg = self.by_id.get(frame.arbitration_id)
        data = bytes(frame.data)
        if msg is None or frame.is_extended_id or frame.is_error_frame or frame.is_remote_frame or len(data) != msg.length:
            return None
        if not check_profile2_crc(data, self.data_id(msg, data[1] & 0x0F)):
            return None
        return msg.name, msg.decode(data, decode_choices=False)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-i", "--interface", default="socketcan")
    ap.add_argument("-c", "--channel", default="can0")
    ap.add_argument("-b", "--bitrate", type=int)
    ap.add_argument("--dbc", default=str(Path(__file__).resolve().parent.parent / "dbc" / "delta_hil.dbc"))
    ap.add_argument("--start-timeout", type=float, default=30.0, help="seconds to wait for the plant's first feedback")
    args = ap.parse_args()
    proto = Protocol(args.dbc)
    mode_value = {str(name): value for value, name in proto.db.get_message_by_name("ControllerStatus")
                  .get_signal_by_name("Mode").choices.items()}
    plant_modes = proto.db.get_message_by_name("PlantStatus").get_signal_by_name("Mode").choices
    law_custom = next(v for v, n in proto.db.get_message_by_name("ControllerStatus").get_signal_by_name("Law").choices.items()
                      if str(n) == "custom")
    fault_codes = {str(n): v for v, n in proto.db.get_message_by_name("ControllerStatus").get_signal_by_name("FaultCode")
                   .choices.items()}
    requests = {str(n): v for v, n in proto.db.get_message_by_name("PlantControl").get_signal_by_name("Request").choices.items()}
    options = {"bitrate": args.bitrate} if args.bitrate else {}
    bus = can.Bus(interface=args.interface, channel=args.channel, **options)
    state = {"mode": "ready", "fault": "none", "rejected": 0, "last_tick": 0}

    def status() -> None:
        bus.send(proto.encode("ControllerStatus", {"Mode": mode_value[state["mode"]], "Law": law_custom,
                                                   "FaultCode": fault_codes[state["fault"]],
                                                   "RxErrors": min(65535, state["rejected"]),
                                                   "LastTick": state["last_tick"] % 65536}))

    try:
        # the start: ready every 10 ms, enable with every tenth, until the first feedback (the plant drops
        # what queued before it was up, so both repeat)
        first, n, end = None, 0, time.monotonic() + args.start_timeout
        while first is None and time.monotonic() < end:
            status()
            if n % 10 == 0:
                bus.send(proto.encode("PlantControl", {"Request": requests["enable"]}))
            n += 1
            until = time.monotonic() + 0.01
            while first is None and (left := until - time.monotonic()) > 0:
                frame = bus.recv(left)
                got = proto.decode(frame) if frame is not None else None
                if got and got[0] == "Feedback1":
                    first = (got[1], frame)
        if first is None:
            state["mode"], state["fault"] = "fault", "feedback_missing"
            status()
            print(f"no feedback from the plant within {args.start_timeout:g} s", file=sys.stderr)
            return 1
        state["mode"] = "running"
        return run(bus, proto, state, status, first[0], plant_modes)
    finally:
        bus.shutdown()


def run(bus: can.BusABC, proto: Protocol, state: dict, status, fb1: dict, plant_modes) -> int:
    """Each feedback pair (Feedback1 and the Feedback2 with its alive counter) answered by one Command."""
    start: list[int] | None = None  # the counts held (where each joint started)
    last: list[int] | None = None
    integral, previous = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
    pending: dict | None = fb1
    lsb = float(proto.db.get_message_by_name("Command").get_signal_by_name("V1").scale)
    last_feedback = time.monotonic()

    def fault(code: str) -> None:
        if state["mode"] != "fault":
            state["mode"], state["fault"] = "fault", code
            status()  # at once on a change of mode

    while True:
        frame = bus.recv(0.1)
        if frame is None:
            if time.monotonic() - last_feedback > FEEDBACK_TIMEOUT_S:
                fault("feedback_missing")
            if state["mode"] == "fault":
                status()  # on its cycle, also while feedback is missing
            continue
        got = proto.decode(frame)
        if got is None:
            state["rejected"] += 1
            continue
        name, v = got
        if name == "PlantStatus" and str(plant_modes[v["Mode"]]) in ("finished", "fault", "aborted"):
            done = str(plant_modes[v["Mode"]]) == "finished" and state["mode"] == "running"
            state["mode"] = "finished" if done else "fault" if state["mode"] == "fault" else "aborted"
            for _ in range(3):
                status()
                time.sleep(0.01)
            if not done:
                print(f"the plant ended {plant_modes[v['Mode']]} at t = {float(v['SimTime']):.3f} s; this controller "
                      f"was {state['mode']} ({state['fault']})", file=sys.stderr)
            return 0 if done else 1
        if name == "Feedback1":
            pending = v
            continue
        if name != "Feedback2" or pending is None or v["Counter"] != pending["Counter"]:
            continue
        k = int(pending["Tick"])
        counts = [int(pending["Count1"]), int(v["Count2"]), int(v["Count3"])]
        pending, last_feedback = None, time.monotonic()
        if last is not None and any(abs(_delta(c, p)) > MAX_STEP for c, p in zip(counts, last)):
            fault("measurement_invalid")
        last, start = counts, start or counts
        volts = [0.0, 0.0, 0.0]
        if state["mode"] == "running":
            for j in range(3):
                error = -_delta(counts[j], start[j]) / COUNTS_PER_RAD  # where it started minus where it is [rad]
                integral[j] += error * TS
                rate = (error - previous[j]) / TS if k else 0.0
                previous[j] = error
                volts[j] = max(-V_MAX, min(V_MAX, KP * error + KI * integral[j] + KD * rate))
        bus.send(proto.encode("Command", {"Tick": k % 1024, "V1": round(volts[0] / lsb) * lsb,
                                          "V2": round(volts[1] / lsb) * lsb, "V3": round(volts[2] / lsb) * lsb}))
        state["last_tick"] = k
        if k % 10 == 9:
            status()


def _delta(count: int, before: int) -> int:
    """count - before across the 24-bit wrap."""
    return (count - before + WRAP // 2) % WRAP - WRAP // 2


if __name__ == "__main__":
    raise SystemExit(main())
