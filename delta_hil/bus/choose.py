"""Opening a CAN bus from python-can configuration, and the ``--bus auto`` choice.

The bus options are python-can's own (``can.cli.add_bus_arguments``:
``--interface``, ``--channel``, ``--bitrate``, ``--fd``, ``--timing``,
``--bus-kwargs``), and python-can's configuration (``CAN_INTERFACE`` /
``CAN_CHANNEL`` / ``CAN_BITRATE`` environment variables, ``~/can.conf``, ...)
applies as in its tools. Without any of those, ``--bus auto`` (the default)
takes SocketCAN ``vcan0`` when it exists and is up, else the loopback-only
``udp_loopback`` bus; ``--bus loopback`` forces the latter and ``--bus
emulated`` asks for an emulated CAN wire of its own for the run
(:mod:`delta_hil.bus.emulated.client`, at ``--bitrate``, default 1 Mbit/s).
"""
from __future__ import annotations

import argparse
import heapq
import math
import os
import random
from pathlib import Path
from typing import Any

import can
import can.cli
import can.util

from delta_hil.bus.loopback import DEFAULT_GROUP
from delta_hil.errors import InputError, first_line

__all__ = ["BusError", "InTimeOrder", "add_bus_options", "resolve_bus", "choose_bus", "open_bus", "tap_options", "vcan_is_up",
           "delivered_by_copy"]

BITRATE = 1_000_000
#: the largest nominal bitrate (classic CAN, ISO 11898-1) and CAN FD data bitrate accepted [bit/s]
MAX_BITRATE = {"bitrate": 1_000_000, "data_bitrate": 16_000_000}


class BusError(InputError):
    """The requested bus cannot be opened: one line naming interface and channel."""


def add_bus_options(ap: argparse.ArgumentParser) -> None:
    """python-can's bus options plus ``--bus {auto,loopback,emulated}``."""
    can.cli.add_bus_arguments(ap)
    ap.add_argument("--bus", choices=["auto", "loopback", "emulated"], default="auto",
                    help="without --interface or python-can configuration: auto = vcan0 if up, else (delta-hil run) "
                         "an emulated bus started for the run or (a node alone, check, monitor) the loopback bus; "
                         "emulated = a CAN wire with bit timing, arbitration and error confinement, started for the run")


def vcan_is_up(name: str = "vcan0") -> bool:
    """True when the network interface exists and is administratively up."""
    try:
        return bool(int(Path(f"/sys/class/net/{name}/flags").read_text(), 16) & 0x1)
    except (OSError, ValueError):
        return False


def delivered_by_copy(bus_config: dict[str, Any], sysfs: Path = Path("/sys/class/net")) -> bool:
    """True when the bus hands a frame to every receiver by a copy into its socket buffer, however many are sent back
    to back: ``udp_loopback`` and a SocketCAN interface with no device behind it (vcan). A CAN controller (a
    SocketCAN interface with a device, PCAN, Kvaser, ...) receives into a hardware FIFO of a few frames, which a
    burst overruns where the bus does not pace it (an SJA1000 holds 64 bytes: four 8-byte frames)."""
    interface = bus_config.get("interface")
    if interface == "udp_loopback":
        return True
    if interface == "socketcan":
        folder = sysfs / str(bus_config.get("channel"))
        return folder.is_dir() and not (folder / "device").exists()
    return False


def _python_can_config() -> dict[str, Any] | None:
    """Interface and channel from python-can's environment variables or config files, if any."""
    try:
        cfg = can.util.load_config()
    except Exception:  # python-can raises when no interface is configured anywhere
        return None
    return {k: v for k, v in cfg.items() if k in ("interface", "channel", "bitrate", "fd", "data_bitrate")}


def resolve_bus(args: argparse.Namespace, fresh_loopback_port: bool = False,
                from_spec: dict[str, Any] | None = None, own_wire: bool = False) -> tuple[dict[str, Any], str]:
    """:func:`choose_bus` from a command line of :func:`add_bus_options` (``--bus``, python-can's own options and
    ``--bus-kwargs``)."""
    given = {k: getattr(args, k) for k in ("interface", "channel", "bitrate", "fd", "data_bitrate", "timing") if k in args}
    given.update(getattr(args, "bus_kwargs", {}) or {})
    return choose_bus(getattr(args, "bus", "auto"), given, fresh_loopback_port, from_spec, own_wire)


def choose_bus(bus: str = "auto", given: dict[str, Any] | None = None, fresh_loopback_port: bool = False,
               from_spec: dict[str, Any] | None = None, own_wire: bool = False) -> tuple[dict[str, Any], str]:
    """(python-can bus configuration, how it was chosen) from what was ``given`` (python-can's arguments:
    interface, channel, bitrate, ...), a run specification's ``bus`` (what the launcher chose for both nodes) and
    python-can's configuration, in that order; ``bus`` (``auto``, ``loopback``, ``emulated``) decides when none
    names an interface. ``fresh_loopback_port``: a loopback bus of its own (a random port), not the default one.
    ``own_wire``: the caller starts an emulated bus for ``emulated`` (``delta-hil run``), so ``auto`` without a
    ``vcan0`` chooses that, not the loopback bus (a node alone, the checker and the monitor start no bus)."""
    explicit = dict(given or {})
    for key in ("bitrate", "data_bitrate"):
        value = explicit.get(key)
        if isinstance(value, str) and value.strip().isdigit():  # from --bus-kwargs or a config file
            value = explicit[key] = int(value)
        if value is not None and not (type(value) is int and 0 < value <= MAX_BITRATE[key]):
            raise BusError(f"--{key.replace('_', '-')} {value}: accepted 1..{MAX_BITRATE[key]} bit/s "
                           f"({'classic CAN runs at most at 1 Mbit/s' if key == 'bitrate' else 'CAN FD data phase'})")
    if "interface" in explicit:
        return explicit, "as given on the command line"
    if from_spec:
        return {**from_spec, **explicit}, "from the run specification"
    if bus == "auto" and "channel" not in explicit:
        if os.environ.get("CAN_INTERFACE") or _has_config_file():
            cfg = _python_can_config()
            if cfg:
                return {**cfg, **explicit}, "from python-can's configuration"
        if vcan_is_up("vcan0"):
            return {"interface": "socketcan", "channel": "vcan0", **explicit}, "auto: SocketCAN vcan0 is up"
    if bus == "emulated" or (bus == "auto" and own_wire and "channel" not in explicit):
        # a name that ends in a letter: python-can's log writers read a channel's trailing digits as its number
        # (channel2int: "can1" is channel 1, BLF keeps it in 16 bits)
        channel = explicit.pop("channel", None) or f"run-{os.getpid()}-{random.randint(0, 99999)}-wire"
        why = "forced by --bus emulated" if bus == "emulated" else "auto: no vcan0"
        return {"interface": "emulated", "channel": channel, "bitrate": explicit.pop("bitrate", None) or BITRATE,
                **explicit}, f"{why}: an emulated CAN wire for this run"
    channel = explicit.pop("channel", None)
    if channel is None:
        port = random.randint(40000, 59999) if fresh_loopback_port else 43114
        channel = f"{DEFAULT_GROUP}:{port}"
    why = "forced by --bus loopback" if bus == "loopback" else "auto: no vcan0, loopback-only bus"
    return {"interface": "udp_loopback", "channel": channel, **explicit}, why


def _has_config_file() -> bool:
    return any(Path(p).expanduser().exists() for p in can.util.CONFIG_FILES if p)


def tap_options(interface: Any, name: str) -> dict[str, Any]:
    """Bus options for a process that must see every frame but reads them in batches (the run's recorder, the
    checker): on ``udp_loopback`` room in the socket to catch up after a stall (8 MiB, capped by
    ``net.core.rmem_max``; the default 208 KiB holds about 0.1 s of the run's traffic), on the emulated wire a
    node of its own named ``name`` that acknowledges frames, as a logging adapter does unless set to listen only,
    and takes them in batches of up to 5 ms (fewer wake-ups of the bus process on the nodes' critical path)."""
    options: dict[str, dict[str, Any]] = {"udp_loopback": {"receive_buffer_bytes": 8 << 20}, "emulated": {"node": name, "rx_batch_ms": 5}}
    return options.get(str(interface), {})


def open_bus(config: dict[str, Any], can_filters: list[dict[str, int]] | None = None, **extra: Any) -> can.BusABC:
    """Open the bus (``extra``: interface-specific options such as the emulated bus's ``node``); BusError with one
    line on failure."""
    kw = {k: v for k, v in {**config, **extra}.items() if v is not None}
    try:
        return can.Bus(**kw, can_filters=can_filters)
    except Exception as exc:
        msg = first_line(exc)
        raise BusError(f"cannot open CAN bus interface={config.get('interface')!r} channel={config.get('channel')!r}: {msg}") from None


#: how far a frame may reach a listener (the run's recorder, ``check --listen``) behind a later one [s]. On the
#: loopback bus each sender's datagrams are queued on the CPU that sent them, and a CPU the hypervisor stalls delivers
#: its queue late: a CI run's log held a Command 1.9 ms after the next Feedback1, though the Command's kernel receive
#: timestamp was the earlier one
REORDER_S = 0.05
#: a frame this much older than the newest one is a clock that stepped back, not a late delivery [s]
CLOCK_STEP_S = 1.0


class InTimeOrder(can.Listener):
    """Passes frames to ``listener`` in the order of their receive timestamps (arrival order among equal ones): each
    is held until a frame ``window_s`` newer (REORDER_S unless given, below CLOCK_STEP_S) has arrived, or :meth:`flush`
    or the end. Across a clock that stepped back, arrival order."""

    def __init__(self, listener: can.Listener, window_s: float = REORDER_S) -> None:
        self.listener = listener
        self.window_s = window_s
        self._held: list[tuple[float, int, can.Message]] = []  # a heap by (timestamp, arrival)
        self._arrivals = 0
        self._newest = -math.inf

    def on_message_received(self, msg: can.Message) -> None:
        if msg.timestamp < self._newest - CLOCK_STEP_S:
            self._release(math.inf)
            self._newest = -math.inf
        heapq.heappush(self._held, (msg.timestamp, self._arrivals, msg))
        self._arrivals += 1
        self._newest = max(self._newest, msg.timestamp)
        self._release(self._newest - self.window_s)

    def _release(self, until: float) -> None:
        while self._held and self._held[0][0] <= until:
            self.listener.on_message_received(heapq.heappop(self._held)[2])

    def flush(self) -> None:
        """Pass on every frame held (the bus has been silent: nothing is on its way)."""
        self._release(math.inf)

    def stop(self) -> None:
        self.flush()
        self.listener.stop()
