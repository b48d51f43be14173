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

The parts: :mod:`.server` (the page and its server), :mod:`.feeds` (what a live page reads of a bus and of the
nodes' row files) and :mod:`.view` (a finished run; ``monitor``'s loop).
"""
from .feeds import SAMPLE_RATE_HZ, LiveFeed, MonitorFeed, RowsTail
from .server import MAX_CONNECTIONS, PAGE_RATE_HZ, REQUEST_WITHIN_S, LivePage, host_of, open_socket, require_live, served_hosts
from .view import VIEW_POINTS, read_run, run_monitor, run_view

__all__ = ["require_live", "LiveFeed", "MonitorFeed", "LivePage", "open_socket", "run_view", "run_monitor", "read_run",
           "PAGE_RATE_HZ", "SAMPLE_RATE_HZ", "RowsTail", "MAX_CONNECTIONS",
           "REQUEST_WITHIN_S", "VIEW_POINTS", "host_of", "served_hosts"]
