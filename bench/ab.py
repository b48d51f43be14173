"""Lockstep speed of this checkout against another git revision, in interleaved pairs of runs.

    python bench/ab.py REV [--pairs 8] [--duration 15] [--bus loopback] [--bus default] [--out runs/bench-ab]

This host's speed drifts by tens of per cent between minutes, far more than most
changes to the frames' path gain or lose: one run of each, or rounds minutes
apart, do not tell them apart. Here each pair is a lockstep ``delta-hil run``
of REV and one of this checkout on the same bus, back to back, in alternating
order (REV first in odd pairs, this checkout first in even ones), so drift falls
on both sides alike. REV is checked out into a temporary git worktree and its
compiled extensions are built there (``setup.py build_ext --inplace``: about a
minute); both sides run in this interpreter and its environment, each with its
own tree first on ``PYTHONPATH`` (the nodes and the bus process inherit it). A
side's extension that does not build runs interpreted, and the table says so.
Prints a Markdown table: each side's median realtime factor, the median of the
pairs' ratios, and in how many pairs this checkout was the faster.
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from lockstep import lockstep

ROOT = Path(__file__).resolve().parent.parent


def worktree(rev: str, where: Path) -> Path:
    """REV checked out at ``where`` with its extensions built in place."""
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(where), rev], check=True)
    built = subprocess.run([sys.executable, "setup.py", "-q", "build_ext", "--inplace"], cwd=where,
                           capture_output=True, text=True)
    if built.returncode != 0:
        print(f"REV's extensions did not build: it runs interpreted ({built.stderr.strip().splitlines()[-1:]})",
              file=sys.stderr)
    return where


def interpreted(tree: Path, env: dict[str, str]) -> str:
    """Which of a tree's extensions would run interpreted there ('' when none)."""
    code = ("from delta_hil.system.compiled import EXTENSIONS, choose, interpreted\n"
            "[choose(n) for n in EXTENSIONS]\nprint(', '.join(n for n, why in interpreted.items() if why))")
    return subprocess.run([sys.executable, "-P", "-c", code], env=env, capture_output=True, text=True, cwd=tree).stdout.strip()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rev", help="the git revision to compare with (a commit, tag or branch)")
    ap.add_argument("--pairs", type=int, default=8)
    ap.add_argument("--duration", type=float, default=15.0, help="simulated s of each lockstep run")
    ap.add_argument("--bus", action="append", choices=["loopback", "default"], help="default: both")
    ap.add_argument("--out", default="runs/bench-ab")
    args = ap.parse_args()
    buses = args.bus or ["loopback", "default"]
    out = Path(args.out)
    with tempfile.TemporaryDirectory(prefix="delta-hil-ab-") as tmp:
        other = Path(tmp) / "rev"
        try:
            worktree(args.rev, other)
            sides = {"rev": {**os.environ, "PYTHONPATH": str(other)}, "this": {**os.environ, "PYTHONPATH": str(ROOT)}}
            notes = {side: interpreted(other if side == "rev" else ROOT, env) for side, env in sides.items()}
            factors: dict[tuple[str, str], list[float]] = {(s, b): [] for s in sides for b in buses}
            for i in range(args.pairs):
                order = ["rev", "this"] if i % 2 == 0 else ["this", "rev"]
                for bus in buses:
                    for side in order:
                        r = lockstep(bus, args.duration, out / f"{side}-{bus}", env=sides[side])
                        if r["status"] != "completed":
                            sys.exit(f"{side} on {bus}: the run ended {r['status']} (see {out / f'{side}-{bus}'})")
                        factors[(side, bus)].append(r["factor"])
                print(f"pair {i + 1}: " + ", ".join(f"{bus} {factors[('rev', bus)][-1]:.2f}x / {factors[('this', bus)][-1]:.2f}x"
                                                    for bus in buses), file=sys.stderr, flush=True)
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(other)], capture_output=True)
            shutil.rmtree(other, ignore_errors=True)
    print(f"| lockstep, {args.duration:g} s, {args.pairs} interleaved pairs | {args.rev} | this checkout | "
          "this / rev, median of the pairs | this faster |")
    print("|---|---|---|---|---|")
    for bus in buses:
        a, b = np.array(factors[("rev", bus)]), np.array(factors[("this", bus)])
        label = "--bus loopback" if bus == "loopback" else "the default bus (emulated wire)"
        print(f"| {label} | {np.median(a):.2f}x | {np.median(b):.2f}x | {np.median(b / a):.3f} | "
              f"{int((b > a).sum())} of {len(a)} |")
    for side, note in notes.items():
        if note:
            print(f"\n{args.rev if side == 'rev' else 'this checkout'} ran interpreted: {note}")


if __name__ == "__main__":
    main()
