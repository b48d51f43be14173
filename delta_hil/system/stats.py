"""Distributions of durations that do not grow with the number of samples."""
from __future__ import annotations

import math

import numpy as np

__all__ = ["Distribution"]


class Distribution:
    """Durations [s] in logarithmic bins of 0.1 % from 0.1 us to 100 s, with the exact count, minimum and maximum.

    Memory does not grow with the samples; a percentile is the geometric centre of its bin, within 0.05 % of the
    exact order statistic (values at or below 0.1 us share the first bin).
    """

    LO, HI, RATIO = 1e-7, 100.0, 1.001
    BLOCK = 4096  #: values :meth:`push` gathers before binning them in one numpy call

    def __init__(self) -> None:
        self.bins = int(math.ceil(math.log(self.HI / self.LO) / math.log(self.RATIO))) + 1
        self.counts = np.zeros(self.bins, dtype=np.int64)
        self.n, self.min, self.max = 0, math.inf, -math.inf
        self._pending: list[float] = []

    def push(self, x: float) -> None:
        """Count one value [s], cheaply: it waits with up to BLOCK others and they are binned together (``n``,
        ``min`` and ``max`` count it after :meth:`flush`; the percentiles flush first)."""
        self._pending.append(x)
        if len(self._pending) >= self.BLOCK:
            self.flush()

    def flush(self) -> None:
        """Bin the values :meth:`push` gathered."""
        if self._pending:
            block, self._pending = self._pending, []
            self.add(np.array(block))

    def add(self, x: np.ndarray) -> None:
        """Count the finite values of x [s]."""
        x = np.asarray(x, dtype=float)
        x = x[np.isfinite(x)]
        if not x.size:
            return
        self.n += x.size
        self.min, self.max = min(self.min, float(x.min())), max(self.max, float(x.max()))
        idx = np.floor(np.log(np.maximum(x, self.LO) / self.LO) / math.log(self.RATIO)).astype(np.int64)
        self.counts += np.bincount(np.clip(idx, 0, self.bins - 1), minlength=self.bins)

    def percentile(self, q: float) -> float:
        """The q-th percentile [s] (q in 0..100), clipped to the exact minimum and maximum."""
        self.flush()
        rank = min(self.n - 1, max(0, int(math.ceil(q / 100.0 * self.n)) - 1))
        i = int(np.searchsorted(np.cumsum(self.counts), rank, side="right"))
        if i == 0:  # the first bin holds everything at or below LO: its smallest value is the exact minimum
            return self.min
        centre = self.LO * self.RATIO ** (i + 0.5)
        return min(self.max, max(self.min, centre))

    def summary_us(self) -> dict[str, float] | None:
        """p50, p99 and max in us (None without samples)."""
        self.flush()
        if not self.n:
            return None
        return {"p50": round(self.percentile(50) * 1e6, 1), "p99": round(self.percentile(99) * 1e6, 1),
                "max": round(self.max * 1e6, 1)}
