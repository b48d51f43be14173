"""``delta-hil doctor``: is a SocketCAN interface set up for this protocol? Plain lines, each with its fix.

It reads the link the way ``ip -details -json link show dev CHANNEL`` prints it
(iproute2: ``linkinfo.info_kind``; for CAN ``info_data`` with ``state``,
``berr_counter``, ``restart_ms`` and ``bittiming.bitrate``; ``txqlen``,
``operstate``) and compares it with the DBC: the worst-case load at the link's
bitrate, the frames per millisecond the queue must hold through a stall, the
restart after bus-off, the error state and counters.
"""
from __future__ import annotations

import json
import shutil
import subprocess
from dataclasses import dataclass
from typing import Any

from cantools.database.can import Database

from delta_hil.bus.protocol import worst_case_bus_load
from delta_hil.errors import InputError

__all__ = ["Finding", "read_link", "can_links", "diagnose", "LinkError", "make_vcan"]

#: load above which the deadline's margin is gone (the bus-physics issue's target)
LOAD_LIMIT_PCT = 60.0
#: a queue that rides out this long a stall of the sending process [ms]
STALL_MS = 30.0


class LinkError(InputError):
    """The link cannot be read (no such interface, no ``ip``): one line."""


@dataclass(frozen=True)
class Finding:
    """One line of the diagnosis: ``ok``, ``warn`` or ``fail``, what was found, and what to do."""

    level: str
    what: str
    fix: str = ""


def make_vcan(name: str = "vcan0") -> str:
    """The three commands that make a virtual CAN interface ``name`` (docs/buses.md)."""
    return f"sudo modprobe vcan && sudo ip link add dev {name} type vcan && sudo ip link set up {name}"

#: the link kinds that are SocketCAN interfaces
CAN_KINDS = ("can", "vcan")


def _ip_links(*dev: str) -> list[dict[str, Any]]:
    """The links as ``ip -details -json link show [dev NAME]`` describes them."""
    ip = shutil.which("ip")
    if ip is None:
        raise LinkError("the `ip` command (iproute2) is not installed: it is what reads a SocketCAN link")
    out = subprocess.run([ip, "-details", "-json", "link", "show", *dev], capture_output=True, text=True)
    if out.returncode != 0:
        what = f"no network interface {dev[-1]!r} here" if dev else "`ip link` cannot list this machine's interfaces"
        how = f"; for a virtual one: {make_vcan(dev[-1])}" if dev and dev[-1].startswith("vcan") else \
            "; a CAN adapter's interface appears once its driver is loaded (`ip -details link show type can`)" if dev else ""
        raise LinkError(f"{what} ({out.stderr.strip() or 'ip link failed'}){how}")
    try:
        return [dict(link) for link in json.loads(out.stdout)]
    except (ValueError, TypeError):
        raise LinkError(f"`ip -json link` printed what this cannot read: {out.stdout[:80]!r}") from None


def read_link(channel: str) -> dict[str, Any]:
    """The link as ``ip -details -json link show dev CHANNEL`` describes it."""
    links = _ip_links("dev", channel)
    if not links:
        raise LinkError(f"`ip -json link show dev {channel}` printed no link")
    return links[0]


def can_links() -> list[dict[str, Any]]:
    """This machine's SocketCAN interfaces (CAN controllers and vcan), as :func:`read_link` describes each."""
    return [link for link in _ip_links() if (link.get("linkinfo") or {}).get("info_kind") in CAN_KINDS]


def _frames_per_ms(db: Database) -> float:
    return sum(1.0 / m.cycle_time for m in db.messages if m.cycle_time)


def diagnose(link: dict[str, Any], db: Database) -> list[Finding]:
    """What is right and wrong with ``link`` for the protocol in ``db``."""
    name = link.get("ifname", "?")
    info = link.get("linkinfo") or {}
    kind = info.get("info_kind")
    up = "UP" in (link.get("flags") or []) or link.get("operstate") in ("UP", "UNKNOWN")
    found: list[Finding] = []
    if kind not in CAN_KINDS:
        return [Finding("fail", f"{name} is a {kind or link.get('link_type', 'non-CAN')} link, not a CAN interface",
                        "give the CAN interface: `ip -details link show type can`")]
    if kind == "vcan":
        found.append(Finding("warn", f"{name} is a virtual CAN interface: no wire, so no bit timing, arbitration, "
                                     "ACK or error states (fine for tests, not the rig)"))
    if not up:
        found.append(Finding("fail", f"{name} is down",
                             f"sudo ip link set {name} up" + (" type can bitrate 1000000 restart-ms 100" if kind == "can" else "")))
    rate = _frames_per_ms(db)
    qlen = int(link.get("txqlen", 0))
    stall = qlen / rate if rate else float("inf")
    if qlen == 0 and kind == "vcan":
        found.append(Finding("ok", "txqueuelen 0: a vcan hands each frame on at once"))
    elif stall < STALL_MS:
        found.append(Finding("warn", f"txqueuelen {qlen}: at {rate:.1f} frames per ms a {stall:.0f} ms stall of a node "
                                     "fills it and send() fails with ENOBUFS",
                             f"sudo ip link set {name} txqueuelen {max(100, int(rate * STALL_MS + 0.5))}"))
    else:
        found.append(Finding("ok", f"txqueuelen {qlen}: holds {stall:.0f} ms of this protocol's frames"))
    if kind != "can":
        return found
    data = info.get("info_data") or {}
    bitrate = int((data.get("bittiming") or {}).get("bitrate", 0))
    if not bitrate:
        found.append(Finding("fail", f"{name} has no bit timing set", f"sudo ip link set {name} type can bitrate 1000000"))
    else:
        load, _ = worst_case_bus_load(db, bitrate)
        fix = f"sudo ip link set {name} down; sudo ip link set {name} up type can bitrate 1000000 restart-ms 100"
        if load > 100.0:
            found.append(Finding("fail", f"bitrate {bitrate} bit/s: the DBC's worst-case load is {load:.0f} %, more than "
                                         "the wire carries", fix))
        elif load > LOAD_LIMIT_PCT:
            found.append(Finding("warn", f"bitrate {bitrate} bit/s: the DBC's worst-case load is {load:.0f} % (above "
                                         f"{LOAD_LIMIT_PCT:g} %: frames wait for the bus, commands miss their deadline)", fix))
        else:
            found.append(Finding("ok", f"bitrate {bitrate} bit/s: the DBC's worst-case load is {load:.1f} %"))
    restart = data.get("restart_ms")
    if restart == 0:
        found.append(Finding("warn", "restart-ms 0: after bus-off the interface stays off until restarted by hand",
                             f"sudo ip link set {name} type can restart-ms 100"))
    elif restart is not None:
        found.append(Finding("ok", f"restart-ms {restart}: recovers from bus-off by itself"))
    state = str(data.get("state", "")).upper()
    berr = data.get("berr_counter") or {}
    counters = f" (error counters tx {berr.get('tx', '?')}, rx {berr.get('rx', '?')})" if berr else ""
    if state == "ERROR-ACTIVE":
        found.append(Finding("ok", f"state ERROR-ACTIVE{counters}"))
    elif state in ("ERROR-WARNING", "ERROR-PASSIVE"):
        found.append(Finding("warn", f"state {state}{counters}: frames are failing on the wire",
                             "check that another node is up at the same bitrate (a lone sender is never acknowledged) "
                             "and that the bus is terminated (120 ohm at both ends)"))
    elif state:
        found.append(Finding("fail", f"state {state}{counters}",
                             f"sudo ip link set {name} type can restart" if state == "BUS-OFF" else f"sudo ip link set {name} up"))
    return found
