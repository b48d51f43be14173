"""Does the live page slow the 1 kHz loop? Real-time runs with and without a page open, interleaved, same sitting.

    python bench/live.py [--duration 15] [--pairs 3] [--mode realtime|lockstep] [--out runs/bench-live]

First the machine's bare 1 kHz loop for one run's length (``bench/hil.py``'s), then pairs of one real-time run
without ``--live`` and one with ``--live`` and a headless Chromium (Debian's, driven by Playwright) showing the page
for the whole run, in alternating order. Prints per run the status, the missed
commands, the plant's tick lateness p99 and the feedback-to-command p50 / p99, then the medians of each kind and
their ratio. The baseline is the runs without a page in the same sitting: this 2-core VM's figures move by a factor
of 1.5 between sittings.
"""
from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from hil import bare_loop  # noqa: E402  (the bare 1 kHz loop of bench/hil.py: the machine's own stalls meanwhile)

CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]
URL = re.compile(r"(http://127\.0\.0\.1:\d+/\?token=[\w-]+)")
RUN = "import sys; from delta_hil.app.cli import main; sys.exit(main())"


def one_run(duration: float, out: Path, live: bool, mode: str) -> dict:
    """One run; with ``live``, a browser shows its page until the run ends. Returns its report."""
    argv = [sys.executable, "-c", RUN, "run", "--mode", mode, "--duration", str(duration), "--no-plots", "--overwrite",
            "--out", str(out)]
    if not live:
        subprocess.run(argv, capture_output=True, check=False)
        return json.loads((out / "report.json").read_text())
    from playwright.sync_api import sync_playwright

    proc = subprocess.Popen([*argv, "--live"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    url = next(m.group(1) for line in proc.stdout if (m := URL.search(line)))
    threading.Thread(target=proc.stdout.read, daemon=True).start()  # the rest of its output, so it never blocks
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
        page = browser.new_page()
        page.goto(url)
        proc.wait()
        page.wait_for_timeout(500)
        points = int(page.get_attribute("#plots", "data-points") or 0)
        browser.close()
    report = json.loads((out / "report.json").read_text())
    report["page_points"] = points
    return report


def figures(r: dict) -> tuple[float, float, float, float, float]:
    t = r["timing"]
    late = (t.get("tick_lateness_us") or {}).get("p99", float("nan"))  # lockstep has no wall-clock schedule
    return (100 * t["missed_commands"] / max(1, t["ticks"]), late, t["feedback_to_command_us"]["p50"],
            t["feedback_to_command_us"]["p99"], t["realtime_factor"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=15.0)
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--mode", choices=["realtime", "lockstep"], default="realtime",
                    help="lockstep: the speed of the runs is the figure (realtime factor)")
    ap.add_argument("--out", default="runs/bench-live")
    args = ap.parse_args()
    bare = bare_loop(args.duration)
    print(f"baseline: bare 1 kHz loop ({bare['setup']}) lateness p99 {bare['p99'] * 1e6:.1f} us, max {bare['max'] * 1e6:.0f} us\n")
    rows: dict[bool, list[tuple[float, float, float, float, float]]] = {False: [], True: []}
    print("| run | page | status | missed | tick lateness p99 | feedback -> command p50 / p99 | realtime factor | points on the page |")
    print("|---|---|---|---|---|---|---|---|")
    for i in range(args.pairs):
        for live in ((False, True) if i % 2 == 0 else (True, False)):
            r = one_run(args.duration, Path(args.out) / f"{'live' if live else 'plain'}-{i + 1}", live, args.mode)
            f = figures(r)
            rows[live].append(f)
            print(f"| {i + 1} | {'open' if live else 'none'} | {r['status']} | {f[0]:.2f} % | {f[1]:.1f} us | "
                  f"{f[2]:.0f} / {f[3]:.0f} us | {f[4]:.3f} | {r.get('page_points', '-')} |", flush=True)
    plain, live = (np.median(np.array(rows[k]), axis=0) for k in (False, True))
    print(f"\nmedians, without / with a page open (ratio): missed {plain[0]:.2f} / {live[0]:.2f} %; tick lateness p99 "
          f"{plain[1]:.1f} / {live[1]:.1f} us ({live[1] / plain[1]:.2f}x); feedback -> command p50 {plain[2]:.0f} / "
          f"{live[2]:.0f} us ({live[2] / plain[2]:.2f}x), p99 {plain[3]:.0f} / {live[3]:.0f} us ({live[3] / plain[3]:.2f}x); "
          f"realtime factor {plain[4]:.3f} / {live[4]:.3f} ({live[4] / plain[4]:.2f}x)")


if __name__ == "__main__":
    main()
