"""A CAN frame as the nodes' per-tick path reads and writes it, without python-can's :class:`can.Message`.

The project's own interfaces (``udp_loopback`` and ``emulated``) offer, beside
python-can's ``recv()`` and ``send()``, ``recv_frame(timeout)`` and
``send_frame(arbitration_id, flags, dlc, data, timestamp, timeout)``: the same
frames, filters and errors, without building a Message for each frame (its
constructor, its checks and ``BusABC.recv``'s filter loop cost more than the
system call under it). A :class:`Frame` has the attributes of a Message that a
receiver reads (``arbitration_id``, ``data``, ``dlc``, ``timestamp`` and the
``is_*`` flags) as tuple fields, so code that takes a received frame takes
either.
:func:`recv_of` and :func:`send_of` pick the fast way where a bus has it and
python-can's everywhere else.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

import can

__all__ = ["Frame", "EXT", "RTR", "ERR", "FD", "flags_of", "to_message", "FilterMatch", "FrameSender", "Received", "recv_of",
           "send_of"]

#: a frame's flags as ``send_frame`` takes them (the first three are the emulated bus's record flags,
#: :mod:`delta_hil.bus.emulated.server`)
EXT, RTR, ERR, FD = 1, 2, 4, 8  # extended ID, remote frame, error frame, CAN FD


#: ``send(arbitration_id, flags, dlc, data, timestamp, timeout)``: one frame onto a bus (python-can's errors)
FrameSender = Callable[[int, int, int, bytes, float, "float | None"], None]


class Frame(NamedTuple):
    """One received frame: its ID (without flag bits), DLC, payload, receive time [s] and a Message's flags."""

    arbitration_id: int
    dlc: int
    data: bytes
    timestamp: float
    is_extended_id: bool = False
    is_remote_frame: bool = False
    is_error_frame: bool = False
    is_fd: bool = False
    is_rx: bool = True  # False: an own frame, sent (an interface that echoes them)

    @classmethod
    def of(cls, msg: can.Message) -> Frame:
        """The frame of a python-can Message."""
        return cls(msg.arbitration_id, msg.dlc, bytes(msg.data), msg.timestamp, msg.is_extended_id, msg.is_remote_frame,
                   msg.is_error_frame, msg.is_fd, msg.is_rx)


#: a received frame: either kind has the attributes a receiver reads
Received = Frame | can.Message


def flags_of(msg: can.Message | Frame) -> int:
    """The :data:`EXT` ... flags of a python-can Message or a Frame (what ``send_frame`` takes)."""
    return ((EXT if msg.is_extended_id else 0) | (RTR if msg.is_remote_frame else 0) | (ERR if msg.is_error_frame else 0)
            | (FD if msg.is_fd else 0))


def to_message(frame: Frame, channel: Any = None) -> can.Message:
    """The python-can Message of a frame (for python-can's listeners and writers)."""
    return can.Message(timestamp=frame.timestamp, arbitration_id=frame.arbitration_id, is_extended_id=frame.is_extended_id,
                       is_remote_frame=frame.is_remote_frame, is_error_frame=frame.is_error_frame, is_fd=frame.is_fd,
                       dlc=frame.dlc, data=frame.data, channel=channel, is_rx=frame.is_rx, check=False)


class FilterMatch:
    """python-can's receive filters (``BusABC.set_filters``: ``can_id``, ``can_mask``, optional ``extended``) as one
    test per frame: a filter that names one standard or one extended ID by its full mask is a set lookup, any other
    is tested as python-can's ``BusABC._matches_filters`` tests it."""

    __slots__ = ("all", "std", "ext", "masked")

    def __init__(self, filters: Sequence[Mapping[str, Any]] | None) -> None:
        self.all = not filters  # None or []: python-can passes everything (BusABC.set_filters)
        self.std: set[int] = set()
        self.ext: set[int] = set()
        self.masked: list[tuple[bool | None, int, int]] = []
        for f in filters or ():
            ext, can_id, mask = f.get("extended"), int(f["can_id"]), int(f["can_mask"])
            if ext is False and mask & 0x7FF == 0x7FF and can_id <= 0x7FF:
                self.std.add(can_id)  # IDs above 11 bits are not standard IDs: the mask's higher bits test nothing more
            elif ext is True and mask & 0x1FFFFFFF == 0x1FFFFFFF:
                self.ext.add(can_id & 0x1FFFFFFF)
            else:
                self.masked.append((ext, can_id, mask))

    def __call__(self, arbitration_id: int, extended: bool) -> bool:
        if self.all or arbitration_id in (self.ext if extended else self.std):
            return True
        for ext, can_id, mask in self.masked:
            if (ext is None or ext == extended) and (can_id ^ arbitration_id) & mask == 0:
                return True
        return False


def recv_of(bus: can.BusABC) -> Callable[[float | None], Received | None]:
    """``recv(timeout)`` of ``bus``: its ``recv_frame`` where it has one, else python-can's ``recv``."""
    return getattr(bus, "recv_frame", bus.recv)


def send_of(bus: can.BusABC) -> FrameSender:
    """``send(arbitration_id, flags, dlc, data, timestamp, timeout)`` of ``bus``: its ``send_frame`` where it has one,
    else a Message through python-can's ``send``."""
    fast = getattr(bus, "send_frame", None)
    if fast is not None:
        return fast

    def send(arbitration_id: int, flags: int, dlc: int, data: bytes, timestamp: float, timeout: float | None = None) -> None:
        bus.send(can.Message(timestamp=timestamp, arbitration_id=arbitration_id, is_extended_id=bool(flags & EXT),
                             is_remote_frame=bool(flags & RTR), is_fd=bool(flags & FD), dlc=dlc, data=data), timeout)

    return send
