"""What the live page shows of a running bus: :class:`LiveFeed` (a python-can listener on the launcher's tap,
one tick in ``every``), :class:`RowsTail` (the nodes' row files as they are written) and :class:`MonitorFeed`
(``monitor``: a bus this command does not run, with the passive checker's findings)."""
from __future__ import annotations

import threading
import time
from collections import Counter, deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import can
import cantools
import numpy as np

from delta_hil.bus.choose import BITRATE
from delta_hil.bus.protocol import Codec, alive_counter, codecs, frame_bits_worst_case, is_e2e, profile2_crc
from delta_hil.model.daq import Encoder
from delta_hil.model.kinematics import forward_kinematics, inverse_kinematics
from delta_hil.model.params import Config
from delta_hil.runtime.telemetry import CONTROLLER_TIMING, PLANT_TIMING, read_rows, row_layout
from delta_hil.runtime.ticks import unwrap_tick

from ..checker import PassiveChecker
from ..timing import Attribution

#: the rate of the samples the live page plots [Hz], decimated from the ticks
SAMPLE_RATE_HZ = 50
#: samples kept for a page that connects late (10 to 20 min at 50 Hz); older ones leave the live plots
KEPT = 30000
#: the frames the monitor's trace shows
TRACE = 40
#: ticks of the nodes' row files read at once
ROWS_CHUNK = 20000


@dataclass
class _Pending:
    """The tick the feed is following: its Feedback1, then its Feedback2, then its Command."""

    tick: int
    counter: int
    count1: int
    counts: tuple[int, int, int] | None = None
    t_fb2: float = 0.0


class LiveFeed(can.Listener):
    """What the live page shows, taken from the bus (runs in the recorder thread; little work a frame)."""

    def __init__(self, cfg: Config, codec: Codec, bitrate: float = BITRATE) -> None:
        self.cfg, self.codec, self.bitrate = cfg, codec, bitrate
        db = codec.db
        self.msg = {name: db.get_message_by_name(name) for name in
                    ("Feedback1", "Feedback2", "Command", "PlantStatus", "ControllerStatus")}
        self.codecs = codecs(db)
        self.ids = {m.frame_id: m.name for m in db.messages}
        self.every = max(1, round(1.0 / (SAMPLE_RATE_HZ * cfg.timing.sample_time_s)))
        self.cmd_wrap = 1 << self.msg["Command"].get_signal_by_name("Tick").length
        self.fb_bits = self.msg["Feedback1"].get_signal_by_name("Tick").length
        self.tick: int | None = None  # the last followed tick, unwrapped
        self.lock = threading.Lock()
        self.samples: list[tuple[int, int, int, int, float, float, float, float]] = []  # tick, counts, volts, latency
        self.first_seq = 0  # the sequence number of samples[0]
        self.pending: _Pending | None = None
        self.feedbacks = 0  # Feedback1 frames seen: one in ``every`` is followed
        # every name it can count, from the start: the server's thread copies it while this one counts
        self.frames: Counter = Counter({name: 0 for name in (*self.ids.values(), "unknown", "error_frame")})
        self.bits = 0
        self.window: list[tuple[float, Counter, int]] = []  # (wall s, frame counts, bits) once a second, for rates
        self.status: dict[str, Any] = {}  # the last PlantStatus's signals (choices as names)
        self.controller: dict[str, Any] = {}
        self.ended = ""  # set by the launcher when the run is over: its status
        self.stop_requested = threading.Event()
        self._model: tuple[np.ndarray, Encoder, Any] | None = None
        self.rows: RowsTail | None = None  # run --live: the nodes' row files (set by the launcher)

    # -- the recorder's thread ------------------------------------------------
    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self.frames["error_frame"] += 1
            return
        name = self.ids.get(msg.arbitration_id)
        self.frames[name or "unknown"] += 1
        self.bits += frame_bits_worst_case(len(msg.data), msg.is_extended_id)
        if name is None or len(msg.data) != 8:
            return
        try:
            if name == "Feedback1":
                self.feedbacks += 1
                if (self.feedbacks - 1) % self.every == 0:  # one tick in every: decoded
                    v = self._decode(name, msg, False)
                    raw = int(v["Tick"])  # 16 bits: it wraps at 65 s; a monitor may join at any tick
                    self.tick = raw if self.tick is None else unwrap_tick(raw, self.tick, self.fb_bits)
                    self.pending = _Pending(self.tick, alive_counter(msg.data), int(v["Count1"]))
            elif name == "Feedback2" and (p := self.pending) is not None and p.counts is None:
                if alive_counter(msg.data) == p.counter:
                    v = self._decode(name, msg, False)
                    p.counts, p.t_fb2 = (p.count1, int(v["Count2"]), int(v["Count3"])), float(msg.timestamp)
            elif name == "Command" and (p := self.pending) is not None and p.counts is not None:
                v = self._decode(name, msg, False)
                if int(v["Tick"]) == p.tick % self.cmd_wrap:
                    latency = float(msg.timestamp) - p.t_fb2
                    with self.lock:
                        self.samples.append((p.tick, *p.counts, float(v["V1"]), float(v["V2"]), float(v["V3"]), latency))
                        if len(self.samples) >= 2 * KEPT:  # memory bounded whether or not a page reads them
                            del self.samples[:KEPT]
                            self.first_seq += KEPT
                    self.pending = None
            elif name == "PlantStatus":
                self.status = self._decode(name, msg, True)
            elif name == "ControllerStatus":
                self.controller = self._decode(name, msg, True)
        except Exception:  # a foreign or damaged frame: counted above, not shown
            return

    def _decode(self, name: str, msg: can.Message, choices: bool) -> dict[str, Any]:
        return cast(dict[str, Any], self.codecs[name].decode(bytes(msg.data), decode_choices=choices))

    # -- the server's thread ----------------------------------------------------
    def snapshot(self, since: int, rows_since: int = 0) -> dict[str, Any]:
        """What is new since sample ``since`` (and row sample ``rows_since``), in the units the page shows (deg, mm,
        V, us), with the frame rates over the last second, the bus load and the run's state."""
        with self.lock:
            start = max(since, self.first_seq)
            rows = self.samples[start - self.first_seq:]
            seq = self.first_seq + len(self.samples)
        now = time.perf_counter()
        self.window.append((now, Counter(self.frames), self.bits))
        while len(self.window) > 2 and now - self.window[1][0] >= 1.0:
            self.window.pop(0)
        t0, frames0, bits0 = self.window[0]
        span = now - t0
        rates = {k: (n - frames0[k]) / span for k, n in self.frames.items() if n} if span > 0.2 else {}
        load = (self.bits - bits0) / span / self.bitrate if span > 0.2 else None
        got = {"seq": seq, "series": self._series(rows), "rates": rates, "bus_load": load, "bitrate": self.bitrate,
               "state": self.state()}
        if self.rows is not None:
            got["rows"] = self.rows.since(rows_since)
        return got

    def _series(self, rows: list[tuple]) -> dict[str, Any]:
        if not rows:
            return {}
        a = np.array(rows, dtype=float)
        cfg, Ts = self.cfg, self.cfg.timing.sample_time_s
        if self._model is None:  # the server thread's, made once
            self._model = (inverse_kinematics(cfg.trajectory.start_m, cfg.robot), Encoder(cfg.daq, cfg.drive.N),
                           _reference(cfg))
        theta0, enc, reference = self._model
        pre = cfg.daq.counter_preload  # the counters' value at the start pose; a counter wraps far from it
        theta = np.column_stack([theta0[j] + (np.array([enc.unwrap(int(c), pre) for c in a[:, 1 + j]]) - pre)
                                 / enc.counts_per_rad for j in range(3)])
        t = a[:, 0] * Ts
        ref_theta, _, _, ref_p = reference.sample(t)
        p = np.array([forward_kinematics(th, cfg.robot) for th in theta])
        return {"t": t.tolist(), "theta_ref": np.degrees(ref_theta).T.tolist(), "theta_meas": np.degrees(theta).T.tolist(),
                "err_mm": (np.linalg.norm(p - ref_p, axis=1) * 1e3).tolist(), "v_cmd": a[:, 4:7].T.tolist(),
                "latency_us": (a[:, 7] * 1e6).tolist()}

    def state(self) -> dict[str, Any]:
        """The banner: the run's state in one word and what it rests on."""
        s, c = self.status, self.controller
        flags = [k[5:] for k, v in s.items() if k.startswith("Fault") and int(getattr(v, "value", v))]
        mode = str(s.get("Mode", "waiting"))
        if self.ended:
            word = self.ended
        elif str(c.get("Mode", "")) == "fault" or mode == "fault":
            word = "fault"
        elif str(s.get("Watchdog", "")) == "tripped":
            word = "watchdog"
        elif s and str(s.get("Amplifiers")) == "disabled" and mode != "waiting":
            word = "safe state"
        else:
            word = {"running": "running", "finished": "completed", "aborted": "aborted"}.get(mode, mode)
        return {"word": word, "plant": mode, "controller": str(c.get("Mode", "")), "fault_code": str(c.get("FaultCode", "")),
                "watchdog": str(s.get("Watchdog", "")), "amplifiers": str(s.get("Amplifiers", "")), "faults": flags,
                "sim_time_s": float(s.get("SimTime", 0.0)), "missed": int(s.get("MissedCommands", 0)),
                "stop_requested": self.stop_requested.is_set()}


class RowsTail:
    """``run --live``: what is not on the bus, from the nodes' row files as they are written (they lag the run by
    0.15 s): the disturbance estimate and the applied volts (controller), the plant's wake-up lateness, and the
    missed commands by cause (the report's own attribution, fed the same rows in order)."""

    def __init__(self, folder: Path, Ts: float, ticks: int, deadline_s: float, every: int) -> None:
        self.paths = (folder / "plant.rows", folder / "controller.rows")
        self.Ts, self.every = Ts, every
        self.done = 0  # ticks read from both files
        self.attribution = Attribution(ticks, deadline_s)
        self.lock = threading.Lock()
        self.samples: list[tuple[float, ...]] = []
        self.first_seq = 0

    def _extent(self, path: Path) -> tuple[int, int] | None:
        """(first tick, one past the last tick) of the rows on disk, or None before the file has its layout."""
        try:
            cols = row_layout(path)[1]
            rows = path.stat().st_size // (8 * cols)
        except (OSError, ValueError):  # not written yet, or its layout half written
            return None
        if not rows:
            return None
        first = int(read_rows(path, 0, 1)[0][0])
        return first, first + rows

    def update(self) -> None:
        """Read what the nodes wrote since the last call, chunk by chunk (the server's thread; under its lock)."""
        extents = [self._extent(p) for p in self.paths]
        if any(e is None for e in extents):
            return
        end = min(e[1] for e in extents if e is not None)
        while self.done < end:
            start, stop = self.done, min(end, self.done + ROWS_CHUNK)
            groups: dict[str, np.ndarray] = {}
            for path, extent in zip(self.paths, extents):
                assert extent is not None
                _, got = read_rows(path, max(0, start - extent[0]), stop - max(start, extent[0]))
                groups.update(got)
            self.done = stop
            self.attribution.add(start, {n: groups[n] for n in (*PLANT_TIMING, *CONTROLLER_TIMING) if n in groups})
            pick = np.arange(-start % self.every, stop - start, self.every)
            self.samples += zip(((start + pick) * self.Ts).tolist(), *groups["psi_now"][pick].T.tolist(),
                                *groups["v_applied"][pick].T.tolist(), (groups["lateness_s"][pick, 0] * 1e6).tolist())
            if len(self.samples) >= 2 * KEPT:
                del self.samples[:KEPT]
                self.first_seq += KEPT

    def since(self, seq: int) -> dict[str, Any]:
        """The samples after ``seq`` (time, psi_hat, applied volts, the plant's lateness) and the misses by cause."""
        with self.lock:
            self.update()
            rows = self.samples[max(seq, self.first_seq) - self.first_seq:]
            out: dict[str, Any] = {"seq": self.first_seq + len(self.samples), "by_cause": dict(self.attribution.by_cause)}
        if rows:
            cols = list(zip(*rows))
            out.update(t=list(cols[0]), psi_now=[list(c) for c in cols[1:4]], v_applied=[list(c) for c in cols[4:7]],
                       lateness_us=list(cols[7]))
        return out


class MonitorFeed(LiveFeed):
    """``monitor``: a live bus that this process does not run. Beside what :class:`LiveFeed` keeps, the last
    :data:`TRACE` frames decoded and the passive checker's findings as they happen (it judges every frame)."""

    def __init__(self, cfg: Config, codec: Codec, checker: PassiveChecker, bitrate: float = BITRATE) -> None:
        super().__init__(cfg, codec, bitrate)
        self.checker = checker
        self.trace: deque[can.Message] = deque(maxlen=TRACE)  # decoded when a page asks, not per frame

    def on_message_received(self, msg: can.Message) -> None:
        super().on_message_received(msg)
        self.checker.feed(msg)
        self.trace.append(msg)

    def _decoded(self, msg: can.Message) -> list[Any]:
        """One line of the trace: time, message, its signals (or the raw frame). Decoded by the DBC alone: the
        trace shows every frame as it came, whatever its counter, and a frame may be shown by several snapshots
        (the codec's E2E state would reject it the second time)."""
        if msg.is_error_frame:
            return [float(msg.timestamp), "error frame", msg.data.hex()]
        name = self.ids.get(msg.arbitration_id)
        raw = f"0x{msg.arbitration_id:X} {msg.data.hex()}"
        if name is None or msg.is_extended_id:
            return [float(msg.timestamp), "not in the DBC", raw]
        message = self.codec.db.get_message_by_name(name)
        data = bytes(msg.data)
        if len(data) != message.length:
            return [float(msg.timestamp), f"{name} (length {len(data)}, not {message.length})", raw]
        try:
            values = cast(dict[str, Any], codecs(self.codec.db)[name].decode(data, decode_choices=True))
            what = ", ".join(f"{k}={v}" for k, v in values.items())
        except cantools.database.DecodeError as exc:  # a foreign frame of a known ID and length
            return [float(msg.timestamp), f"{name} (cannot be decoded: {exc})", raw]
        if is_e2e(message) and profile2_crc(data, message) != data[0]:
            what += " (CRC wrong)"
        return [float(msg.timestamp), name, what]

    def snapshot(self, since: int, rows_since: int = 0) -> dict[str, Any]:
        got = super().snapshot(since, rows_since)
        got["trace"] = [self._decoded(m) for m in list(self.trace)]
        got["warnings"] = {name: {"count": n, "last": self.checker.violations[name][-1]}
                           for name, n in dict(self.checker.violation_count).items() if n}
        return got


def _reference(cfg: Config) -> Any:
    """The run's reference (``sample(t)``: joint angles [rad], rates, accelerations, platform position [m])."""
    from controller.trajectory import CartesianPath, JointReference  # the application may read the controller's model

    return JointReference(CartesianPath(cfg.trajectory), cfg.robot)
