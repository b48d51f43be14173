"""Built-in fault injection between a node and the bus: seeded, reproducible, recorded.

A fault is given as ``KIND[:key=value,...]`` (``delta-hil run --fault``, repeatable)::

    drop:msg=Command,p=0.1            drop a fraction p of a message's frames (p=1: all)
    delay:msg=Command,ms=2            delay them by a fixed time, or ms=0.5-3 (uniform random)
    duplicate:msg=Feedback1,p=0.05    send some twice
    reorder:msg=Command,p=0.05        swap a frame with the sender's next frame
    bitflip:msg=Command,p=0.01        flip one random bit of the payload; fix_crc=1 recomputes the E2E CRC
    freeze_counter:msg=Command        the E2E alive counter stops advancing (CRC still valid)
    stall:node=controller,ms=50       the node stops for a while (no frames in or out)
    kill:node=controller              SIGKILL of the node's process
    flood:rate=2000,for=1             random frames from a third node (the launcher), rate per second
    forge:v=5.3,at=1,for=2            a second sender of Command (the launcher): for each genuine Command one with
                                      a valid CRC, the counter one ahead and the same tick, at v volts (-10 .. 9.99)
    encoder:joint=2                   the rig's encoder of that joint (1-3) stops counting: its DAQ counter holds
                                      the value it had (a disconnected cable, a broken encoder); the arm still moves

On the emulated CAN wire only (``--bus emulated``; the bus process applies them)::

    biterror:p=0.01,msg=Command       bit errors on a fraction p of the transmissions (error frame, retransmission,
                                      counters move); burst=N: the next N; msg= and node= narrow it (default: all)
    disconnect:node=controller        the node's wire is cut: nobody hears or acknowledges it, it hears nothing
    busload:rate=2000,id=0x7F0        background frames per second from a node of their own (dlc=8 by default)

Every fault takes ``at=SECONDS`` (simulated time it starts, default 0) and
``for=SECONDS`` (how long it lasts, default: to the end). Frame faults act in
the sending node (the message's DBC sender), just before its frame reaches
the bus; each injected event goes to ``faults-<node>.jsonl`` in the run folder
(``faults-bus.jsonl`` for the wire's: when each started and ended, in the
simulated time the senders stamp their frames with).
The random choices come from ``--fault-seed`` and the fault's position, so a
run can be repeated exactly (in lockstep).
"""
from __future__ import annotations

import json
import random
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from delta_hil.bus.protocol import alive_counter, is_e2e, profile2_crc
from delta_hil.errors import InputError

__all__ = ["FaultSpec", "FaultSpecError", "parse_fault", "FaultInjector", "FRAME_KINDS", "NODE_KINDS", "SENSOR_KINDS", "WIRE_KINDS"]

FRAME_KINDS = ("drop", "delay", "duplicate", "reorder", "bitflip", "freeze_counter")
NODE_KINDS = ("stall", "kill")
SENSOR_KINDS = ("encoder",)  #: faults of the rig's sensors, applied by the plant node
WIRE_KINDS = ("biterror", "disconnect", "busload")
KINDS = FRAME_KINDS + NODE_KINDS + ("flood", "forge") + SENSOR_KINDS + WIRE_KINDS
_KEYS = {
    "drop": {"msg", "p"}, "delay": {"msg", "ms"}, "duplicate": {"msg", "p"}, "reorder": {"msg", "p"},
    "bitflip": {"msg", "p", "fix_crc"}, "freeze_counter": {"msg"}, "stall": {"node", "ms"}, "kill": {"node"},
    "flood": {"rate"}, "forge": {"v"}, "biterror": {"p", "burst", "msg", "node"}, "disconnect": {"node"}, "busload": {"rate", "id", "dlc"},
    "encoder": {"joint"},
}


class FaultSpecError(InputError):
    """A ``--fault`` text that cannot be used: one line naming the key and what is accepted."""


@dataclass(frozen=True)
class FaultSpec:
    """One parsed ``--fault``."""

    kind: str
    text: str
    msg: str | None = None
    node: str | None = None
    p: float = 1.0
    ms: tuple[float, float] = (0.0, 0.0)
    fix_crc: bool = False
    rate: float = 1000.0
    at: float = 0.0
    duration: float = float("inf")
    extra: dict[str, Any] = field(default_factory=dict)

    def active(self, t: float) -> bool:
        return self.at <= t < self.at + self.duration

    def as_dict(self) -> dict[str, Any]:
        return {"spec": self.text, "kind": self.kind, "msg": self.msg, "node": self.node, "at_s": self.at,
                "for_s": None if self.duration == float("inf") else self.duration}


def _number(key: str, value: str, text: str, lo: float = 0.0, hi: float = float("inf")) -> float:
    try:
        v = float(value)
    except ValueError:
        raise FaultSpecError(f"--fault {text!r}: {key} must be a number, got {value!r}") from None
    if not lo <= v <= hi:
        raise FaultSpecError(f"--fault {text!r}: {key} must be in [{lo:g}, {hi:g}], got {value}")
    return v


def parse_fault(text: str, messages: dict[str, str]) -> FaultSpec:
    """Parse one spec; ``messages`` maps message names to their sender node. ValueError names what is wrong."""
    kind, _, rest = text.partition(":")
    if kind not in KINDS:
        raise FaultSpecError(f"--fault {text!r}: unknown kind {kind!r}; accepted: {', '.join(KINDS)}")
    kv: dict[str, str] = {}
    for item in filter(None, rest.split(",")):
        key, eq, value = item.partition("=")
        if not eq:
            raise FaultSpecError(f"--fault {text!r}: expected key=value, got {item!r}")
        kv[key.strip()] = value.strip()
    allowed = _KEYS[kind] | {"at", "for"}
    for key in kv:
        if key not in allowed:
            raise FaultSpecError(f"--fault {text!r}: unknown key {key!r} for {kind}; accepted: {', '.join(sorted(allowed))}")
    args: dict[str, Any] = {"kind": kind, "text": text}
    if "msg" in _KEYS[kind] and (kind != "biterror" or "msg" in kv):
        name = kv.get("msg")
        if name not in messages:
            raise FaultSpecError(f"--fault {text!r}: msg must be one of {', '.join(messages)}, got {name!r}")
        args["msg"], args["node"] = name, messages[name].lower()
    if "node" in _KEYS[kind] and (kind != "biterror" or "node" in kv):
        node = kv.get("node", "controller")
        if node not in ("controller", "plant"):
            raise FaultSpecError(f"--fault {text!r}: node must be controller or plant, got {node!r}")
        args["node"] = node
    if "p" in kv:
        args["p"] = _number("p", kv["p"], text, 0.0, 1.0)
    if "ms" in kv:
        lo, _, hi = kv["ms"].partition("-")
        a = _number("ms", lo, text, 0.0, 1e5)
        args["ms"] = (a, _number("ms", hi, text, a, 1e5) if hi else a)
    elif kind in ("delay", "stall"):
        raise FaultSpecError(f"--fault {text!r}: {kind} needs ms=MILLISECONDS")
    if "fix_crc" in kv:
        if kv["fix_crc"] not in ("0", "1"):
            raise FaultSpecError(f"--fault {text!r}: fix_crc must be 0 or 1, got {kv['fix_crc']!r}")
        args["fix_crc"] = kv["fix_crc"] == "1"
    if "rate" in kv:
        args["rate"] = _number("rate", kv["rate"], text, 1.0, 1e5)
    if kind == "biterror":
        if ("p" in kv) == ("burst" in kv):
            raise FaultSpecError(f"--fault {text!r}: biterror needs exactly one of p=FRACTION or burst=N")
        if "burst" in kv:
            args["extra"], args["p"] = {"burst": int(_number("burst", kv["burst"], text, 1, 1e6))}, 0.0
    if kind == "forge":
        args["extra"] = {"v": _number("v", kv.get("v", "0"), text, -10.0, 9.998)}
    if kind == "busload":
        if "rate" not in kv:
            raise FaultSpecError(f"--fault {text!r}: busload needs rate=FRAMES_PER_SECOND")
        try:
            can_id = int(kv.get("id", "0x7F0"), 0)
        except ValueError:
            raise FaultSpecError(f"--fault {text!r}: id must be an 11-bit CAN ID such as 0x7F0, got {kv['id']!r}") from None
        if not 0 <= can_id <= 0x7FF:
            raise FaultSpecError(f"--fault {text!r}: id must be an 11-bit CAN ID (0..0x7FF), got {kv['id']!r}")
        args["extra"] = {"id": can_id, "dlc": int(_number("dlc", kv.get("dlc", "8"), text, 0, 8))}
    if kind == "encoder":
        if "joint" not in kv:
            raise FaultSpecError(f"--fault {text!r}: encoder needs joint=1, 2 or 3")
        joint = _number("joint", kv["joint"], text, 1, 3)
        if joint != int(joint):
            raise FaultSpecError(f"--fault {text!r}: joint must be 1, 2 or 3, got {kv['joint']!r}")
        args["node"], args["extra"] = "plant", {"joint": int(joint) - 1}
    if "at" in kv:
        args["at"] = _number("at", kv["at"], text, 0.0, 1e6)
    if "for" in kv:
        args["duration"] = _number("for", kv["for"], text, 0.0, 1e6)
    return FaultSpec(**args)


class FaultInjector:
    """Applies one node's frame faults on its way to the bus, and tells it when to stall or die."""

    def __init__(self, specs: list[FaultSpec], node: str, codec, seed: int, log_path: Path | None) -> None:
        self.node = node
        self.codec = codec
        self.frame_faults = [s for s in specs if s.kind in FRAME_KINDS and s.node == node]
        self.node_faults = [s for s in specs if s.kind in NODE_KINDS and s.node == node]
        self.sensor_faults = [s for s in specs if s.kind in SENSOR_KINDS and s.node == node]
        self.held_counts: dict[int, int] = {}  # encoder: the count each stopped counter holds
        self.rng = random.Random(f"{seed}:{node}")
        self.pending: list[tuple[float, int, can.Message]] = []  # (due wall time, order, frame)
        self.held: dict[str, can.Message] = {}  # reorder: frame waiting for the sender's next one
        self.frozen: dict[str, int] = {}
        self.done_node_faults: set[int] = set()
        self.events = 0
        self._log = open(log_path, "a", buffering=1) if log_path and self else None
        self._order = 0

    def __bool__(self) -> bool:
        return bool(self.frame_faults or self.node_faults or self.sensor_faults)

    def _record(self, t: float, spec: FaultSpec, detail: str) -> None:
        self.events += 1
        if self._log:
            self._log.write(json.dumps({"t_s": round(t, 6), "node": self.node, "fault": spec.text, "detail": detail}) + "\n")

    def outgoing(self, frame: can.Message, name: str, t: float, now: float) -> list[can.Message]:
        """What goes on the bus now instead of ``frame`` (sent at simulated time t, wall time now)."""
        out = [frame]
        for spec in self.frame_faults:
            if spec.msg != name or not spec.active(t):
                continue
            new: list[can.Message] = []
            for f in out:
                new += self._apply(spec, f, name, t, now)
            out = new
        held = self.held.pop(name, None) if out else None
        return out + ([held] if held is not None else [])

    def _apply(self, spec: FaultSpec, f: can.Message, name: str, t: float, now: float) -> list[can.Message]:
        k = spec.kind
        if k in ("drop", "duplicate", "reorder", "bitflip") and self.rng.random() >= spec.p:
            return [f]
        if k == "drop":
            self._record(t, spec, "dropped")
            return []
        if k == "duplicate":
            self._record(t, spec, "sent twice")
            return [f, f]
        if k == "reorder":
            if name in self.held:
                return [f]
            self.held[name] = f
            self._record(t, spec, "held back behind the next frame")
            return []
        if k == "delay":
            lo, hi = spec.ms
            d = lo if hi == lo else self.rng.uniform(lo, hi)
            self._order += 1
            self.pending.append((now + d * 1e-3, self._order, f))
            self._record(t, spec, f"delayed {d:.3f} ms")
            return []
        data = bytearray(f.data)
        msg = self.codec.db.get_message_by_name(name)
        e2e = is_e2e(msg)
        if k == "bitflip":
            bit = self.rng.randrange(8 * len(data))
            data[bit // 8] ^= 1 << (bit % 8)
            if spec.fix_crc and e2e:
                data[0] = profile2_crc(bytes(data), msg)
            self._record(t, spec, f"bit {bit} flipped{', CRC fixed' if spec.fix_crc else ''}")
        elif k == "freeze_counter" and e2e:
            c = self.frozen.setdefault(name, alive_counter(data))
            data[1] = (data[1] & 0xF0) | c
            data[0] = profile2_crc(bytes(data), msg)
            self._record(t, spec, f"alive counter frozen at {c}")
        return [can.Message(arbitration_id=f.arbitration_id, data=bytes(data), is_extended_id=f.is_extended_id, dlc=f.dlc)]

    def counts(self, counts: tuple[int, int, int], t: float) -> tuple[int, int, int]:
        """The rig's encoder counters at simulated time t as the DAQ reads them: a stopped one holds its value from
        when its fault started (and counts on from the true value when it ends)."""
        out = list(counts)
        for spec in self.sensor_faults:
            j = spec.extra["joint"]
            if spec.active(t):
                if j not in self.held_counts:
                    self.held_counts[j] = out[j]
                    self._record(t, spec, f"joint {j + 1}'s counter stopped at {out[j]}")
                out[j] = self.held_counts[j]
            elif self.held_counts.pop(j, None) is not None:
                self._record(t, spec, f"joint {j + 1}'s counter counts again: {out[j]}")
        return out[0], out[1], out[2]

    def due(self, now: float) -> list[can.Message]:
        """Delayed frames whose time has come, oldest first."""
        if not self.pending:
            return []
        self.pending.sort()
        ready = [p for p in self.pending if p[0] <= now]
        self.pending = self.pending[len(ready):]
        return [p[2] for p in ready]

    def next_due(self) -> float | None:
        return min(p[0] for p in self.pending) if self.pending else None

    def node_action(self, t: float) -> tuple[str, float] | None:
        """('stall', seconds) or ('kill', 0) when one of this node's faults starts at simulated time t."""
        for i, spec in enumerate(self.node_faults):
            if i not in self.done_node_faults and t >= spec.at:
                self.done_node_faults.add(i)
                self._record(t, spec, "stalled" if spec.kind == "stall" else "killed (SIGKILL)")
                return spec.kind, spec.ms[0] * 1e-3
        return None

    def close(self) -> None:
        if self._log:
            self._log.close()
