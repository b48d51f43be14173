"""Soak: a long HIL run whose processes must not grow, and which must lose nothing.

    python bench/soak.py [--duration 3600] [--mode realtime] [--every 10] [--out runs/soak]

Runs ``delta-hil run`` (the launcher and its two nodes) for ``--duration``
simulated seconds and samples each process's resident memory (``VmRSS`` from
``/proc``) every ``--every`` seconds. Prints per process the RSS after
start-up, at the end and the peak, the growth per hour fitted over the run's
second half, and the checks: the run completed, every tick is in
``telemetry.csv``, the row files hold every tick, and the peak of each
process stays under ``--limit-mb`` (200). The in-process ``sim`` of the same
length is the speed baseline printed beside the run's real-time factor.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from delta_hil.runtime.telemetry import RunRows

__all__ = ["rss_mb", "soak"]


def _children(pid: int) -> list[int]:
    try:
        return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def rss_mb(pid: int) -> float | None:
    """Resident memory of a process [MB] (None once it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


def _name(pid: int) -> str:
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return str(pid)
    for module in (b"plant_emulator", b"controller"):
        if module in cmd:
            return "plant" if module == b"plant_emulator" else "controller"
    return str(pid)


def soak(duration: float, out: Path, mode: str = "realtime", every: float = 10.0, extra: list[str] | None = None) -> dict:
    """Run one HIL experiment of ``duration`` s and sample the RSS of the launcher and both nodes; returns the samples
    ({process: [(wall s, MB), ...]}), the launcher's exit status and the report."""
    cmd = [sys.executable, "-m", "delta_hil", "run", "--duration", str(duration), "--mode", mode, "--out", str(out),
           "--no-plots", *(extra or [])]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    samples: dict[str, list[tuple[float, float]]] = {"launcher": []}
    while proc.poll() is None:
        now = time.perf_counter() - t0
        for pid, name in [(proc.pid, "launcher"), *((c, _name(c)) for c in _children(proc.pid))]:
            mb = rss_mb(pid)
            if mb is not None and name in ("launcher", "plant", "controller"):
                samples.setdefault(name, []).append((now, mb))
        time.sleep(min(every, 1.0) if now < 5.0 else every)  # dense while the processes start
    err = proc.stderr.read() if proc.stderr else ""
    report = json.loads((out / "report.json").read_text()) if (out / "report.json").exists() else {}
    return {"samples": samples, "exit": proc.returncode, "stderr": err.strip(), "report": report,
            "wall_s": time.perf_counter() - t0}


def growth_mb_per_h(points: list[tuple[float, float]]) -> float:
    """Least-squares slope of RSS over the second half of the samples [MB/h] (0 with fewer than 4)."""
    half = points[len(points) // 2:]
    if len(half) < 4:
        return 0.0
    t, mb = np.array(half).T
    return float(np.polyfit(t / 3600.0, mb, 1)[0])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=3600.0)
    ap.add_argument("--mode", default="realtime", choices=("realtime", "lockstep"))
    ap.add_argument("--every", type=float, default=10.0, help="seconds between RSS samples")
    ap.add_argument("--limit-mb", type=float, default=200.0)
    ap.add_argument("--out", default="runs/soak")
    args = ap.parse_args()
    out = Path(args.out)
    got = soak(args.duration, out, args.mode, args.every, ["--overwrite"])
    r = got["report"]
    (out / "soak.json").write_text(json.dumps({k: got[k] for k in ("samples", "exit", "wall_s")}))
    ticks = int(round(args.duration / 1e-3))
    csv_rows = sum(1 for _ in open(out / "telemetry.csv")) - 1 if (out / "telemetry.csv").exists() else 0
    rows = RunRows([out / "controller.rows", out / "plant.rows"], 1e-3, ticks)
    per_file = {p.name: (RunRows([p], 1e-3, ticks).n) for p in (out / "controller.rows", out / "plant.rows")}
    print(f"soak: {args.mode}, {args.duration:g} s simulated in {got['wall_s']:.0f} s wall, status {r.get('status')}, "
          f"exit {got['exit']}")
    print("| process | RSS after start-up [MB] | at the end [MB] | peak [MB] | growth, 2nd half [MB/h] |")
    print("|---|---|---|---|---|")
    ok = True
    for name in ("launcher", "plant", "controller"):
        pts = got["samples"].get(name, [])
        if not pts:
            print(f"| {name} | - | - | - | - |")
            ok = False
            continue
        after = next((mb for t, mb in pts if t >= 5.0), pts[-1][1])
        peak = max(mb for _, mb in pts)
        ok &= peak < args.limit_mb
        print(f"| {name} | {after:.1f} | {pts[-1][1]:.1f} | {peak:.1f} | {growth_mb_per_h(pts):+.1f} |")
    t = r.get("timing", {})
    print(f"ticks: planned {ticks}, report {r.get('ticks')}, telemetry.csv {csv_rows}, rows joined {rows.n}, "
          f"per file {per_file}")
    print(f"missed commands {t.get('missed_commands')}, realtime factor {t.get('realtime_factor')}, "
          f"tick lateness {t.get('tick_lateness_us')}")
    ok &= r.get("status") == "completed" and csv_rows == ticks and all(v == ticks for v in per_file.values())
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
