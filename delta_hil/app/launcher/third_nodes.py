"""The launcher's own senders for the faults that need a third node on the run's bus: ``flood`` (frames of any
ID at a rate) and ``forge`` (Commands with a valid CRC and counter, from another sender)."""
from __future__ import annotations

import json
import random
import threading
import time
from pathlib import Path
from typing import Any, cast

import can

from delta_hil.bus.choose import BusError, open_bus
from delta_hil.bus.protocol import Codec, alive_counter
from delta_hil.errors import first_line
from delta_hil.runtime.faults import FaultSpec

from .recording import Tap

__all__ = ["ThirdNode", "Flood", "Forge"]


class ThirdNode(threading.Thread):
    """A third node of the launcher's for a fault (``flood``, ``forge``): its own bus, from the fault's simulated
    start time (followed through the plant's status frames) for its duration in wall seconds."""

    def __init__(self, spec: FaultSpec, bus_config: dict, tap: Tap, log_path: Path) -> None:
        super().__init__(name=spec.kind, daemon=True)
        self.spec, self.bus_config, self.tap, self.log_path = spec, bus_config, tap, log_path
        self._stop_event = threading.Event()
        self.sent = 0

    def run(self) -> None:
        # on the bus from the fault's start only: a node that reads nothing fills its receive queue, and the emulated
        # bus drops a client whose queue stays full for a second (a CI run's forger, before it had forged a frame)
        while not self._stop_event.is_set() and self.tap.sim_time < self.spec.at:
            time.sleep(0.01)
        error = ""
        try:
            if not self._stop_event.is_set():
                bus = open_bus(self.bus_config, **self.bus_options())
                try:
                    t0 = time.perf_counter()
                    while not self._stop_event.is_set() and time.perf_counter() - t0 < self.spec.duration:
                        self.act(bus, t0)
                finally:
                    bus.shutdown()
        except (BusError, can.CanError) as exc:  # the bus refused or dropped this node: said in its log, not raised
            error = first_line(exc)
        with open(self.log_path, "a") as fh:
            fh.write(json.dumps({"node": self.spec.kind, "fault": self.spec.text, "detail": self.detail()}
                                | ({"error": error} if error else {})) + "\n")

    def bus_options(self) -> dict[str, Any]:
        return {}

    def act(self, bus: can.BusABC, t0: float) -> None:
        raise NotImplementedError

    def detail(self) -> str:
        raise NotImplementedError

    def put(self, bus: can.BusABC, msg: can.Message) -> None:
        try:
            bus.send(msg)
            self.sent += 1
        except can.CanError:
            pass

    def stop(self) -> None:
        self._stop_event.set()
        if self.ident is not None:  # started
            self.join(timeout=5.0)


class Flood(ThirdNode):
    """Floods the bus with random frames (the ``flood`` fault).

    Half of them use the protocol's own IDs with random DLC and data, so they pass
    the nodes' receive filters and exercise their rejection paths (and, on the IDs a
    node sends itself, its ID conflict detection); the rest have random standard or
    extended IDs, which the filters keep away.
    """

    def __init__(self, spec: FaultSpec, bus_config: dict, tap: Tap, seed: int, log_path: Path, ids: list[int]) -> None:
        super().__init__(spec, bus_config, tap, log_path)
        self.ids = ids
        self.rng = random.Random(f"{seed}:flood")

    def act(self, bus: can.BusABC, t0: float) -> None:
        rng = self.rng
        ours = rng.random() < 0.5
        ext = not ours and rng.random() < 0.3
        dlc = rng.randrange(9)
        can_id = rng.choice(self.ids) if ours else rng.randrange(1 << (29 if ext else 11))
        msg = can.Message(arbitration_id=can_id, is_extended_id=ext,
                          is_remote_frame=rng.random() < 0.05, dlc=dlc, data=bytes(rng.randrange(256) for _ in range(dlc)))
        if msg.is_remote_frame:
            msg.data = bytearray()
        self.put(bus, msg)
        next_at = t0 + self.sent / self.spec.rate
        while (left := next_at - time.perf_counter()) > 0:  # paced by reading what the bus sends it (it keeps none)
            bus.recv(left)

    def detail(self) -> str:
        return f"{self.sent} random frames sent"


class Forge(ThirdNode):
    """A second sender of Command (the ``forge`` fault): for each genuine Command it hears, a well-formed one with
    a valid CRC, the alive counter one ahead and the same tick, at ``v`` volts on every joint: the ID collision a
    misconfigured second controller or an attacker makes. The plant must not apply them."""

    def __init__(self, spec: FaultSpec, bus_config: dict, tap: Tap, log_path: Path, codec: Codec) -> None:
        super().__init__(spec, bus_config, tap, log_path)
        self.codec = Codec(codec.db)
        self.command = codec.db.get_message_by_name("Command")
        self.command_codec = self.codec.codecs["Command"]

    def bus_options(self) -> dict[str, Any]:
        return {"can_filters": [{"can_id": self.command.frame_id, "can_mask": 0x7FF, "extended": False}]}

    def act(self, bus: can.BusABC, t0: float) -> None:
        frame = bus.recv(0.05)
        if frame is None or frame.arbitration_id != self.command.frame_id or len(frame.data) != self.command.length:
            return
        tick = cast(dict[str, Any], self.command_codec.decode(bytes(frame.data), decode_choices=True))["Tick"]
        v = self.spec.extra["v"]
        self.put(bus, self.codec.encode("Command", {"Tick": tick, "V1": v, "V2": v, "V3": v}, counter=(alive_counter(frame.data) + 1) % 16))

    def detail(self) -> str:
        return f"{self.sent} forged Command frames sent"
