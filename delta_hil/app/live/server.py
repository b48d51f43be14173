"""The page's server: Starlette under uvicorn on loopback, every request with the run's token, the Host header
checked, connections bounded (:data:`MAX_CONNECTIONS`, :data:`REQUEST_WITHIN_S`), ``POST /stop``."""
from __future__ import annotations

import html
import ipaddress
import json
import math
import re
import secrets
import socket
import threading
import time
from collections.abc import Callable
from importlib import resources
from typing import Any

from delta_hil.errors import UsageError, install_hint
from delta_hil.system.files import finite_json

from ..timing import MISSED_TARGET

#: the rate the page asks for what is new [Hz] (the issue's bound: 50)
PAGE_RATE_HZ = 10
#: the page's server: connections at once (a page uses one or two), and how soon a connection must complete a request [s]
MAX_CONNECTIONS, REQUEST_WITHIN_S = 32, 5.0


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

        page = resources.files("delta_hil.app.live").joinpath("live.html").read_text()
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
