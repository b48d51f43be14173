"""Reliability table: each fault kind injected into a lockstep HIL run, and what the system did.

    python bench/reliability.py [--out runs/reliability]

Prints the Markdown table of README. "Safe state after" is the simulated time from
the last valid command to the plant's watchdog trip (0 V). "Lost" compares the
frames the bus recorder logged with the frames the nodes (and the flood) sent.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
from pathlib import Path

from delta_hil.app.cli import main as delta_hil
from delta_hil.core.telemetry import read_rows

SCENARIOS = [
    ("kill:node=controller,at=1.0", "lockstep", "SIGKILL of the controller at 1 s"),
    ("stall:node=controller,at=1.0,ms=100", "realtime", "controller stalls 100 ms at 1 s"),
    ("drop:msg=Command,p=1,at=1.0", "lockstep", "every Command dropped from 1 s"),
    ("drop:msg=Command,p=0.05", "lockstep", "5 % of Commands dropped"),
    ("delay:msg=Command,ms=2,at=1.0", "realtime", "Commands 2 ms late from 1 s"),
    ("delay:msg=Command,ms=0-0.5", "realtime", "Commands delayed 0-0.5 ms (random)"),
    ("duplicate:msg=Command,p=0.1", "lockstep", "10 % of Commands sent twice"),
    ("reorder:msg=Command,p=0.02", "lockstep", "2 % of Commands swapped with the next"),
    ("reorder:msg=Feedback2,p=0.02", "lockstep", "2 % of Feedback2 swapped with the next"),
    ("bitflip:msg=Command,p=0.02", "lockstep", "one bit flipped in 2 % of Commands"),
    ("bitflip:msg=Command,p=0.02,fix_crc=1", "lockstep", "2 % of Commands corrupted with a valid CRC"),
    ("bitflip:msg=Feedback1,p=1,fix_crc=1,at=1.0,for=0.01", "lockstep", "Feedback1 corrupted with a valid CRC at 1 s"),
    ("freeze_counter:msg=Feedback1,at=1.0", "lockstep", "Feedback1 alive counter frozen from 1 s"),
    ("flood:rate=2000,at=0.5,for=1", "lockstep", "2000 random frames/s for 1 s from a third node"),
    ("forge:v=5.3,at=1,for=2", "lockstep", "a second sender of Command from 1 s: valid CRC, counter one ahead, 5.3 V"),
    # on the emulated 1 Mbit/s wire (the bus process applies these)
    ("disconnect:node=controller,at=1.0", "lockstep", "the controller's wire cut at 1 s: no ACK, it hears nothing"),
    ("disconnect:node=controller,at=1.0,for=0.05", "lockstep", "the controller's wire cut for 50 ms, then back"),
    ("biterror:burst=40,node=controller,at=1.0", "lockstep", "40 bit errors in a row on the controller's frames: bus-off"),
    ("biterror:p=0.15,node=controller", "lockstep", "bit errors on 15 % of the controller's frames: error-passive"),
    ("busload:rate=2000", "realtime", "2000 background 8-byte frames/s from a third node (a quarter of the wire more)"),
]
WIRE = {"biterror", "disconnect", "busload"}  # fault kinds that need the run's own emulated bus


def reaction(r: dict) -> str:
    parts = []
    ctl = r.get("controller_node") or {}
    if ctl.get("fault"):
        parts.append(f"controller fault: {ctl['fault'].split(' at tick')[0].split(' (reported')[0]}, 0 V")
    if ctl.get("exit_status") not in (0, None, 1):
        parts.append(f"controller exited {ctl['exit_status']}")
    trips = r["watchdog"]["trips"]
    if trips:
        parts.append("plant watchdog tripped, 0 V" + (" until re-enabled" if trips[-1].get("reenabled_at_s") is None else ""))
    seen = (r.get("id_conflict") or {}).get("plant")  # the controller's is its fault, above
    if seen:
        parts.append(f"plant: ID conflict at {seen['at_s']:.3f} s ({seen['reason'].split(':')[0]}), 0 V to the end")
    rej = {**{f"plant {k}": v for k, v in r["bus"]["rejected"]["plant"].items()},
           **{f"controller {k}": v for k, v in r["bus"]["rejected"]["controller"].items()}}
    if rej:
        parts.append("rejected " + ", ".join(f"{v} {k}" for k, v in sorted(rej.items())))
    for node, health in r["bus"].get("health", {}).items():
        said = {**{f"tx {k}": v for k, v in (health.get("tx_errors") or {}).items()},
                **{f"rx {k}": v for k, v in (health.get("rx_errors") or {}).items()},
                **{k: v for k, v in (health.get("error_frames") or {}).items() if k in ("error_passive", "bus_off", "ack_error")}}
        if said:
            parts.append(f"{node} interface: " + ", ".join(f"{v} {k}" for k, v in sorted(said.items())))
    if r["timing"].get("late_commands"):
        parts.append(f"{r['timing']['late_commands']} Commands for past ticks refused")
    if r["timing"]["missed_commands"]:
        parts.append(f"{r['timing']['missed_commands']} missed ticks held the last command")
    return "; ".join(parts) or "nothing to do"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/reliability")
    args = ap.parse_args()
    print("| fault (`--fault`) | mode | what the system did | safe state after | run status | lost |")
    print("|---|---|---|---|---|---|")
    for i, (spec, mode, what) in enumerate(SCENARIOS):
        out = Path(args.out) / f"{i:02d}"
        bus = "emulated" if spec.split(":")[0] in WIRE else "loopback"
        with contextlib.redirect_stdout(io.StringIO()):
            delta_hil(["run", "--mode", mode, "--bus", bus, "--duration", "2", "--out", str(out), "--no-plots", "--overwrite",
                       "--command-timeout", "0.02", "--fault", spec])
        r = json.loads((out / "report.json").read_text())
        trips = r["watchdog"]["trips"]
        safe = f"{1e3 * trips[0]['reaction_s']:.0f} ms" if trips else "-"
        print(f"| `{spec}` ({what}) | {mode}{', emulated wire' if bus == 'emulated' else ''} | {reaction(r)} | {safe} | {r['status']} | {lost_anything(r, out)} |", flush=True)


def lost_anything(r: dict, out: Path) -> str:
    """Frames the nodes sent but the bus log lacks, and telemetry rows a killed node did not write."""
    logged = r["bus"]["frames"]
    notes = []
    for node in ("plant", "controller"):
        path = out / f"{node}.json"
        if path.exists():
            sent = json.loads(path.read_text())["rx"]["sent"]
            missing = sum(max(0, n - logged.get(name, 0)) for name, n in sent.items())
            if missing:
                notes.append(f"{missing} {node} frames missing from the log")
        else:  # killed: its last telemetry rows may not have reached the disk
            ticks, _ = read_rows(out / f"{node}.rows")
            answered = logged.get("Command" if node == "controller" else "Feedback1", 0)
            notes.append(f"{node} killed: {max(0, answered - len(ticks))} of its {answered} telemetry rows lost")
    return "; ".join(notes) or "nothing"


if __name__ == "__main__":
    main()
