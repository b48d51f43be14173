"""Reference trajectories: the paper's hold / line / circle, a hold, a point-to-point move.

Cartesian references p*(t), p*_dot, p*_ddot are closed-form; joint references
come from inverse kinematics and the Jacobian::

    theta* = IK(p*),  theta*_dot = J^-1 p*_dot,  theta*_ddot = J^-1 (p*_ddot - J_dot theta*_dot)

The line uses the C4-smooth blend s(tau) = tau^5 (126 - 420 tau + 540 tau^2 -
315 tau^3 + 70 tau^4); the circle's angular speed is ramped with the same blend
from rest to 2 pi / period, then stays constant until the end of the run.
The paper's line ends where the circle starts: (radius, 0, z_start).
"""
from __future__ import annotations

import math
import queue
import threading
import weakref
from collections.abc import Callable, Hashable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from delta_hil.model.kinematics import Geometry, solve3
from delta_hil.model.params import RobotParams, TrajectoryParams
from delta_hil.system.rt import follow_main_thread

__all__ = ["blend", "blend_many", "CartesianPath", "JointReference", "ReferenceTable"]

Triple = tuple[float, float, float]
#: extra columns per reference row, computed with the rows: (theta*, theta*_dot, theta*_ddot, p*) (n, 3) -> (n, m)
Columns = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]

# s(tau) and its integral and derivatives, as power-series coefficients (ascending powers)
_S_ARR = np.array([0, 0, 0, 0, 0, 126, -420, 540, -315, 70], dtype=float)
_S = _S_ARR.tolist()
_S_INT = np.concatenate([[0.0], _S_ARR / np.arange(1, 11)]).tolist()
_S_D1 = np.polynomial.polynomial.polyder(_S_ARR).tolist()
_S_D2 = np.polynomial.polynomial.polyder(_S_ARR, 2).tolist()


def blend_many(tau: np.ndarray, order: int = 0) -> np.ndarray:
    """:func:`blend` of many tau at once."""
    coeffs = {0: _S, -1: _S_INT, 1: _S_D1, 2: _S_D2}[order]
    inside = np.polynomial.polynomial.polyval(np.clip(tau, 0.0, 1.0), coeffs)
    after = {0: np.ones_like(tau), -1: 0.5 + (tau - 1.0), 1: np.zeros_like(tau), 2: np.zeros_like(tau)}[order]
    return np.where(tau <= 0.0, 0.0, np.where(tau >= 1.0, after, inside))


def blend(tau: float, order: int = 0) -> float:
    """The C4 blend s(tau) on [0, 1] (order 0), its integral (order -1) or derivatives (1, 2)."""
    coeffs = {0: _S, -1: _S_INT, 1: _S_D1, 2: _S_D2}[order]
    if tau <= 0.0:
        return 0.0
    if tau >= 1.0:
        return {0: 1.0, -1: 0.5 + (tau - 1.0), 1: 0.0, 2: 0.0}[order]
    acc = 0.0
    for c in coeffs[::-1]:  # Horner, plain floats (called per tick when the table is built)
        acc = acc * tau + c
    return acc


@dataclass(frozen=True)
class CartesianPath:
    """Platform reference p*(t) [m] with closed-form derivatives."""

    params: TrajectoryParams

    @property
    def circle_start_s(self) -> float:
        """Time at which the circle's ramp starts [s] (paper kind)."""
        return self.params.hold_s + self.params.line_s

    @property
    def constant_speed_s(self) -> float:
        """Time from which the reference moves at constant speed on the circle [s] (paper kind)."""
        return self.params.constant_speed_s

    @property
    def default_duration_s(self) -> float:
        """Duration that covers the whole planned experiment [s]."""
        return self.params.default_duration_s

    @property
    def repeats_s(self) -> tuple[float, float]:
        """(t0, period) [s]: from t0 on the path repeats itself with this period (0: it stays where it is).

        The paper's circle is periodic once at constant speed; the hold and the point-to-point move rest at their
        end. Checking the path on [0, t0 + period] checks it for a run of any length."""
        tp = self.params
        if tp.kind == "paper":
            return self.constant_speed_s, tp.period_s
        return (tp.hold_s + tp.line_s if tp.kind == "point" else 0.0), 0.0

    def line_end(self) -> np.ndarray:
        tp = self.params
        return np.array([tp.radius_m, 0.0, tp.start_m[2]]) if tp.kind == "paper" else np.array(tp.target_m)

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """p*, p*_dot, p*_ddot at time t [s]."""
        tp = self.params
        start = np.array(tp.start_m)
        zero = np.zeros(3)
        if tp.kind == "hold" or t <= tp.hold_s:
            return start, zero, zero
        if t <= self.circle_start_s or tp.kind == "point":
            tau = (t - tp.hold_s) / tp.line_s
            d = self.line_end() - start
            return start + d * blend(tau), d * blend(tau, 1) / tp.line_s, d * blend(tau, 2) / tp.line_s**2
        Omega = 2.0 * math.pi / tp.period_s
        tau = (t - self.circle_start_s) / tp.ramp_s
        phi = Omega * tp.ramp_s * blend(tau, -1)
        phid = Omega * blend(tau)
        phidd = Omega * blend(tau, 1) / tp.ramp_s
        R, c, s = tp.radius_m, math.cos(phi), math.sin(phi)
        p = np.array([R * c, R * s, tp.start_m[2]])
        pd = np.array([-R * s * phid, R * c * phid, 0.0])
        pdd = np.array([-R * s * phidd - R * c * phid**2, R * c * phidd - R * s * phid**2, 0.0])
        return p, pd, pdd


    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`__call__` at many times at once: p*, p*_dot, p*_ddot as (n, 3) arrays."""
        tp = self.params
        n = len(t)
        start = np.array(tp.start_m, dtype=float)
        p, pd, pdd = np.tile(start, (n, 1)), np.zeros((n, 3)), np.zeros((n, 3))
        if tp.kind == "hold":
            return p, pd, pdd
        line = (t > tp.hold_s) & ((t <= self.circle_start_s) | (tp.kind == "point"))
        tau = (t[line] - tp.hold_s) / tp.line_s
        d = self.line_end() - start
        p[line] = start + d * blend_many(tau)[:, None]
        pd[line] = d * (blend_many(tau, 1) / tp.line_s)[:, None]
        pdd[line] = d * (blend_many(tau, 2) / tp.line_s**2)[:, None]
        circle = (t > tp.hold_s) & ~line
        if circle.any():
            Omega = 2.0 * math.pi / tp.period_s
            tau = (t[circle] - self.circle_start_s) / tp.ramp_s
            phi = Omega * tp.ramp_s * blend_many(tau, -1)
            phid = Omega * blend_many(tau)
            phidd = Omega * blend_many(tau, 1) / tp.ramp_s
            R, c, s = tp.radius_m, np.cos(phi), np.sin(phi)
            p[circle] = np.column_stack([R * c, R * s, np.full_like(c, tp.start_m[2])])
            pd[circle] = np.column_stack([-R * s * phid, R * c * phid, np.zeros_like(c)])
            pdd[circle] = np.column_stack([-R * s * phidd - R * c * phid**2, R * c * phidd - R * s * phid**2, np.zeros_like(c)])
        return p, pd, pdd


class JointReference:
    """theta*, theta*_dot, theta*_ddot of a Cartesian path through IK and the Jacobian."""

    def __init__(self, path: CartesianPath, robot: RobotParams | None = None) -> None:
        self.path = path
        self.geometry = Geometry(robot)

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(theta*, theta*_dot, theta*_ddot, p*) at time t."""
        p, pd, pdd = self.path(t)
        g = self.geometry
        th = g.ik(p)
        J, _, _ = g.velocity_terms(th, (0.0, 0.0, 0.0), p)
        thd = solve3(J, pd)
        _, _, jdw = g.velocity_terms(th, thd, p)
        thdd = solve3(J, pdd - np.array(jdw))
        return np.array(th), np.array(thd), np.array(thdd), p

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`__call__` at many times at once, as (n, 3) arrays (the reference table: 50x faster than per tick)."""
        p, pd, pdd = self.path.sample(t)
        th = self.geometry.ik_many(p)
        thd, thdd = self.geometry.joint_rates_many(th, p, pd, pdd)
        return th, thd, thdd, p


class Rows(NamedTuple):
    """Reference rows as arrays: theta*, theta*_dot, theta*_ddot, p* (n, 3) [rad, rad/s, rad/s^2, m] and the table's
    columns (n, m), or None."""

    theta: np.ndarray
    rate: np.ndarray
    accel: np.ndarray
    p: np.ndarray
    columns: np.ndarray | None


class ReferenceTable:
    """The joint references per tick, sampled ahead in chunks (the 1 ms path only looks rows up).

    Row k holds the reference at t = k Ts; rows past ``ticks`` repeat the last
    one. Memory does not grow with the run: a chunk of ``chunk`` rows is
    sampled (vectorised, :meth:`JointReference.sample`) by a worker thread
    while the loop is still in the chunk before, and chunks behind the loop are
    dropped. A chunk is kept as arrays (the worker runs numpy only, so it holds
    the interpreter little while the tick thread runs) and a row becomes float
    tuples when it is read. The rows are those of one vectorised sample of the
    chunk's times (in batches of :attr:`BATCH`), and the same every time:
    rounding may differ from a whole-run sample in the last bits, as batched
    solves round by batch. A row
    whose chunk is not ready yet is sampled on the spot and counted in
    :attr:`waits` (it costs that tick about a millisecond). The default chunk
    (16384 ticks, about 16 s) holds the paper's whole experiment: the worker
    only works during a run longer than that.

    ``columns`` (optional, :data:`Columns`) adds what a law derives from the
    reference alone (an input map along it, say) to every row, computed with
    the chunk in the same vectorised way and read with :meth:`columns`; with
    ``columns_key`` (a hashable value that fixes what the columns are: the law
    and its configuration) they are kept with the rows for the next table. The
    last ``keep`` rows read are kept as floats (a law that reads tick k + d
    and later k + 1 needs d + 2).
    """

    def __init__(self, ref: JointReference, Ts: float, ticks: int, chunk: int = 16384,
                 columns: Columns | None = None, keep: int = 4, columns_key: Hashable | None = None) -> None:
        self.ref, self.Ts, self.ticks, self.chunk = ref, Ts, max(1, ticks), chunk
        self._columns, self._keep, self._columns_key = columns, max(1, keep), columns_key
        self.waits = 0
        self._chunks: dict[int, tuple[np.ndarray, ...]] = {}
        self._current = -1  # the chunk the loop reads now
        self._lock = threading.Lock()
        self._wanted: queue.SimpleQueue[int] = queue.SimpleQueue()
        self._fill(0)
        self._worker: threading.Thread | None = None  # started when a run needs a second chunk
        self._rows: dict[int, tuple[Any, Any]] = {}  # the last ``keep`` rows read, as (row, columns): a law reads ahead

    def __len__(self) -> int:
        return self.ticks

    #: rows sampled in one vectorised call: its temporaries (about 1.3 kB a row) stay a few MB whatever the chunk
    BATCH = 2048

    def sample(self, a: int, b: int, columns: bool = False) -> tuple[np.ndarray, ...]:
        """Rows a..b-1 as (n, 3) arrays theta*, theta*_dot, theta*_ddot [rad, /s, /s^2] and p* [m] (rows past the
        table repeat its last one; read-only), with ``columns`` the table's columns (n, m) after them, sampled
        :attr:`BATCH` rows at a time. The rows are kept for the next table of the same path, robot and sample
        time in this process (:data:`_SAMPLED`: a sweep's runs share them)."""
        key = (self.ref.path.params, self.ref.geometry.robot, self.Ts, a, b, self.ticks)

        def rows_now() -> tuple[np.ndarray, ...]:
            k = np.minimum(np.arange(a, b), self.ticks - 1)
            parts = [self.ref.sample(k[i:i + self.BATCH] * self.Ts) for i in range(0, max(1, len(k)), self.BATCH)]
            return tuple(np.concatenate([p[j] for p in parts]) for j in range(4))
        rows = _cached(key, rows_now)
        if not (columns and self._columns):
            return rows
        fn = self._columns

        def columns_now() -> tuple[np.ndarray, ...]:
            return (np.concatenate([fn(*(r[i:i + self.BATCH] for r in rows)) for i in range(0, max(1, len(rows[0])), self.BATCH)]),)
        cols = columns_now() if self._columns_key is None else _cached((*key, self._columns_key), columns_now)
        return (*rows, cols[0])

    def _fill(self, c: int) -> None:
        arrays = self.sample(c * self.chunk, min(self.ticks, (c + 1) * self.chunk), columns=True)
        with self._lock:
            if c >= self._current - 1:  # a worker that finished after the loop passed chunk c keeps nothing behind it
                self._chunks[c] = arrays

    def _arrays(self, c: int) -> tuple[np.ndarray, ...]:
        if c != self._current:  # the loop entered chunk c: drop what is behind it, ask for the next one
            self._current = c
            with self._lock:
                for old in [i for i in self._chunks if i < c - 1]:
                    del self._chunks[old]
            if (c + 1) * self.chunk < self.ticks:
                if self._worker is None:
                    self._worker = threading.Thread(target=_sample_ahead, args=(weakref.ref(self), self._wanted),
                                                    name="reference", daemon=True)
                    self._worker.start()
                self._wanted.put(c + 1)
        arrays = self._chunks.get(c)
        if arrays is None:
            self.waits += 1
            self._fill(c)
            arrays = self._chunks[c]
        return arrays

    def _read(self, k: int) -> tuple[Any, Any]:
        k = k if k < self.ticks else self.ticks - 1
        hit = self._rows.get(k)
        if hit is not None:
            return hit
        c = k // self.chunk
        arrays = self._arrays(c)
        i = k - c * self.chunk
        th, thd, thdd, p = arrays[:4]
        hit = ((tuple(th[i].tolist()), tuple(thd[i].tolist()), tuple(thdd[i].tolist()), tuple(p[i].tolist())),
               arrays[4][i].tolist() if len(arrays) > 4 else None)
        if len(self._rows) >= self._keep:
            del self._rows[next(iter(self._rows))]  # the oldest read
        self._rows[k] = hit
        return hit

    def whole(self) -> Rows | None:
        """Every row of a table that is one chunk (a run up to :attr:`chunk` ticks), as writable copies; None for a
        longer table."""
        if self.ticks > self.chunk:
            return None
        arrays = self._arrays(0)
        th, rate, accel, p = (np.array(a) for a in arrays[:4])
        return Rows(th, rate, accel, p, np.array(arrays[4]) if len(arrays) > 4 else None)

    def row(self, k: int) -> tuple[Triple, Triple, Triple, Triple]:
        """(theta*, theta*_dot, theta*_ddot, p*) at tick k as float tuples [rad, rad/s, rad/s^2, m]."""
        return self._read(k)[0]

    def columns(self, k: int) -> list[float]:
        """The table's extra columns at tick k (plain floats; the caller must not change them)."""
        cols = self._read(k)[1]
        if cols is None:
            raise ValueError("this reference table has no columns (ReferenceTable(..., columns=...))")
        return cols


#: sampled reference rows by (trajectory, robot, sample time, rows, table length), and their columns by that and the
#: table's columns_key, the last few (about 1.5 MB each)
_SAMPLED: dict[tuple, tuple[np.ndarray, ...]] = {}
_SAMPLED_KEEP = 8
_SAMPLED_LOCK = threading.Lock()


def _cached(key: tuple, compute: Callable[[], tuple[np.ndarray, ...]]) -> tuple[np.ndarray, ...]:
    """The arrays :data:`_SAMPLED` holds for ``key``, else ``compute()``'s, kept there read-only (the last few)."""
    with _SAMPLED_LOCK:
        arrays = _SAMPLED.get(key)
    if arrays is None:
        arrays = compute()
        for arr in arrays:
            arr.flags.writeable = False
        with _SAMPLED_LOCK:
            _SAMPLED[key] = arrays
            while len(_SAMPLED) > _SAMPLED_KEEP:
                del _SAMPLED[next(iter(_SAMPLED))]
    return arrays


def _sample_ahead(table: weakref.ref[ReferenceTable], wanted: queue.SimpleQueue[int]) -> None:
    """The worker of a :class:`ReferenceTable`: samples the chunks it is asked for; ends with the table."""
    while True:
        try:
            c = wanted.get(timeout=1.0)
        except queue.Empty:
            if table() is None:
                return
            continue
        t = table()
        if t is None:
            return
        follow_main_thread()  # normal priority, on the tick thread's CPU (see delta_hil.system.rt)
        if c not in t._chunks:
            t._fill(c)
        del t
