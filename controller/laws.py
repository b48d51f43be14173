"""Control laws as strategies behind one small interface, and the registry that names them.

A law turns what the controller knows at tick k (the measured joint angles, the
GPI observer's estimates, the reference table, the known delay) into three
armature voltages. Everything around it (measurement checks, the output
integral, the rails, DAC quantisation, the observer's input history) is the
shared loop of :class:`controller.loop.Controller`.

Built in (``gpi-predictor``, the delay-robust law, is in :mod:`controller.predictor`):

The built-in laws that use the shared observer run inside the tick kernel
(:mod:`controller.tick`, compiled); their classes here name them.

- ``gpi-smith`` (paper, eqs. 9/23): forward model theta_f_ddot = b0 v(t) + psi_hat(t+T),
  e_rr = theta_hat - theta_f(t-T), e_f = theta_f - theta*, and
  v = (theta*_ddot - psi_hat(t+T) - k1 (e_f + e_rr)' - k0 (e_f + e_rr)) / b0.
- ``adrc``: the same observer and law on the estimated state, no predictor, no Smith structure.
- ``pd``: PD on the measured joint error with the same closed-loop poles, dirty-derivative
  velocity, plus gravity feed-forward from the nominal rigid-body model.

A law of one's own: subclass :class:`ControlLaw`, then either name it as
``package.module:Class`` (``--controller`` or ``controller.law``) or register
it under a short name through the ``delta_hil.laws`` entry-point group of its
distribution (:mod:`controller.registry` finds it). Its ``dbc_name`` is the value it reports in ControllerStatus.Law
(a choice of the DBC's table; ``custom`` for laws outside this package).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar, NamedTuple

import numpy as np

from delta_hil.model.dynamics import DeltaDynamics
from delta_hil.model.params import Config

from .observer import GPIObserver
from .trajectory import Columns, ReferenceTable

if TYPE_CHECKING:
    from .tick import Loop

__all__ = ["ControlLaw", "LawContext", "Estimate", "estimate_of", "GPISmith", "ADRC", "PD"]

Triple = tuple[float, float, float]


@dataclass(frozen=True)
class LawContext:
    """What a law may read of the controller that runs it (SI units), and nothing else: the loop's own state is
    not part of it. ``k0``, ``k1`` are the tracking gains [1/s^2, 1/s] and ``b0`` the input gain [rad/s^2 per V]
    per joint; ``d`` the known input delay [samples] and ``Ts`` the sample time [s]; ``theta_start`` the start
    pose [rad]; ``reference`` the run's reference table (``row(k)``, ``columns(k)``); ``config`` the whole
    configuration (frozen), of which a law reads the settings it does not declare in ``ignores``."""

    k0: Triple
    k1: Triple
    b0: Triple
    d: int
    Ts: float
    theta_start: Triple
    reference: ReferenceTable
    config: Config


class Estimate(NamedTuple):
    """The GPI observer's estimates per joint at the start of a tick: angle [rad], velocity [rad/s]
    and the lumped disturbance with its derivatives z1..zp (z[j][0] is psi_hat_j [rad/s^2])."""

    theta: Triple
    omega: Triple
    z: tuple[list[float], list[float], list[float]]


def estimate_of(observer: GPIObserver) -> Estimate:
    """A GPI observer bank's state as an :class:`Estimate` (plain floats)."""
    xs, N = observer.x.tolist(), observer.size
    return Estimate((xs[1], xs[N + 1], xs[2 * N + 1]), (xs[2], xs[N + 2], xs[2 * N + 2]),
                    (xs[3:N], xs[N + 3:2 * N], xs[2 * N + 3:3 * N]))


class ControlLaw:
    """One control law for the three joints. Subclass it, set ``name``, implement :meth:`volts`.

    The controller builds the law once (``law = Class(context)``, a :class:`LawContext`: gains, delay, sample
    time, start pose, reference table, configuration), calls :meth:`bind` with its tick kernel, :meth:`reset` at
    the start of every run, and per tick :meth:`volts` then :meth:`applied`. The 1 ms path: no I/O, little
    allocation.
    """

    #: the name users give (``--controller NAME``)
    name: ClassVar[str] = ""
    #: its entry in the DBC's ControllerStatus.Law value table
    dbc_name: ClassVar[str] = "custom"
    #: True: the law runs an observer of its own (:meth:`estimate`); the loop's shared GPI observer is then not run
    own_observer: ClassVar[bool] = False
    #: the tick kernel's own implementation of the law (:data:`controller.tick.LAWS`), used unless a subclass
    #: defines :meth:`volts`; "python": the law's :meth:`volts` and :meth:`applied` are called each tick
    kernel: ClassVar[str] = "python"
    #: settings the law does not read ("section.key", or "section.*" for a whole section), with what to use instead:
    #: a configuration that changes one from its default is refused (:func:`controller.registry.check_settings`), never silently ignored
    ignores: ClassVar[tuple[str, ...]] = ()
    ignores_hint: ClassVar[str] = ""

    def __init__(self, ctx: LawContext) -> None:
        self.ctx = ctx

    def bind(self, loop: Loop) -> None:
        """Once, before the first :meth:`reset`: the controller's compiled tick loop, which a built-in law configures
        with its constants (a law of one's own has nothing to do here)."""

    @classmethod
    def reference_columns(cls, config: Config) -> Columns | None:
        """What the law derives from the reference alone, per row, computed ahead with the reference table
        (read per tick with ``controller.reference.columns(k)``), or None."""
        return None

    def reset(self) -> None:
        """At rest at the start pose (internal models, filters)."""

    def volts(self, k: int, theta: Triple, est: Estimate | None) -> tuple[list[float], list[float]]:
        """Armature volts per joint for tick k (before the rails), and the psi_hat each joint used [rad/s^2];
        ``est`` is the shared observer's estimate (None for a law with ``own_observer``)."""
        raise NotImplementedError

    def applied(self, k: int, v_applied: Triple) -> None:
        """The volts the plant will really apply for tick k (after the rails and the DAC)."""

    def estimate(self) -> Estimate:
        """The estimate of a law with ``own_observer`` (for :meth:`volts` and the telemetry)."""
        raise NotImplementedError

    def estimates(self) -> dict[str, float] | None:
        """What the law estimated on line, as the run ends (SI units; for the report), or None."""
        return None


class GPISmith(ControlLaw):
    """The paper's law: GPI observer, Taylor prediction of psi over T and a Smith predictor (eqs. 9/23; the
    arithmetic is :meth:`controller.tick.Loop._gpi_smith`)."""

    name = dbc_name = kernel = "gpi-smith"
    ignores = ("predictor.*",)
    ignores_hint = "[predictor] is read by gpi-predictor only"


class ADRC(ControlLaw):
    """The same observer and law on the estimated state: no predictor, no Smith structure
    (:meth:`controller.tick.Loop._adrc`)."""

    name = dbc_name = kernel = "adrc"
    ignores = ("predictor.*", "controller.preview")
    ignores_hint = "adrc has no predictor; [predictor] is read by gpi-predictor only"


class PD(ControlLaw):
    """PD on the measured error, dirty-derivative velocity (``controller.velocity_filter_hz``), gravity feed-forward
    from the nominal model (:meth:`controller.tick.Loop._pd`)."""

    name = dbc_name = kernel = "pd"
    ignores = ("predictor.*", "controller.preview")
    ignores_hint = "pd has no predictor; [predictor] is read by gpi-predictor only"

    @classmethod
    def reference_columns(cls, config: Config) -> Columns:
        """The gravity feed-forward along the reference [V]: the nominal rigid-body model's holding torques at the
        reference pose through the nominal motor model, eq. (15)."""
        dyn, volts_per_nm = DeltaDynamics(config.robot), config.drive.Ra / (config.drive.N * config.drive.K1)
        return lambda th, _w, _a, p: dyn.bias_many(th, np.zeros_like(th), p)[1] * volts_per_nm
