"""``delta-hil sweep SPEC.toml``: one configuration over many points, on this machine's cores or a Dask cluster.

A spec (TOML; every key optional but one axis, see ``docs/sweeps.md`` and ``examples/*.toml``)::

    [sweep]
    config = "base.toml"        # base configuration (relative to the spec); default: the defaults
    plant_config = "rig.toml"   # base plant overlay (as --plant-config); the plant alone
    kind = "sim"                # or "lockstep": a HIL run over the loopback bus (two node processes a run)
    sampling = "grid"           # or "random": ``samples`` points drawn with ``seed``
    repeat = 1                  # runs per point (lockstep with ``faults``: each its own fault seed)
    duration_s = 15.0           # default: the whole experiment
    figures = ["cartesian_rms_mm", "joint_rms_deg_max"]      # default: all of FIGURES
    faults = ["drop:msg=Feedback1,p=0.01"]                   # lockstep: --fault specs of every run

    [sweep.table]               # the Markdown table printed at the end
    rows = ["controller.law"]; columns = "timing.delay_s"; figure = "cartesian_rms_mm"

    [settings]                  # fixed for every point
    "controller.law" = "gpi-predictor"

    [axes]
    "timing.delay_s" = [0.0, 0.01, 0.05]                     # values
    "predictor.omega_c" = { range = [4.0, 12.0, 2.0] }        # start, stop (inclusive), step
    "plant.robot.m_p" = { values = [1.0, 1.5], relative = "factor" }    # the plant alone, times its value
    friction = { keys = ["plant.drive.coulomb", "plant.drive.stribeck_peak"], uniform = [0.5, 2.0], relative = "factor" }
    [axes.variant]              # an axis of named bundles of settings
    "gpi-smith (paper)" = { "controller.law" = "gpi-smith" }

``section.key`` changes the configuration (the controller's nominal model and,
unless the plant overrides it, the rig); ``plant.section.key`` the rig alone
(what ``--plant-config`` may change). ``relative`` values act on the value
before the axis: the base configuration's for a setting, the plant's (after
this point's settings) for a plant key. Every point is resolved and checked
before any run starts. Results: ``DIR/results.csv`` (a row a run, written as
runs end: a rerun skips the rows there, a crash loses only the runs in flight),
``results.parquet`` when pyarrow is installed, ``sweep.png``, and with
``--keep-runs`` each run's ``report.json`` under ``DIR/runs/``.
"""
from __future__ import annotations

from .engine import WORKER_ENV, Outcome, run_sweep
from .results import format_summary, format_table
from .runner import Job, run_task
from .spec import FIGURES, Axis, SweepError, SweepSpec, load_spec

__all__ = ["SweepError", "SweepSpec", "Axis", "FIGURES", "load_spec", "run_sweep", "run_task", "format_table",
           "format_summary", "Job", "Outcome", "WORKER_ENV"]
