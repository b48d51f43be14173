"""The run's recorder: the whole bus drained into the log (python-can's writers, in time order) and the tap
that follows the run from its frames (counts, the plant's simulated time and watchdog, the controller's mode)."""
from __future__ import annotations

import os
import threading
from collections import Counter
from pathlib import Path
from typing import Any, cast

import can

from delta_hil.bus.choose import InTimeOrder
from delta_hil.bus.protocol import Codec, dbc_path, frame_bits_worst_case
from delta_hil.system.hostload import HostCounters

__all__ = ["Tap", "Recorder", "logger"]


def logger(path: Path, dbc: str | None) -> can.Listener:
    """python-can's writer for the log's extension, fed in time order (:class:`~delta_hil.bus.choose.InTimeOrder`);
    an MF4 log carries the DBC, so that asammdf's viewer shows the decoded signals (``--log`` checked that asammdf
    is there, :func:`~.runfolder.check_log_name`)."""
    if path.suffix.lower() == ".mf4":
        return InTimeOrder(can.Logger(str(path), database=str(dbc_path(dbc))))
    return InTimeOrder(can.Logger(str(path)))


class Tap(can.Listener):
    """Counts frames per message and follows the plant's simulated time, missed commands and watchdog and the
    controller's mode from their status frames (runs in the recorder thread). The bus load is measured over the
    run itself: the frames from the first Feedback1 on, over their receive timestamps' span (the start-up's
    handshake, however long a loaded machine makes it, carries a few status frames and would dilute it)."""

    def __init__(self, codec: Codec) -> None:
        self.codec = codec
        self.ids = {m.frame_id: m.name for m in codec.db.messages}
        self.status_id = codec.db.get_message_by_name("PlantStatus").frame_id
        self.feedback_id = codec.db.get_message_by_name("Feedback1").frame_id
        self.controller_id = codec.db.get_message_by_name("ControllerStatus").frame_id
        self.missed, self.watchdog, self.controller = 0, "", ""
        self.frames: Counter = Counter()
        self.bits = 0  # from the first Feedback1 on
        self.sim_time = 0.0
        self.first: float | None = None  # the first Feedback1's receive timestamp [s]
        self.host_first: HostCounters | None = None  # the host's counters then
        self.last: float | None = None  # the last frame's

    def on_message_received(self, msg: can.Message) -> None:
        name = self.ids.get(msg.arbitration_id, "unknown") if not msg.is_error_frame else "error_frame"
        self.frames[name] += 1
        if self.first is None and msg.arbitration_id == self.feedback_id and not msg.is_error_frame:
            self.first = msg.timestamp
            self.host_first = HostCounters.now()
        if self.first is not None:
            self.bits += frame_bits_worst_case(len(msg.data), msg.is_extended_id)
            self.last = msg.timestamp
        if msg.arbitration_id in (self.status_id, self.controller_id) and len(msg.data) == 8:
            try:
                values = cast(dict[str, Any], self.codec.codecs[self.ids[msg.arbitration_id]].decode(bytes(msg.data), decode_choices=True))
            except Exception:
                return
            if msg.arbitration_id == self.status_id:
                self.sim_time, self.missed, self.watchdog = float(values["SimTime"]), int(values["MissedCommands"]), str(values["Watchdog"])
            else:
                self.controller = f"{values['Mode']} ({values['FaultCode']})" if str(values["Mode"]) == "fault" else str(values["Mode"])


class Recorder(threading.Thread):
    """Drains the bus every ``period_s`` into the listeners, at SCHED_FIFO ``priority`` (0: normal scheduling).

    Waking once per frame (as can.Notifier does) makes the launcher compete with
    both nodes for the two cores three times per tick; draining in batches keeps
    it out of their way. Kernel receive timestamps keep the log's times exact.

    Real time: normal scheduling every 5 ms; the nodes wait for the clock most of each sample and leave it the
    CPU. Lockstep: the nodes use most of both CPUs, and at normal scheduling the recorder fell behind and the
    log lost frames; there it runs above the nodes, every 50 ms (fewer, larger batches cost less per frame): a
    slower run, never a log with gaps (docs/timing.md, "Lockstep speed").
    """

    def __init__(self, bus: can.BusABC, listeners: list[can.Listener], period_s: float = 0.005, priority: int = 0) -> None:
        super().__init__(name="bus-recorder", daemon=True)
        self.bus, self.listeners, self.period, self.priority = bus, listeners, period_s, priority
        self._stop_event = threading.Event()
        self.error: str = ""
        self.write_error: str = ""  # the log could not be written to its end (a full disk)
        self.scheduling = "normal scheduling"

    def run(self) -> None:
        if self.priority:
            try:  # this thread only (Linux schedules threads)
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.priority))
                self.scheduling = f"SCHED_FIFO priority {self.priority}"
            except (AttributeError, OSError) as exc:
                self.scheduling = f"normal scheduling (SCHED_FIFO {self.priority} refused: {exc})"
        try:
            while not self._stop_event.wait(self.period):
                self._drain()
            self._drain()
        except Exception as exc:  # a broken bus must not kill the run silently
            self.error = f"bus recorder: {exc}"

    def _drain(self) -> None:
        while (msg := self.bus.recv(timeout=0.0)) is not None:
            for listener in self.listeners:
                listener.on_message_received(msg)

    def stop(self) -> None:
        """Drain, then stop the listeners (the log flushed and closed); a log that does not fit on the disk is
        :attr:`write_error`, not an exception."""
        self._stop_event.set()
        if self.ident is not None:  # started
            self.join(timeout=5.0)
        for listener in self.listeners:
            try:
                listener.stop()
            except OSError as exc:
                self.write_error = f"the bus log ({exc.strerror or exc})"
