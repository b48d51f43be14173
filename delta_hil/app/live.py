"""The experiment page: a run's signals in a browser while it runs (``run --live``), and a finished run (``view``).

One page, served on loopback by Starlette under uvicorn, its plots drawn by
plotly.js from the plotly package (nothing from the internet). Every request
carries the run's token (``?token=``); without it the server answers 403.

- **Live** (:class:`LiveFeed`): a python-can listener on the launcher's tap of
  the bus, so the page works on any bus. In the recorder's thread it keeps one
  tick in ``every`` (50 Hz from the 1 kHz ticks): the encoder counts of its
  Feedback pair, the volts of its Command and the time from the pair's second
  frame to the Command; and every frame's count, the status frames' modes,
  watchdog, amplifiers, fault flags and missed commands. The page polls
  ``/data`` at 10 Hz for what is new; the server turns counts into angles and
  computes the reference and the Cartesian error there, off the 1 kHz path.
  What is not on the bus (the disturbance estimate, the applied volts, the
  plant's lateness, the misses by cause) ``run --live`` reads from the nodes'
  row files as they are written (:class:`RowsTail`); ``monitor`` cannot.
- **Connections** are bounded: at most :data:`MAX_CONNECTIONS` at once (one
  more is closed as it is accepted), and one that has not completed a request
  :data:`REQUEST_WITHIN_S` after it connected is closed (idle or slow
  headers); after a response, uvicorn's keep-alive timeout. Local clients
  cannot make the launcher run out of file descriptors, where it writes the
  run's results.
- **Host** header: a request must name the address served (or ``localhost``
  for a loopback address), with any port: a page of another site that a DNS
  name rebound to 127.0.0.1 names its own host and is refused (403). Served on
  every interface (``--live-host 0.0.0.0`` or ``::``) any host is accepted:
  the token is then the only guard.
- **Stop** (``POST /stop``, token needed): the launcher ends the run as Ctrl-C
  does: the plant switches its amplifiers off (the safe state, reported in its
  final PlantStatus), both nodes write their results, and the run ends
  ``aborted``.
- **View** (:func:`run_view`): the same page on a run folder's
  ``telemetry.csv`` and ``report.json``, every plot zoomable, their time axes
  linked, the report's figures beside their targets.
"""
from __future__ import annotations

import html
import ipaddress
import itertools
import json
import math
import re
import secrets
import socket
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, cast

import can
import cantools
import numpy as np

from delta_hil.bus.choose import BITRATE
from delta_hil.bus.protocol import Codec, alive_counter, codecs, frame_bits_worst_case, is_e2e, profile2_crc
from delta_hil.errors import UsageError, install_hint
from delta_hil.model.daq import Encoder
from delta_hil.model.kinematics import forward_kinematics, inverse_kinematics
from delta_hil.model.params import Config
from delta_hil.runtime.telemetry import CONTROLLER_TIMING, PLANT_TIMING, RunRows, read_rows, row_layout
from delta_hil.runtime.ticks import unwrap_tick
from delta_hil.system.files import finite_json

from .checker import PassiveChecker
from .timing import MISSED_TARGET, Attribution, bucket_max

__all__ = ["require_live", "LiveFeed", "MonitorFeed", "LivePage", "open_socket", "run_view", "run_monitor", "read_run",
           "PAGE_RATE_HZ", "SAMPLE_RATE_HZ"]

#: the rate the page asks for what is new [Hz] (the issue's bound: 50)
PAGE_RATE_HZ = 10
#: the page's server: connections at once (a page uses one or two), and how soon a connection must complete a request [s]
MAX_CONNECTIONS, REQUEST_WITHIN_S = 32, 5.0
#: the rate of the samples the live page plots [Hz], decimated from the ticks
SAMPLE_RATE_HZ = 50
#: samples kept for a page that connects late (10 to 20 min at 50 Hz); older ones leave the live plots
KEPT = 30000
#: points per signal the view sends of a finished run (decimated evenly; zooming shows them)
VIEW_POINTS = 6000
#: the view's bus plot: frames of a log read at most (five minutes of this protocol at 1 kHz) and its buckets'
#: least width in ticks
VIEW_BUS_FRAMES = 1_000_000
BUS_BUCKET_TICKS = 100
#: the frames the monitor's trace shows
TRACE = 40
#: ticks of the nodes' row files read at once
ROWS_CHUNK = 20000
#: what the view reads of a run folder
VIEW_GROUPS = ("theta_ref", "theta_meas", "p_ref", "p_true", "v_cmd", "v_applied", "psi_now")


def require_live(option: str) -> None:
    """UsageError (one line) when the live extra is not installed."""
    missing = []
    for module in ("starlette", "uvicorn", "plotly"):
        try:
            __import__(module)
        except ImportError:
            missing.append(module)
    if missing:
        raise UsageError(f"{option} needs {', '.join(missing)}: {install_hint('live')}")


def open_socket(host: str, port: int, option: str) -> socket.socket:
    """The page's listening socket, bound now (before anything starts): a port in use or a host that is not
    this machine's is one line (exit 2)."""
    try:
        sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, port))
        sock.listen(16)
    except OSError as exc:
        raise UsageError(f"{option}: cannot serve the page on {host}:{port} ({exc.strerror or exc}); "
                         "give another port, or 0 for any free one") from None
    return sock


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


def host_of(header: str) -> str:
    """The host of an HTTP Host header, lower case, without its port (``[::1]:80`` -> ``[::1]``)."""
    header = header.strip().lower()
    if header.startswith("["):
        return header[:header.find("]") + 1] if "]" in header else header
    return header.rpartition(":")[0] if ":" in header else header


def served_hosts(address: str) -> frozenset[str] | None:
    """The Host header values a page bound to ``address`` accepts (None: any, for a page on every interface)."""
    ip = ipaddress.ip_address(address)
    if ip.is_unspecified:
        return None
    name = f"[{address}]" if ip.version == 6 else address
    return frozenset({name, "localhost"} if ip.is_loopback else {name})


class LivePage:
    """The page's server, in a thread of its own: ``start()``, then ``close()``. ``source(since, rows_since)`` gives the data,
    ``on_stop`` (None: no stop button) is called once when the page's stop is pressed."""

    def __init__(self, sock: socket.socket, title: str, source: Callable[[int, int], dict[str, Any]], config: dict[str, Any],
                 on_stop: Callable[[], None] | None = None) -> None:
        self.sock, self.title, self.source, self.config, self.on_stop = sock, title, source, config, on_stop
        self.token = secrets.token_urlsafe(16)
        host, port = sock.getsockname()[:2]
        self.url = f"http://{'[' + host + ']' if ':' in host else host}:{port}/?token={self.token}"
        self._server: Any = None
        self._thread: threading.Thread | None = None
        self.last_poll = -math.inf  # when a page last asked for data (time.monotonic())

    def _app(self) -> Any:
        from plotly.offline import get_plotlyjs
        from starlette.applications import Starlette
        from starlette.requests import Request
        from starlette.responses import HTMLResponse, JSONResponse, Response
        from starlette.routing import Route

        page = resources.files("delta_hil.app").joinpath("live.html").read_text()
        config = {"rate_hz": PAGE_RATE_HZ, "missed_target": MISSED_TARGET, **self.config}
        # in one pass (no value can bring in another's placeholder): the title escaped as HTML, the configuration as
        # JSON that cannot close the <script> it stands in (a run folder's path is the user's)
        values = {"__TITLE__": html.escape(self.title), "__TOKEN__": self.token,
                  "__CONFIG__": json.dumps(config).replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")}
        page = re.sub("|".join(values), lambda m: values[m.group(0)], page)
        plotly_js = get_plotlyjs()

        hosts = served_hosts(self.sock.getsockname()[0])

        def allowed(request: Request) -> bool:
            # as bytes: compare_digest refuses str with non-ASCII characters (a TypeError, an error 500)
            return (hosts is None or host_of(request.headers.get("host", "")) in hosts) and \
                secrets.compare_digest(request.query_params.get("token", "").encode(), self.token.encode())

        def refused() -> Response:
            return Response("wrong or missing token, or a Host header that is not the address served\n", status_code=403,
                            media_type="text/plain")

        async def index(request: Request) -> Response:
            return HTMLResponse(page) if allowed(request) else refused()

        async def script(request: Request) -> Response:
            return Response(plotly_js, media_type="application/javascript") if allowed(request) else refused()

        async def data(request: Request) -> Response:
            if not allowed(request):
                return refused()
            try:
                since = int(request.query_params.get("since", "0"))
                rows = int(request.query_params.get("rows", "0"))
            except ValueError:
                return Response("since and rows must be whole numbers\n", status_code=400, media_type="text/plain")
            self.last_poll = time.monotonic()
            return JSONResponse(finite_json(self.source(max(0, since), max(0, rows))))

        async def stop(request: Request) -> Response:
            if not allowed(request):
                return refused()
            if self.on_stop is None:
                return Response("this page has no stop: the run is over\n", status_code=409, media_type="text/plain")
            self.on_stop()
            return JSONResponse({"stopping": True})

        return Starlette(routes=[Route("/", index), Route("/plotly.min.js", script), Route("/data", data),
                                 Route("/stop", stop, methods=["POST"])])

    def start(self) -> None:
        import uvicorn

        # backlog: the listen queue, and how many connections asyncio accepts in one pass before any is served (with
        # uvicorn's 2048 a burst took every free descriptor before the limit could close one)
        config = uvicorn.Config(self._app(), log_level="warning", access_log=False, lifespan="off", http=_bounded_http(),
                                backlog=MAX_CONNECTIONS)
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self._server.run, kwargs={"sockets": [self.sock]}, name="live-page", daemon=True)
        self._thread.start()

    def serve_until_interrupted(self) -> None:
        """Serve in the foreground until Ctrl-C or SIGTERM (which the command line turns into its exit status)."""
        self.start()
        try:
            while self._thread is not None and self._thread.is_alive():
                time.sleep(0.2)
        finally:
            self.close()

    def close(self, linger_s: float = 0.0) -> None:
        """Stop serving, after ``linger_s`` if a page asked for data within the last ``linger_s`` (so that an open
        page sees the run's last state; with none open it stops at once)."""
        if self._server is None:
            return
        if time.monotonic() - self.last_poll < linger_s:
            time.sleep(linger_s)
        self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.sock.close()


def _bounded_http() -> type:
    """uvicorn's h11 protocol with :data:`MAX_CONNECTIONS` and :data:`REQUEST_WITHIN_S` (uvicorn has neither for a
    connection that sends no request: each would hold a file descriptor for as long as its client likes)."""
    import asyncio

    from uvicorn.protocols.http.h11_impl import H11Protocol

    class Bounded(H11Protocol):
        served = False
        _timer: asyncio.TimerHandle | None = None

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            if len(self.connections) > MAX_CONNECTIONS:
                transport.abort()  # closed as it is accepted: its descriptor is free at once
                return
            self._timer = asyncio.get_running_loop().call_later(REQUEST_WITHIN_S, self._no_request)

        def _no_request(self) -> None:
            if not self.served and self.cycle is None and not self.transport.is_closing():
                self.transport.abort()

        def on_response_complete(self) -> None:
            self.served = True  # from now on uvicorn's keep-alive timeout applies
            super().on_response_complete()

        def connection_lost(self, exc: Exception | None) -> None:
            if self._timer is not None:
                self._timer.cancel()
            super().connection_lost(exc)

    return Bounded


# -- view: a finished run --------------------------------------------------------


def read_run(folder: Path) -> dict[str, Any]:
    """A run folder's report and telemetry as the page's data (decimated to :data:`VIEW_POINTS` a signal);
    UsageError when the folder is not a run."""
    report_path, csv_path = folder / "report.json", folder / "telemetry.csv"
    if not folder.is_dir():
        raise UsageError(f"view: {folder} is not a folder (give a run folder: one with report.json and telemetry.csv)")
    missing = [p.name for p in (report_path, csv_path) if not p.is_file()]
    if missing:
        raise UsageError(f"view: {folder} is not a run folder: it has no {' and no '.join(missing)}")
    try:
        report = json.loads(report_path.read_text())
        with csv_path.open() as fh:  # every step-th row only: a long run's telemetry is never in memory at once
            names = fh.readline().strip().split(",")
            count = sum(1 for _ in fh)
        step = max(1, math.ceil(count / VIEW_POINTS))
        with csv_path.open() as fh:
            next(fh)
            rows = (np.loadtxt(itertools.islice(fh, 0, None, step), delimiter=",", ndmin=2) if count else
                    np.empty((0, len(names))))  # a run stopped before its first tick: the header alone
    except (OSError, ValueError, StopIteration) as exc:
        raise UsageError(f"view: {folder}'s report.json or telemetry.csv cannot be read ({exc})") from None
    if not isinstance(report, dict):
        raise UsageError(f"view: {folder}'s report.json is not a run's report (a JSON object), it holds a "
                         f"{type(report).__name__}")
    if rows.size and rows.shape[1] != len(names):
        raise UsageError(f"view: {folder}'s telemetry.csv has rows of {rows.shape[1]} values under a header of {len(names)}")
    notes = _sanitise(report)
    col = {n: i for i, n in enumerate(names)}

    def group(prefix: str) -> list[list[float]]:
        return [rows[:, i].tolist() for n, i in col.items() if n.startswith(prefix + "_")]

    series: dict[str, Any] = {"t": rows[:, col["t_s"]].tolist()} if "t_s" in col else {}
    for g in VIEW_GROUPS:
        series[g] = group(g)
    if series.get("p_ref") and series.get("p_true"):
        series["err_mm"] = np.linalg.norm(np.array(series["p_true"]) - np.array(series["p_ref"]), axis=0).tolist()
    try:
        timing = _timing_curves(folder, report)
    except Exception as exc:  # damaged row files: the page says so, the rest stands
        timing = None
        notes.append(f"the plant's timing rows cannot be read: {exc}")
    bus, note = _bus_curves(folder, report)
    state = {"word": str(report.get("status", ""))}
    if note:
        notes.append(note)
    if notes:
        state["note"] = "; ".join(notes)
    return {"seq": len(rows), "series": series, "timing": timing, "bus": bus, "report": report, "state": state}


#: the report's sections the view reads, each an object
_SECTIONS = ("config", "bus", "timing", "tracking", "voltage", "watchdog", "memory")


def _sanitise(report: dict[str, Any]) -> list[str]:
    """Make a report the view can read whatever a damaged file holds: a section that is not an object becomes empty,
    ``ticks`` that is not a whole number is dropped; returns what was left out, for the page's note."""
    notes = []
    for key in _SECTIONS:
        if key in report and not isinstance(report[key], dict):
            notes.append(f"report.json's {key} is not an object ({type(report[key]).__name__}): left out")
            report[key] = {}
    ticks = report.get("ticks")
    if ticks is not None and (isinstance(ticks, bool) or not isinstance(ticks, int) or ticks < 0):
        notes.append(f"report.json's ticks is not a number of ticks ({ticks!r}): left out")
        del report["ticks"]
    return notes


def _sample_time(report: dict[str, Any]) -> float:
    """The run's sample time [s] from its configuration; 1 ms (the DBC's cycle) where the report does not say."""
    try:
        Ts = float(report["config"]["timing"]["sample_time_s"])
    except (KeyError, TypeError, ValueError):
        return 1e-3
    return Ts if math.isfinite(Ts) and Ts > 0 else 1e-3


def _bus_curves(folder: Path, report: dict[str, Any]) -> tuple[dict[str, Any] | None, str]:
    """The run's bus log on the page: each message's frames per simulated second, in buckets of at least
    :data:`BUS_BUCKET_TICKS` ticks (a frame counts in the tick of the Feedback1 before it, so a lockstep run reads
    as a real-time one), and when an error frame or a frame not in the DBC came. Reads the first
    :data:`VIEW_BUS_FRAMES` frames at most. (None, why) without a log or when it cannot be read."""
    name = (report.get("bus") or {}).get("log")
    if not name or not (folder / name).is_file():
        return None, ""
    Ts = _sample_time(report)
    bucket = max(BUS_BUCKET_TICKS, math.ceil(int(report.get("ticks") or 0) / VIEW_POINTS))
    db = Codec().db
    ids = {m.frame_id: m.name for m in db.messages}
    fb = db.get_message_by_name("Feedback1")
    fb_codec = codecs(db)["Feedback1"]
    bits = fb.get_signal_by_name("Tick").length
    counts: dict[str, Counter] = {n: Counter() for n in ids.values()}
    errors: list[int] = []
    foreign: list[int] = []
    tick, last, read = 0, None, 0
    try:
        with can.LogReader(folder / name) as reader:
            for msg in reader:
                if read == VIEW_BUS_FRAMES:
                    break
                read += 1
                if msg.is_error_frame:
                    errors.append(tick)
                    continue
                got = None if msg.is_extended_id else ids.get(msg.arbitration_id)
                if got is None:
                    foreign.append(tick)
                    continue
                if got == "Feedback1" and len(msg.data) == fb.length:
                    raw = int(cast(dict[str, Any], fb_codec.decode(bytes(msg.data), decode_choices=True))["Tick"])
                    last = raw if last is None else unwrap_tick(raw, last, bits)
                    tick = last
                counts[got][tick // bucket] += 1
    except Exception as exc:  # a damaged log, or one whose format needs an extra: the page says so, the rest stands
        return None, f"the bus log {name} cannot be read: {exc}"
    n = 1 + max([k for c in counts.values() for k in c] + [0])
    per_s = 1.0 / (bucket * Ts)
    note = f"the bus plot shows the first {read} frames of {name}" if read == VIEW_BUS_FRAMES else ""
    return {"t": (np.arange(n) * bucket * Ts).tolist(), "bucket_ticks": bucket, "frames": read,
            "rates": {m: [c[i] * per_s for i in range(n)] for m, c in counts.items() if c},
            "error_t": [k * Ts for k in errors[:VIEW_POINTS]], "foreign_t": [k * Ts for k in foreign[:VIEW_POINTS]]}, note


def _timing_curves(folder: Path, report: dict[str, Any]) -> dict[str, Any] | None:
    """timing.png's content for the page: the plant's wake-up lateness and feedback to command over the run (the
    largest of each bucket of ticks) and the ticks whose command was missed; None without the plant's rows or for a
    run that was not in real time (lockstep's plant waits for each command: its wall-clock lateness means nothing)."""
    if report.get("mode") != "realtime":
        return None
    Ts = _sample_time(report)
    rows = RunRows([folder / "plant.rows"], Ts, int(report.get("ticks") or 0))
    if "lateness_s" not in rows.groups or not rows.n:
        return None
    bucket = max(1, math.ceil(rows.n / VIEW_POINTS))
    late, lat, missed = [], [], []
    for part in rows.chunks(bucket * 1000):  # whole buckets in each chunk
        late.append(bucket_max(part["lateness_s"][:, 0], bucket))
        lat.append(bucket_max(part["latency_s"][:, 0], bucket))
        missed.append(part.k0 + np.flatnonzero(part["missed"][:, 0] > 0))
    ticks_missed = np.concatenate(missed)[:VIEW_POINTS]
    return {"t": (np.arange(sum(len(x) for x in late)) * bucket * Ts).tolist(),
            "lateness_us": (np.concatenate(late) * 1e6).tolist(), "latency_us": (np.concatenate(lat) * 1e6).tolist(),
            "missed_t": (ticks_missed * Ts).tolist(), "bucket_ticks": bucket}


def run_view(folder: Path, sock: socket.socket, data: dict[str, Any]) -> None:
    """``delta-hil view RUN_DIR``: serve the page on a finished run's data (:func:`read_run`) until Ctrl-C."""
    page = LivePage(sock, f"delta-hil view {folder}", lambda since, _rows: data if since == 0 else
                    {"seq": data["seq"], "series": {}, "state": data["state"]},
                    {"mode": "view", "rails": _rails(data["report"]), "timing": data["timing"] is not None,
                     "bus": sorted(data["bus"]["rates"]) if data["bus"] else None})
    print(f"view of {folder}: {page.url}  (Ctrl-C to stop)", flush=True)
    page.serve_until_interrupted()


def run_monitor(bus: can.BusABC, sock: socket.socket, feed: MonitorFeed, what: str) -> None:
    """``delta-hil monitor``: the page on a live bus until Ctrl-C (read-only: it sends nothing)."""
    cfg = feed.cfg
    page = LivePage(sock, f"delta-hil monitor {what}", feed.snapshot,
                    {"mode": "monitor", "rails": cfg.amplifier.rail_v / cfg.amplifier.gain})
    notifier = can.Notifier(bus, [feed], timeout=0.2)
    print(f"monitor of {what}: {page.url}  (Ctrl-C to stop)", flush=True)
    try:
        page.serve_until_interrupted()
    finally:
        notifier.stop()


def _rails(report: dict[str, Any]) -> float | None:
    """The amplifier rails a run's configuration names, in volts of DAC command (the volts plot's limits)."""
    amp = report["config"].get("amplifier") if isinstance(report.get("config"), dict) else None
    rail, gain = (amp.get("rail_v"), amp.get("gain")) if isinstance(amp, dict) else (None, None)
    if isinstance(rail, (int, float)) and isinstance(gain, (int, float)) and rail > 0 and gain > 0 and math.isfinite(rail / gain):
        return rail / gain
    return None
