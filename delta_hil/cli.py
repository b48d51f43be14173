"""The ``delta-hil`` command line.

Every command reports bad input as one line on stderr and exits with status 2.
"""
from __future__ import annotations

import argparse
import sys
from typing import Sequence

import numpy as np

from .params import Config, ConfigError, load_config

__all__ = ["main"]


class UsageError(Exception):
    """Bad command-line input: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # argparse prints usage and exits 2; keep it to one line
        raise UsageError(message)


def _demo(args: argparse.Namespace) -> int:
    """Physics demo: a free fall with 0 V and a pose held with the closed-form holding voltage."""
    from plant_emulator.plant import Plant, PlantDiverged

    cfg = load_config(args.config)
    print(f"{'case':<10} {'t [s]':>6} {'theta [deg]':>26} {'p [mm]':>26} {'i [A]':>8}")
    for case in ("free fall", "held"):
        plant = Plant(cfg)
        volts = [float(plant.drive.holding_voltage(t)) for t in plant.dynamics.gravity_torque(plant.theta0)]
        codes = [0, 0, 0] if case == "free fall" else [plant.dac.code(v) for v in volts]
        try:
            for k in range(int(round(args.duration / plant.dt)) + 1):
                if k % int(round(0.1 / plant.dt)) == 0:
                    th = np.degrees(plant.theta)
                    p = np.array(plant.p) * 1e3
                    print(f"{case:<10} {plant.t:6.2f} {th[0]:8.2f} {th[1]:8.2f} {th[2]:8.2f} "
                          f"{p[0]:8.2f} {p[1]:8.2f} {p[2]:8.2f} {plant.current[0]:8.3f}")
                plant.step_codes(codes)
        except PlantDiverged as exc:
            print(f"{case:<10} stopped: {exc}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``delta-hil``."""
    ap = _Parser(prog="delta-hil", description="HIL stack for an input-delayed Delta robot.")
    sub = ap.add_subparsers(dest="command", required=True, parser_class=_Parser)
    demo = sub.add_parser("demo", help="physics demo of the virtual rig (no controller)")
    demo.add_argument("--config", help="TOML configuration file")
    demo.add_argument("--duration", type=float, default=0.5, help="simulated seconds (default 0.5)")
    demo.set_defaults(func=_demo)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    try:
        args = build_parser().parse_args(argv)
        return args.func(args)
    except (UsageError, ConfigError) as exc:
        print(f"delta-hil: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("delta-hil: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
