"""The telemetry schema both nodes write: per-tick signal groups, the row files they stream, reading them back.

Each node records only the groups it knows (the plant its true state, the
controller its view); :meth:`Telemetry.merge` joins the row files of both.
Values are SI inside; ``write_csv`` converts to the units in the column names.
"""
from __future__ import annotations

import csv
import json
import math
import queue
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["Telemetry", "RowStream", "read_rows", "GROUPS"]

# column groups: (name, unit, SI-to-unit factor, width)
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
]


@dataclass
class Telemetry:
    """Per-tick signals in SI units, preallocated; ``columns()`` converts to the CSV's units."""

    ticks: int
    Ts: float
    data: dict[str, np.ndarray] = field(init=False)
    n: int = 0

    def __post_init__(self) -> None:
        self.data = {name: np.full((self.ticks, w), np.nan) for name, _, _, w in GROUPS}

    @property
    def t(self) -> np.ndarray:
        return np.arange(self.n) * self.Ts

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[name][: self.n]

    #: the groups the rig knows (the controller knows the others)
    PLANT_GROUPS = ("theta_true", "p_true")

    def record(self, k: int, signals: Mapping[str, Sequence[float]]) -> None:
        """Row k of the named groups (SI units); the other groups keep what they had."""
        d = self.data
        for name, values in signals.items():
            d[name][k] = values
        if k >= self.n:
            self.n = k + 1

    def stream(self, path: Path, groups: tuple[str, ...], flush_every: int = 100) -> RowStream:
        """Append these groups' rows to ``path`` as they are recorded (see :class:`RowStream`)."""
        return RowStream(self, path, groups, flush_every)

    def merge(self, path: Path) -> None:
        """Fill groups from a file written by :class:`RowStream` (see :func:`read_rows`)."""
        ticks, groups = read_rows(path)
        keep = (ticks >= 0) & (ticks < self.ticks)
        for g, rows in groups.items():
            if g in self.data:
                self.data[g][ticks[keep]] = rows[keep]
        if keep.any():
            self.n = max(self.n, int(ticks[keep].max()) + 1)

    def header(self) -> list[str]:
        cols = ["t_s"]
        for name, unit, _, w in GROUPS:
            axes = "xyz" if name.startswith("p_") else "123"
            cols += [f"{name}_{axes[j]}_{unit}" for j in range(w)]
        return cols

    def write_csv(self, path: Path) -> None:
        """Write telemetry.csv (deg, mm, V; t in s)."""
        table = np.column_stack([self.t] + [self[name] * f for name, _, f, _ in GROUPS])
        with open(path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(self.header())
            w.writerows((f"{v:.9g}" for v in row) for row in table)


def _header(path: Path) -> Path:
    """The column layout beside a row file: plant.rows -> plant.rows.json."""
    return path.with_name(path.name + ".json")


def read_rows(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(tick numbers, rows per group) of a :class:`RowStream` file; a torn last row is ignored."""
    header = json.loads(_header(Path(path)).read_text())
    width = 1 + sum(w for _, w in header["groups"])
    flat = np.fromfile(path, dtype="<f8")
    rows = flat[: flat.size // width * width].reshape(-1, width)
    out, col = {}, 1
    for g, w in header["groups"]:
        out[g] = rows[:, col:col + w]
        col += w
    return rows[:, 0].astype(int), out


class RowStream:
    """A node's telemetry on disk while it runs: float64 rows (tick, then the groups).

    Disk I/O stays off the tick path: :meth:`write` only notes how far the rows
    are recorded and, every ``flush_every`` ticks, hands that range to a writer
    thread, which copies the rows out of the telemetry arrays, writes and
    flushes them. A node killed with SIGKILL loses at most the last
    ``flush_every`` ticks (plus what the writer had not flushed yet). Rows are
    written in tick order from the first recorded one; a tick that was never
    recorded is a row of NaN. The column layout is in ``<file>.json`` beside it.
    """

    def __init__(self, tel: Telemetry, path: Path, groups: tuple[str, ...], flush_every: int) -> None:
        self.tel, self.groups, self.flush_every = tel, groups, flush_every
        _header(path).write_text(json.dumps({"groups": [[g, tel.data[g].shape[1]] for g in groups],
                                                         "Ts": tel.Ts}))
        self._fh = open(path, "wb")
        self._start: int | None = None  # first row not yet handed to the writer
        self._end = 0  # one past the last recorded row
        self._queue: queue.SimpleQueue[tuple[int, int] | None] = queue.SimpleQueue()
        self._writer = threading.Thread(target=self._run, name=f"rows-{path.name}", daemon=True)
        self._writer.start()

    def write(self, k: int) -> None:
        """Row k is recorded (rows are recorded in increasing tick order)."""
        if self._start is None:
            self._start = k
        self._end = k + 1
        if self._end - self._start >= self.flush_every:
            self._queue.put((self._start, self._end))
            self._start = self._end

    def _run(self) -> None:
        while (job := self._queue.get()) is not None:
            a, b = job
            block = np.column_stack([np.arange(a, b, dtype="<f8")] + [self.tel.data[g][a:b] for g in self.groups])
            block.astype("<f8").tofile(self._fh)
            self._fh.flush()

    def close(self) -> None:
        """Write what is left, then close the file."""
        if self._start is not None and self._end > self._start:
            self._queue.put((self._start, self._end))
        self._queue.put(None)
        self._writer.join()
        self._fh.close()
