"""``delta-hil demo``: the virtual rig alone, a free fall at 0 V and a pose held at its holding voltage."""
from __future__ import annotations

import argparse

import numpy as np

from delta_hil.model.params import load_config

from .options import positive_seconds

__all__ = ["add_parser"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    """``delta-hil demo``: its parser."""
    demo = sub.add_parser("demo", help="physics demo of the virtual rig (no controller)")
    demo.add_argument("--config", help="TOML configuration file")
    demo.add_argument("--duration", type=positive_seconds, default=0.5, help="simulated seconds (default 0.5)")
    demo.set_defaults(func=command)


def command(args: argparse.Namespace) -> int:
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
