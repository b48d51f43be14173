"""A sweep's results: ``results.csv`` read and appended row by row, its fingerprint, Parquet, the printed tables."""
from __future__ import annotations

import csv
import hashlib
import json
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from delta_hil.model.params import dump_config

from .spec import SweepError, SweepSpec


class Results:
    """``DIR/results.csv``: read what is there (a torn last line dropped), then append a row per finished run."""

    def __init__(self, folder: Path, spec: SweepSpec, points: list[dict[str, Any]] | None = None) -> None:
        self.path, self.columns = folder / "results.csv", spec.columns
        self.rows: list[dict[str, str]] = []
        self.redone: Counter[str] = Counter()  # rows of the file that are run again, by why
        if self.path.exists():
            with self.path.open(newline="") as f:
                reader = csv.DictReader(f)
                if reader.fieldnames != self.columns:
                    raise SweepError(f"{self.path} has other columns than this spec's: a different sweep; "
                                     "use another --out")
                rows = [r for r in reader if None not in r.values() and None not in r and r["status"]]
            self.rows = self._checked(rows, spec, points if points is not None else spec.points())
        with self.path.open("w", newline="") as f:  # rewritten whole: a run cut short mid-line leaves nothing behind
            w = csv.DictWriter(f, self.columns)
            w.writeheader()
            w.writerows(self.rows)
        self.done = {(int(r["point"]), int(r["repeat"])) for r in self.rows}
        self._file = self.path.open("a", newline="")
        self._writer = csv.DictWriter(self._file, self.columns)

    def _checked(self, rows: list[dict[str, str]], spec: SweepSpec, points: list[dict[str, Any]]) -> list[dict[str, str]]:
        """The rows that belong to this spec's runs, once each (a hand-edited or corrupted file's others are run
        again, counted in :attr:`redone`)."""
        kept: dict[tuple[int, int], dict[str, str]] = {}
        for r in rows:
            try:
                key = (int(r["point"]), int(r["repeat"]))
            except ValueError:
                self.redone["a point or repeat that is not a whole number"] += 1
                continue
            if not (0 <= key[0] < len(points) and 0 <= key[1] < spec.repeat):
                self.redone["a point the spec does not have"] += 1
            elif key in kept:
                self.redone["a run listed twice"] += 1
                del kept[key]  # which of the two is right cannot be told: both are run again
            elif any(r.get(a.name) != _cell(json.dumps(v) if isinstance(v, (list, dict)) else v)
                     for a, v in ((a, points[key[0]][a.name]) for a in spec.axes)):
                self.redone["axis values other than the spec's point"] += 1
            else:
                kept[key] = r
        return list(kept.values())

    def add(self, row: dict[str, Any]) -> None:
        """One finished run, on disk at once."""
        out = {k: _cell(row.get(k)) for k in self.columns}
        self._writer.writerow(out)
        self._file.flush()
        self.rows.append(out)

    def close(self) -> None:
        """Closed, the rows in point order (they are written in the order runs end)."""
        self._file.close()
        self.rows.sort(key=lambda r: (int(r["point"]), int(r["repeat"])))
        tmp = self.path.with_suffix(".csv.tmp")
        with tmp.open("w", newline="") as f:
            w = csv.DictWriter(f, self.columns)
            w.writeheader()
            w.writerows(self.rows)
        tmp.replace(self.path)  # atomic: a crash here leaves the unsorted file, never half of one


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)  # exact: a figure read back is the figure written
    if isinstance(v, (list, tuple, dict)):
        return json.dumps(v)
    return str(v)


def fingerprint(spec: SweepSpec) -> str:
    """What makes two sweeps the same: the spec's text and the configurations it loaded."""
    h = hashlib.sha256(spec.text.encode())
    h.update(dump_config(spec.base).encode())
    h.update(json.dumps(spec.base_overlay, sort_keys=True).encode())
    return h.hexdigest()



def format_summary(rows: list[dict[str, str]], spec: SweepSpec) -> str:
    """Per kept figure over the completed runs: p5, median, p95 and max (a Markdown table), and the statuses."""
    done = [r for r in rows if r["status"] == "completed"]
    statuses = ", ".join(f"{n} {s}" for s, n in sorted(Counter(r["status"] for r in rows).items()))
    lines = ["| figure | runs | p5 | median | p95 | max |", "|---|---|---|---|---|---|"]
    for f in spec.figures:
        v = np.array([float(r[f]) for r in done if r[f] != ""])
        if v.size:
            p5, p50, p95 = np.percentile(v, [5, 50, 95])
            lines.append(f"| {f} | {v.size} | {p5:.4g} | {p50:.4g} | {p95:.4g} | {v.max():.4g} |")
    return "\n".join(lines) + f"\n\n{len(rows)} runs: {statuses}"


def format_table(rows: list[dict[str, str]], spec: SweepSpec) -> str:
    """The spec's Markdown table (``[sweep.table]``): rows by the row axes, a column per value of the column
    axis, the figure in its format (the status where a run did not complete; the mean where several runs share a
    cell, with their count; ", sat N %" where more than 1 % of a run's ticks saturated the rails)."""
    t = spec.table
    if not t:
        return ""
    col_values = list(dict.fromkeys(r[t["columns"]] for r in rows))
    cells: dict[tuple, dict[str, list[dict]]] = {}
    for r in rows:
        cells.setdefault(tuple(r[a] for a in t["rows"]), {}).setdefault(r[t["columns"]], []).append(r)
    head = [*t["rows"], *(f"{t['columns']} = {v}" for v in col_values)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for key, by_col in cells.items():
        out = []
        for v in col_values:
            runs = by_col.get(v, [])
            done = [float(r[t["figure"]]) for r in runs if r["status"] == "completed" and r[t["figure"]] != ""]
            if not runs:
                out.append("")
            elif len(done) == len(runs):
                mean = sum(done) / len(done)
                sat = max((float(r["saturated_fraction"]) for r in runs if r.get("saturated_fraction")), default=0.0)
                out.append(t["format"].format(mean) + (f" (n = {len(done)})" if len(done) > 1 else "")
                           + (f", sat {100 * sat:.0f} %" if sat > 0.01 else ""))
            else:
                bad = next(r for r in runs if r["status"] != "completed")
                at = f" at {float(bad['ended_at_s']):.2f} s" if bad["ended_at_s"] else ""
                out.append(f"{bad['status']}{at}" + (f" ({len(runs) - len(done)} of {len(runs)})" if len(runs) > 1 else ""))
        lines.append("| " + " | ".join([*key, *out]) + " |")
    return "\n".join(lines)

