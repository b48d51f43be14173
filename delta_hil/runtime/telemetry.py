"""The telemetry schema both nodes write: per-tick signal groups, the row files they stream, reading them back.

Each node records only the groups it knows (the plant its true state and its
timing, the controller its view and its timing) into a :class:`RowStream`;
:class:`RunRows` joins the row files of a run and reads them back in chunks
of ticks, so neither the nodes nor the report grow with the length of a run.
:class:`Telemetry` is the same data in memory (``delta-hil sim``, one chunk).
Values are SI inside; :func:`write_csv` converts to the units in the column
names.
"""
from __future__ import annotations

import csv
import json
import math
import queue
import threading
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Protocol

import numpy as np

from delta_hil.system.rt import follow_main_thread

__all__ = ["Telemetry", "TelemetrySource", "RowStream", "RunRows", "read_rows", "row_layout", "write_csv", "GROUPS",
           "PLANT_GROUPS", "PLANT_TIMING", "CONTROLLER_TIMING", "CHUNK_TICKS"]

# column groups of telemetry.csv: (name, unit, SI-to-unit factor, width)
GROUPS = [
    ("theta_ref", "deg", math.degrees(1.0), 3),
    ("theta_true", "deg", math.degrees(1.0), 3),
    ("theta_meas", "deg", math.degrees(1.0), 3),
    ("theta_hat", "deg", math.degrees(1.0), 3),
    ("omega_hat", "deg_s", math.degrees(1.0), 3),
    ("psi_now", "rad_s2", 1.0, 3),
    ("psi_pred", "rad_s2", 1.0, 3),
    ("v_cmd", "V", 1.0, 3),
    ("v_applied", "V", 1.0, 3),
    ("dac_code", "code", 1.0, 3),
    ("p_true", "mm", 1e3, 3),
    ("p_ref", "mm", 1e3, 3),
    ("estimate", "", 1.0, 3),  # columns named in COLUMNS
]
#: groups whose columns are not "<group>_<joint or axis>_<unit>": gpi-predictor's on-line estimates, NaN where the
#: law makes none (the friction's also when only the payload is estimated)
COLUMNS = {"estimate": ("payload_hat_kg", "friction_scale_error_hat", "estimate_at_bound")}
#: the groups the rig knows (the controller knows the others)
PLANT_GROUPS = ("theta_true", "p_true")
#: per-tick timing the nodes stream beside their telemetry (wall clock ``time.time()`` [s]; see delta_hil.app.timing)
PLANT_TIMING = ("lateness_s", "latency_s", "t_feedback", "t_cmd_rx", "t_cmd_read", "missed")
CONTROLLER_TIMING = ("t_feedback_rx", "t_wake", "t_sent")
_WIDTH = {name: w for name, _, _, w in GROUPS}
#: ticks per chunk when a run is read back (16384 rows of both nodes: about 6 MB)
CHUNK_TICKS = 16384


def width(group: str) -> int:
    """Columns of a group: 3 for the telemetry groups, 1 for a timing column."""
    return _WIDTH.get(group, 1)


class TelemetrySource(Protocol):
    """Telemetry of a run, in memory or on disk: read in chunks of ticks, a window, or thinned out for figures."""

    Ts: float

    @property
    def n(self) -> int: ...

    def chunks(self, size: int = CHUNK_TICKS) -> Iterator[Telemetry]: ...

    def window(self, a: int, b: int) -> Telemetry: ...

    def decimated(self, max_rows: int) -> Telemetry: ...


class Telemetry:
    """Per-tick signals in SI units for ticks k0 .. k0 + ticks - 1, in memory (NaN where nothing was recorded)."""

    def __init__(self, ticks: int, Ts: float, k0: int = 0, groups: Sequence[str] = tuple(_WIDTH)) -> None:
        self.ticks, self.Ts, self.k0 = ticks, Ts, k0
        self.t0 = k0 * Ts  # time of the first row [s]
        self.data: dict[str, np.ndarray] = {g: np.full((ticks, width(g)), np.nan) for g in groups}
        self.n = 0

    @property
    def t(self) -> np.ndarray:
        """Simulated time of each recorded row [s]."""
        return self.t0 + np.arange(self.n) * self.Ts

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[name][: self.n]

    def record(self, k: int, signals: Mapping[str, Sequence[float]]) -> None:
        """Row k of the named groups (SI units); the other groups keep what they had."""
        d = self.data
        for name, values in signals.items():
            d[name][k] = values
        if k >= self.n:
            self.n = k + 1

    def _rows(self, idx: np.ndarray | slice, k0: int) -> Telemetry:
        part = Telemetry(0, self.Ts, k0, ())
        part.data = {g: a[: self.n][idx] for g, a in self.data.items()}
        part.ticks = part.n = len(next(iter(part.data.values()))) if part.data else 0
        return part

    def chunks(self, size: int = CHUNK_TICKS) -> Iterator[Telemetry]:
        """Consecutive views of at most ``size`` rows."""
        for a in range(0, self.n, size):
            yield self._rows(slice(a, a + size), self.k0 + a)

    def window(self, a: int, b: int) -> Telemetry:
        """Ticks a .. b-1 (clipped to what was recorded)."""
        lo, hi = max(0, a - self.k0), max(0, min(self.n, b - self.k0))
        return self._rows(slice(lo, max(lo, hi)), self.k0 + lo)

    def decimated(self, max_rows: int) -> Telemetry:
        """Every m-th row, m the smallest step that leaves at most ``max_rows`` (the figures of a long run)."""
        step = max(1, math.ceil(self.n / max_rows))
        part = self._rows(slice(0, None, step), self.k0)
        part.Ts, part.t0 = self.Ts * step, self.t0
        return part

    def merge_rows(self, ticks: np.ndarray, groups: Mapping[str, np.ndarray]) -> None:
        """Fill the groups this telemetry has from rows of a row file (tick numbers, rows per group)."""
        i = ticks - self.k0
        keep = (i >= 0) & (i < self.ticks)
        for g, rows in groups.items():
            if g in self.data:
                self.data[g][i[keep]] = rows[keep]
        if keep.any():
            self.n = max(self.n, int(i[keep].max()) + 1)


def header() -> list[str]:
    """The columns of telemetry.csv (units in the names)."""
    cols = ["t_s"]
    for name, unit, _, w in GROUPS:
        axes = "xyz" if name.startswith("p_") else "123"
        cols += COLUMNS.get(name) or [f"{name}_{axes[j]}_{unit}" for j in range(w)]
    return cols


def write_csv(source: TelemetrySource, path: Path) -> None:
    """Write telemetry.csv (deg, mm, V; t in s), chunk by chunk."""
    with open(path, "w", newline="") as fh:
        cols = header()
        csv.writer(fh).writerow(cols)
        line = ",".join(["%.9g"] * len(cols)) + "\r\n"  # csv's own line end; a number needs no quoting
        for part in source.chunks():
            table = np.column_stack([part.t] + [part[name] * f for name, _, f, _ in GROUPS])
            fh.write("".join([line % row for row in map(tuple, table.tolist())]))


def _header_path(path: Path) -> Path:
    """The column layout beside a row file: plant.rows -> plant.rows.json."""
    return path.with_name(path.name + ".json")


def row_layout(path: Path) -> tuple[list[tuple[str, int]], int]:
    """The (group, width) list of a :class:`RowStream` file and its floats per row (the tick first); OSError or
    ValueError while the file's layout is not written yet."""
    groups = [(g, int(w)) for g, w in json.loads(_header_path(Path(path)).read_text())["groups"]]
    return groups, 1 + sum(w for _, w in groups)


def read_rows(path: Path, start: int = 0, count: int | None = None) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(tick numbers, rows per group) of rows start .. start+count-1 of a :class:`RowStream` file (all by default);
    a torn last row is ignored."""
    groups, cols = row_layout(path)
    with open(path, "rb") as fh:
        fh.seek(start * cols * 8)
        flat = np.fromfile(fh, dtype="<f8", count=-1 if count is None else count * cols)
    rows = flat[: flat.size // cols * cols].reshape(-1, cols)
    out, col = {}, 1
    for g, w in groups:
        out[g] = rows[:, col:col + w]
        col += w
    return rows[:, 0].astype(int), out


class RowStream:
    """A node's per-tick records on disk while it runs: float64 rows (tick, then the groups), through a ring buffer.

    Memory does not grow with the run and disk I/O stays off the tick path:
    :meth:`record` writes into a ring of ``lag + 2 block`` rows; once a row is
    ``lag`` ticks old, blocks of ``block`` rows are copied out of the ring and
    handed to a writer thread, which writes and flushes them. Until then a row
    can still be completed (:meth:`update`: the plant notes a command that
    arrived late for an earlier tick; an answer more than ``lag`` ticks late is
    counted by the plant but its arrival time is not in the row). Rows are
    written in tick order from the first recorded one; a tick that was never
    recorded is a row of NaN. A node killed with SIGKILL loses at most the last
    ``lag + block`` ticks (0.15 s at 1 kHz). The column layout is in
    ``<file>.json`` beside it.
    """

    def __init__(self, path: Path, groups: Sequence[str], Ts: float, lag: int = 100, block: int = 50) -> None:
        self.lag, self.block = lag, block
        self.cols: dict[str, slice] = {}
        col = 1
        for g in groups:
            self.cols[g] = slice(col, col + width(g))
            col += width(g)
        self.cap = lag + 2 * block
        self.ring = np.full((self.cap, col), np.nan)
        _header_path(path).write_text(json.dumps({"groups": [[g, width(g)] for g in groups], "Ts": Ts}))
        self._fh = open(path, "wb")
        self.path = Path(path)
        self.error = ""  # why the file stopped taking rows ("" while it takes them)
        self.rows_lost = 0  # rows dropped after that
        self._start: int | None = None  # first row not yet handed to the writer
        self._end = 0  # one past the last recorded row
        self._queue: queue.SimpleQueue[np.ndarray | None] = queue.SimpleQueue()
        self._writer = threading.Thread(target=self._run, name=f"rows-{path.name}", daemon=True)
        self._writer.start()

    def record(self, k: int, signals: Mapping[str, Sequence[float] | float]) -> None:
        """Row k of the named groups (SI units; rows are recorded in increasing tick order)."""
        if self._start is None:
            self._start = k
        while k - self._start >= self.cap:  # a jump past the ring (ticks skipped): write out what lies between
            self._flush(self._start + self.block)
        row, cols = self.ring[k % self.cap], self.cols
        for name, values in signals.items():
            row[cols[name]] = values
        if k >= self._end:
            self._end = k + 1
            if self._end - self._start >= self.lag + self.block:
                self._flush(self._start + self.block)

    def get(self, k: int, name: str) -> float | None:
        """The first value of group ``name`` in row k, while the row is still in the ring (None once written)."""
        if self._start is None or not self._start <= k < self._start + self.cap:
            return None
        return float(self.ring[k % self.cap, self.cols[name].start])

    def update(self, k: int, name: str, value: float) -> bool:
        """Set a value of an earlier row still in the ring; False when that row was already written."""
        if self._start is None or not self._start <= k < self._end:
            return False
        self.ring[k % self.cap, self.cols[name]] = value
        return True

    def _flush(self, upto: int) -> None:
        assert self._start is not None
        idx = np.arange(self._start, upto) % self.cap
        block = self.ring[idx]  # a copy: the writer owns it
        block[:, 0] = np.arange(self._start, upto)
        self.ring[idx] = np.nan
        self._queue.put(block)
        self._start = upto

    def _run(self) -> None:
        while (block := self._queue.get()) is not None:
            if self.error:  # the file stopped taking rows: the rest is dropped, counted
                self.rows_lost += len(block)
                continue
            follow_main_thread()
            try:
                block.astype("<f8", copy=False).tofile(self._fh)
                self._fh.flush()
            except OSError as exc:  # a full disk: the node goes on, its results say so
                self.error = f"{self.path.name}: {exc.strerror or exc}"
                self.rows_lost += len(block)

    def close(self) -> None:
        """Write what is left, then close the file (a failure is kept in :attr:`error`, not raised)."""
        if self._start is not None and self._end > self._start:
            self._flush(self._end)
        self._queue.put(None)
        self._writer.join()
        try:
            self._fh.close()
        except OSError as exc:
            self.error = self.error or f"{self.path.name}: {exc.strerror or exc}"


class RunRows:
    """The row files of one run (``plant.rows``, ``controller.rows``) joined by tick and read back in chunks.

    ``ticks`` caps the rows read (the ticks the plant ran); files that are missing or torn give NaN rows.
    """

    def __init__(self, paths: Sequence[Path], Ts: float, ticks: int) -> None:
        self.Ts = Ts
        self.files: list[tuple[Path, int, int, list[str]]] = []  # (path, first tick, rows, groups)
        seen = 0
        for path in paths:
            if not (Path(path).exists() and _header_path(Path(path)).exists()):
                continue
            groups, cols = row_layout(path)
            rows = Path(path).stat().st_size // (8 * cols)
            first = read_rows(path, 0, 1)[0]
            if rows and first.size:
                self.files.append((Path(path), int(first[0]), rows, [g for g, _ in groups]))
                seen = max(seen, int(first[0]) + rows)
        self._n = max(0, min(ticks, seen))

    @property
    def n(self) -> int:
        return self._n

    @property
    def groups(self) -> list[str]:
        return list(dict.fromkeys(g for *_, gs in self.files for g in gs))

    def window(self, a: int, b: int) -> Telemetry:
        """Ticks a .. b-1 of every file, joined (clipped to the run)."""
        a, b = max(0, a), min(self.n, b)
        part = Telemetry(max(0, b - a), self.Ts, a, list(dict.fromkeys([*_WIDTH, *self.groups])))
        for path, first, rows, _ in self.files:
            lo, hi = max(0, a - first), min(rows, b - first)
            if hi > lo:
                ticks, groups = read_rows(path, lo, hi - lo)
                part.merge_rows(ticks, groups)
        part.n = part.ticks
        return part

    def chunks(self, size: int = CHUNK_TICKS) -> Iterator[Telemetry]:
        for a in range(0, self.n, size):
            yield self.window(a, a + size)

    def decimated(self, max_rows: int) -> Telemetry:
        step = max(1, math.ceil(self.n / max_rows))
        parts = [{g: a[::step] for g, a in c.data.items()} for c in self.chunks(max(1, CHUNK_TICKS // step) * step)]
        out = Telemetry(0, self.Ts * step, 0, ())
        out.data = {g: np.concatenate([p[g] for p in parts]) for g in parts[0]} if parts else {}
        out.ticks = out.n = len(next(iter(out.data.values()))) if out.data else 0
        return out
