"""Parameters of the rig and the controller: dataclasses with the paper's values.

Every field carries its unit and a validity rule in its metadata. Values the
paper does not publish are marked *assumed* (docs/model.md, "Frames,
equations and the paper's typos"); they are defaults a user with the real rig is expected to replace.

A configuration file is TOML with one table per section, e.g.::

    [drive]
    L = 1.5e-3
    [timing]
    delay_s = 0.02

Unknown sections or keys, wrong types, physically impossible values and values
outside the span the model accepts (each number's ``span``: a 1e308 kg
platform, a 1 ns sample time) raise :class:`ConfigError` naming the key and
what is accepted.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from delta_hil.errors import InputError

__all__ = [
    "ConfigError",
    "PLANT_OVERLAY",
    "load_plant_overlay",
    "plant_config",
    "parse_setting",
    "nest",
    "read_toml",
    "RobotParams",
    "DriveParams",
    "AmplifierParams",
    "DAQParams",
    "TimingParams",
    "ControllerParams",
    "PredictorParams",
    "TrajectoryParams",
    "SafetyParams",
    "Config",
    "load_config",
    "dump_config",
]


class ConfigError(InputError):
    """A configuration value is missing, of the wrong type or impossible."""


# --- field helpers -----------------------------------------------------------

_RULES: dict[str, tuple[Callable[[Any], bool], str]] = {
    "positive": (lambda v: v > 0, "> 0"),
    "nonnegative": (lambda v: v >= 0, ">= 0"),
    "efficiency": (lambda v: 0 < v <= 1, "in (0, 1]"),
    "any": (lambda v: True, "finite"),
}


def _f(default: Any, unit: str, rule: str = "positive", doc: str = "", choices: tuple = (),
       span: tuple[float, float] | None = None, pairs: tuple[str, str] | None = None) -> Any:
    """A dataclass field with unit, validity rule, (for strings) allowed choices and (for numbers) the span of
    values the model accepts: a value outside it is not a rig (a 1e308 kg platform makes the dynamics singular, a
    1 ns sample time a run that never ends), and is refused naming the key and the span. ``pairs``: the field is a
    list of [first, second] number pairs with those names (``unit`` names both units, "s, kg")."""
    meta = {"unit": unit, "rule": rule, "doc": doc, "choices": choices, "span": span, "pairs": pairs}
    if isinstance(default, (list, tuple)):
        return field(default_factory=lambda: tuple(default), metadata=meta)
    return field(default=default, metadata=meta)


def _check_value(section: str, f: dataclasses.Field, value: Any) -> Any:
    """Coerce ``value`` to the field's type or raise ConfigError naming the key."""
    key = f"{section}.{f.name}"
    unit = f.metadata.get("unit", "")
    rule_name = f.metadata.get("rule", "any")
    check, text = _RULES[rule_name]
    default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[operator]
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{key} must be true or false, got {value!r}")
        return value
    if isinstance(default, str):
        choices = f.metadata.get("choices", ())
        if choices and value not in choices:
            raise ConfigError(f"{key} must be one of {', '.join(choices)}, got {value!r}")
        if not isinstance(value, str):  # a free text (a law's name, a path): what it names is checked where it is used
            raise ConfigError(f"{key} must be a string, got {value!r}")
        return value
    if pairs := f.metadata.get("pairs"):
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, (list, tuple)) and len(v) == 2 for v in value):
            raise ConfigError(f"{key} must be a list of [{pairs[0]}, {pairs[1]}] pairs [{unit}], e.g. [[8.0, 0.3]], "
                              f"got {value!r}")
        units = unit.split(", ")
        return tuple((_check_number(f"{key} {pairs[0]}", a, float, check, text, units[0]),
                      _check_number(f"{key} {pairs[1]}", b, float, _RULES["any"][0], "of either sign", units[-1]))
                     for a, b in value)
    if isinstance(default, tuple):
        if not isinstance(value, (list, tuple)) or (default and len(value) != len(default)):
            raise ConfigError(f"{key} must be a list of {len(default) or 'any number of'} numbers [{unit}], got {value!r}")
        return tuple(_check_number(key, v, float, check, text, unit, f.metadata.get("span")) for v in value)
    kind = int if isinstance(default, int) else float
    return _check_number(key, value, kind, check, text, unit, f.metadata.get("span"))


def _check_number(key: str, value: Any, kind: type, check: Callable, text: str, unit: str,
                  span: tuple[float, float] | None = None) -> Any:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (kind is int and not isinstance(value, int)):
        raise ConfigError(f"{key} must be {'an integer' if kind is int else 'a number'} [{unit}], got {value!r}")
    value = kind(value)
    if not math.isfinite(value) or not check(value):
        raise ConfigError(f"{key} must be a finite number {text} [{unit}], got {value!r}")
    if span is not None and not span[0] <= value <= span[1]:
        raise ConfigError(f"{key} must be in [{span[0]:g}, {span[1]:g}] {unit} (the span this model accepts), got {value!r}")
    return value


class _Section:
    """Mixin: validates every field on construction and cross-field rules in ``_validate``."""

    _name = ""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            object.__setattr__(self, f.name, _check_value(self._name, f, getattr(self, f.name)))
        self._validate()

    def _validate(self) -> None:
        """Cross-field checks; override where a section has them."""

    def _fail(self, key: str, message: str) -> None:
        raise ConfigError(f"{self._name}.{key} {message}")


# --- sections ----------------------------------------------------------------


@dataclass(frozen=True)
class RobotParams(_Section):
    """Delta geometry and masses (paper, section 4). z up, base centre at the origin."""

    _name = "robot"
    a: float = _f(0.25, "m", doc="upper (actuated) arm length", span=(1e-3, 10))
    b: float = _f(0.50, "m", doc="lower arm (parallelogram) length", span=(1e-3, 10))
    r: float = _f(0.10, "m", doc="base radius (centre to shoulder axis)", span=(1e-3, 10))
    h: float = _f(0.045, "m", doc="platform radius (centre to lower joint)", span=(1e-3, 10))
    m_a: float = _f(0.168, "kg", doc="upper arm mass", span=(1e-4, 100))
    m_b: float = _f(0.3, "kg", doc="one parallelogram bar mass", span=(1e-4, 100))
    m_p: float = _f(0.215, "kg", "nonnegative", doc="platform mass", span=(0, 100))
    g: float = _f(9.81, "m/s^2", "nonnegative", doc="gravity", span=(0, 100))
    arm_angles_deg: tuple = _f((0.0, 120.0, 240.0), "deg", "any", doc="arm azimuths phi_i")
    payload_steps: tuple = _f((), "s, kg", "nonnegative", pairs=("time", "added mass"),
                              doc="the rig's payload changes: from each time on, the platform carries that much more "
                                  "(less, if negative) than before, e.g. [[8.0, 0.3]] (a pick at 8 s) or "
                                  "[[4.0, 0.3], [9.0, -0.3]] (a pick and its place); the rig's alone: no controller "
                                  "reads it")

    def _validate(self) -> None:
        if self.b <= abs(self.r - self.h):
            self._fail("b", f"must be > |r - h| = {abs(self.r - self.h)} m for any assembly, got {self.b}")
        mass, last = self.m_p, -1.0
        for t, dm in self.payload_steps:
            if t <= last:
                self._fail("payload_steps", f"times must increase, got {t:g} s after {last:g} s")
            mass, last = mass + dm, t
            if not 0.0 <= mass <= 100.0:
                self._fail("payload_steps", f"would make the platform {mass:g} kg from {t:g} s on (m_p and the "
                                            "steps before it added up): it must stay in [0, 100] kg")

    def payload(self) -> tuple[tuple[float, float], ...]:
        """(time [s], lumped moving mass m_t from then on [kg]) for each step of ``payload_steps``."""
        out, mass = [], self.m_t
        for t, dm in self.payload_steps:
            mass += dm
            out.append((t, mass))
        return tuple(out)

    @property
    def phi(self) -> tuple[float, float, float]:
        """Arm azimuths in rad."""
        return tuple(math.radians(v) for v in self.arm_angles_deg)  # type: ignore[return-value]

    @property
    def m_t(self) -> float:
        """Lumped moving mass, Tsai: platform plus half of each of the six bars [kg]."""
        return self.m_p + 3.0 * self.m_b

    @property
    def I_a(self) -> float:
        """Lumped link-side arm inertia without rotor, (m_a/3 + m_b) a^2 [kg m^2]."""
        return (self.m_a / 3.0 + self.m_b) * self.a**2

    @property
    def G_a(self) -> float:
        """Gravity torque amplitude of one arm, (m_a/2 + m_b) g a [N m]."""
        return (self.m_a / 2.0 + self.m_b) * self.g * self.a


@dataclass(frozen=True)
class DriveParams(_Section):
    """NISCA NC5475B geared DC motor and its gear train (per joint, identical)."""

    _name = "drive"
    K1: float = _f(0.0724, "N m/A", doc="motor torque constant", span=(1e-4, 10))
    Ra: float = _f(2.983, "ohm", doc="armature resistance", span=(1e-3, 1000))
    L: float = _f(1.0e-3, "H", doc="armature inductance (assumed)", span=(1e-7, 10))
    K2: float = _f(0.0687, "V s/rad", "nonnegative", doc="back-EMF constant (motor side)", span=(0, 10))
    J_m: float = _f(1.0e-5, "kg m^2", "nonnegative", doc="rotor inertia, motor side (assumed)", span=(0, 1))
    N: float = _f(16.0, "1", doc="gear ratio (motor turns per link turn)", span=(1e-2, 1e4))
    eta: float = _f(0.9, "1", "efficiency", doc="gear efficiency, applied to motor torque (assumed)")
    coulomb: float = _f(0.03, "N m", "nonnegative", doc="Coulomb friction, link side (assumed)", span=(0, 100))
    stribeck_peak: float = _f(0.05, "N m", "nonnegative", doc="breakaway friction at zero speed, link side (assumed)", span=(0, 100))
    stribeck_velocity: float = _f(0.05, "rad/s", doc="Stribeck velocity (assumed)", span=(1e-6, 100))
    viscous: float = _f(0.01, "N m s/rad", "nonnegative", doc="viscous friction, link side (assumed)", span=(0, 100))
    smoothing_velocity: float = _f(0.01, "rad/s", doc="tanh width of the friction sign (assumed)", span=(1e-6, 100))
    ripple_amplitude: float = _f(0.01, "N m", "nonnegative", doc="gear-mesh torque ripple amplitude (assumed)", span=(0, 100))
    ripple_cycles_per_rev: float = _f(64.0, "1/rev", "nonnegative", doc="ripple periods per link revolution (assumed)", span=(0, 1e4))

    def _validate(self) -> None:
        if self.stribeck_peak < self.coulomb:
            self._fail("stribeck_peak", f"must be >= coulomb = {self.coulomb} N m, got {self.stribeck_peak}")

    @property
    def torque_per_volt(self) -> float:
        """Static link torque per armature volt at standstill, eta N K1 / Ra [N m/V]."""
        return self.eta * self.N * self.K1 / self.Ra


@dataclass(frozen=True)
class AmplifierParams(_Section):
    """Sanyo STK4050II power amplifier (gain and rails assumed)."""

    _name = "amplifier"
    gain: float = _f(1.0, "V/V", doc="voltage gain from DAC output to armature", span=(1e-3, 100))
    rail_v: float = _f(10.0, "V", doc="output limit, symmetric", span=(0.1, 1000))


@dataclass(frozen=True)
class DAQParams(_Section):
    """Sensoray 626: bipolar DAC and quadrature encoder counters."""

    _name = "daq"
    dac_bits: int = _f(14, "bit", doc="DAC resolution, two's complement codes")
    dac_range_v: float = _f(10.0, "V", doc="DAC full scale: codes span [-range, +range)", span=(0.1, 100))
    encoder_lines: int = _f(2000, "lines/rev", doc="encoder lines per revolution of its shaft", span=(1, 1e6))
    decoding: int = _f(4, "1", doc="quadrature decoding factor: 1, 2 or 4")
    counter_bits: int = _f(24, "bit", doc="encoder counter width (wraps around)")
    encoder_location: str = _f("output", "", "any", doc="shaft the encoder is on", choices=("output", "motor"))
    counter_preload: int = _f(0, "count", "nonnegative", doc="counter value at the start pose")

    def _validate(self) -> None:
        if not 2 <= self.dac_bits <= 16:
            self._fail("dac_bits", f"must be in 2..16, got {self.dac_bits}")
        if self.decoding not in (1, 2, 4):
            self._fail("decoding", f"must be 1, 2 or 4, got {self.decoding}")
        if not 8 <= self.counter_bits <= 32:
            self._fail("counter_bits", f"must be in 8..32, got {self.counter_bits}")
        if self.counter_preload >= 2**self.counter_bits:
            self._fail("counter_preload", f"must be < 2^counter_bits, got {self.counter_preload}")

    @property
    def dac_lsb_v(self) -> float:
        """DAC volts per code [V]."""
        return self.dac_range_v / 2 ** (self.dac_bits - 1)

    @property
    def dac_code_range(self) -> tuple[int, int]:
        """Lowest and highest DAC code."""
        return -(2 ** (self.dac_bits - 1)), 2 ** (self.dac_bits - 1) - 1


@dataclass(frozen=True)
class TimingParams(_Section):
    """Sample time, input delay and plant integration."""

    _name = "timing"
    sample_time_s: float = _f(1.0e-3, "s", doc="control and plant sample time", span=(1e-5, 0.1))
    delay_s: float = _f(10.0e-3, "s", "nonnegative", doc="input delay (whole samples)", span=(0, 10))
    substeps: int = _f(1, "1", doc="integrator steps per sample (exponential RK4, exact electrics)", span=(1, 1000))

    def _validate(self) -> None:
        n = self.delay_s / self.sample_time_s
        if abs(n - round(n)) > 1e-6:
            self._fail("delay_s", f"must be a whole number of samples of {self.sample_time_s} s, got {self.delay_s}")

    @property
    def delay_samples(self) -> int:
        """Input delay in samples."""
        return int(round(self.delay_s / self.sample_time_s))


@dataclass(frozen=True)
class ControllerParams(_Section):
    """Controller settings; defaults are the paper's gains (section 4)."""

    _name = "controller"
    law: str = _f("gpi-smith", "", "any", doc="control law: a registered name (gpi-smith, adrc, pd, a delta_hil.laws entry point) "
                                               "or package.module:Class; checked when the controller is built")
    zeta_o: tuple = _f((5.0, 5.0, 5.0), "1", doc="observer damping per joint", span=(1e-3, 1000))
    omega_o: tuple = _f((20.0, 22.0, 20.0), "rad/s", doc="observer natural frequency per joint", span=(1e-3, 1e4))
    zeta_c: tuple = _f((2.0, 2.0, 2.0), "1", doc="controller damping per joint", span=(1e-3, 1000))
    omega_c: tuple = _f((13.0, 13.0, 13.0), "rad/s", doc="controller natural frequency per joint", span=(1e-3, 1e4))
    model_order: int = _f(5, "1", doc="observer internal-model order p", span=(1, 12))
    observer_poly: str = _f("pairs", "", "any", doc="observer polynomial: (s^2 + 2 zeta_o omega_o s + omega_o^2)^k or (s + omega_o)^m",
                            choices=("pairs", "real"))
    observer_coefficients: tuple = _f((), "1", "any", doc="explicit lambda_{N-1}..lambda_0 (monic, leading 1 omitted); overrides observer_poly")
    b0: str = _f("paper", "", "any", doc="input gain: paper's simplified inertia or full model at start", choices=("paper", "effective"))
    preview: bool = _f(False, "", "any", doc="feed theta*(t+T) to the forward loop")
    discretisation: str = _f("zoh", "", "any", doc="observer discretisation", choices=("zoh", "euler"))
    velocity_filter_hz: float = _f(40.0, "Hz", doc="PD baseline: dirty-derivative bandwidth", span=(1e-3, 1e5))


@dataclass(frozen=True)
class PredictorParams(_Section):
    """The ``gpi-predictor`` law (../docs/laws.md): decoupling input map, model feed-forward, a damped GPI observer
    and a prediction re-anchored on its estimate over the inputs already sent. Defaults: the measured design."""

    _name = "predictor"
    input_map: str = _f("matrix-reference", "", "any", doc="v from u: the nominal mass matrix along the reference "
                        "(M(theta*) at the previewed tick), at the start pose (M(theta_0)), or the scalar effective b0",
                        choices=("matrix-reference", "matrix-start", "scalar"))
    feedforward: bool = _f(True, "", "any", doc="model feed-forward: gravity, velocity terms, nominal friction and back-EMF "
                           "along the reference")
    damping: bool = _f(True, "", "any", doc="model the back-EMF and viscous damping in observer and predictor")
    form: str = _f("reanchored", "", "any", doc="prediction: re-anchored on the observer's estimate over the inputs "
                   "already sent, or a Smith forward model run with the commands and corrected by the estimate's "
                   "error against it (equal on a perfect model)", choices=("reanchored", "smith"))
    observer_omega: float = _f(60.0, "rad/s", doc="observer poles (s + observer_omega)^(3 + model_order); docs/model.md's "
                               "delay study chose it", span=(1e-3, 1e4))
    model_order: int = _f(2, "1", doc="observer internal-model order p", span=(1, 8))
    omega_c: float = _f(8.0, "rad/s", doc="closed-loop natural frequency (k0 = omega_c^2)", span=(1e-3, 1e4))
    zeta_c: float = _f(1.0, "1", doc="closed-loop damping (k1 = 2 zeta_c omega_c)", span=(1e-3, 1000))
    estimate_payload: bool = _f(False, "", "any", doc="estimate the payload on line (recursive least squares on the "
                                "observer's psi_rest, with forgetting, held inside payload_min_kg..payload_max_kg) and "
                                "feed it to the input map and feed-forward; needs input_map = matrix-reference "
                                "(docs/model.md, \"On-line payload estimation\")")
    payload_memory_s: float = _f(1.0, "s", doc="the estimate's memory: forgetting factor exp(-Ts / payload_memory_s)",
                                 span=(1e-2, 1e4))
    payload_start_s: float = _f(0.5, "s", "nonnegative", doc="the estimate starts this long after the delay's first "
                                "samples (the start's transient: the FIFO's zero volts, the observer converging)",
                                span=(0, 1e4))
    payload_min_kg: float = _f(-0.1, "kg", "any", doc="the lowest payload the estimate may take, added to robot.m_p",
                               span=(-100, 100))
    payload_max_kg: float = _f(1.5, "kg", "any", doc="the highest payload the estimate may take, added to robot.m_p",
                               span=(-100, 100))

    estimate_friction: bool = _f(False, "", "any", doc="with estimate_payload: also a scale on the nominal friction "
                                 "torque, in the same least squares (needs feedforward)")
    friction_scale_min: float = _f(0.2, "1", doc="the lowest friction scale the estimate may take", span=(0, 100))
    friction_scale_max: float = _f(3.0, "1", doc="the highest friction scale the estimate may take", span=(0, 100))

    def _validate(self) -> None:
        if not self.friction_scale_min <= 1.0 <= self.friction_scale_max or self.friction_scale_min == self.friction_scale_max:
            self._fail("friction_scale_min", f"and friction_scale_max must bracket 1 (the nominal friction), got "
                                             f"{self.friction_scale_min:g} and {self.friction_scale_max:g}")
        if self.payload_min_kg > 0 or self.payload_max_kg < 0 or self.payload_min_kg >= self.payload_max_kg:
            self._fail("payload_min_kg", f"and payload_max_kg must bracket 0 (the nominal payload), got "
                                         f"{self.payload_min_kg:g} and {self.payload_max_kg:g}")
        if self.estimate_friction and not (self.estimate_payload and self.feedforward):
            self._fail("estimate_friction", "needs estimate_payload = true and feedforward = true (the friction scale "
                                            "is estimated with the payload, on the feed-forward's friction torque)")
        if self.estimate_payload and self.input_map != "matrix-reference":
            self._fail("estimate_payload", f"needs input_map = matrix-reference (the estimate changes M along the "
                                           f"reference), got input_map = {self.input_map}")


@dataclass(frozen=True)
class TrajectoryParams(_Section):
    """The paper's experiment: hold, line, smoothly started circle (timing assumed)."""

    _name = "trajectory"
    kind: str = _f("paper", "", "any", doc="trajectory", choices=("paper", "hold", "point"))
    start_m: tuple = _f((0.0, 0.0, -0.4), "m", "any", doc="start pose, also the rig's initial pose")
    target_m: tuple = _f((0.2, 0.0, -0.4), "m", "any", doc="end of the line / point-to-point target")
    hold_s: float = _f(1.0, "s", "nonnegative", doc="initial hold")
    line_s: float = _f(2.0, "s", doc="line (or point-to-point) duration")
    radius_m: float = _f(0.2, "m", doc="circle radius, centred on the z axis")
    period_s: float = _f(4.0, "s", doc="circle period at constant speed")
    ramp_s: float = _f(2.0, "s", doc="time to ramp the circle's angular speed from 0")
    turns: float = _f(2.5, "1", doc="turns at constant speed; sets the default duration (15 s)")

    @property
    def constant_speed_s(self) -> float:
        """Start of the constant-speed circle [s] (paper kind)."""
        return self.hold_s + self.line_s + self.ramp_s

    @property
    def default_duration_s(self) -> float:
        """Duration that covers the whole planned experiment [s]."""
        if self.kind == "paper":
            return self.constant_speed_s + self.turns * self.period_s
        return self.hold_s + (self.line_s if self.kind == "point" else 0.0) + 1.0


@dataclass(frozen=True)
class SafetyParams(_Section):
    """Watchdogs, plausibility and limits (assumed values; set them from the real rig)."""

    _name = "safety"
    watchdog_s: float = _f(0.02, "s", "nonnegative", doc="plant: no valid command for this long (simulated time) -> 0 V; 0 disables", span=(0, 10))
    joint_min_deg: float = _f(-60.0, "deg", "any", doc="lowest joint angle (the arms' lower stops)")
    joint_max_deg: float = _f(90.0, "deg", "any", doc="highest joint angle (upper stops)")
    max_joint_speed_rad_s: float = _f(50.0, "rad/s", doc="controller: a counter step faster than this in one sample is implausible",
                                   span=(1e-3, 1e4))
    max_command_step_v: float = _f(2.5, "V", "nonnegative", doc="plant: a command that moves a joint's voltage by more than "
                                   "this from the last applied one in one sample is implausible (held, counted); 0 V is always "
                                   "accepted; 0 disables. 2.5 V = 2^11 DAC codes: any flip of the three top bits of a 14-bit "
                                   "code; the largest step of the shipped runs is 1.15 V", span=(0, 100))
    max_command_v: float = _f(10.0, "V", doc="plant: a command above this on any joint is implausible (the DAC's full "
                              "scale by default: never; set the rig's safe limit)", span=(1e-3, 100))
    stuck_effort_v: float = _f(2.0, "V", doc="controller: a joint's applied volts this far from those of the tick it last "
                               "moved (by more than stuck_motion_rad) are an effort the model says must move it", span=(1e-3, 100))
    stuck_motion_rad: float = _f(0.004, "rad", doc="controller: what counts as motion for the stuck-encoder check (about 5 "
                                 "counts of the rig's 8000-count encoder; the rig model moves a joint from rest by about nine "
                                 "times that in 0.1 s under 2 V more)", span=(1e-6, 1.0))
    stuck_time_s: float = _f(0.1, "s", "nonnegative", doc="controller: that effort without that motion for this long beyond "
                             "the input delay (simulated time) -> fault (encoder_stuck: the encoder stuck or disconnected, "
                             "or the joint blocked); 0 disables", span=(0, 1e5))
    e2e_fault_after: int = _f(5, "frames", doc="controller: this many rejected feedback frames in a row -> fault", span=(1, 1e6))
    feedback_timeout_s: float = _f(2.0, "s", doc="controller: no feedback for this long (wall time) once running -> fault", span=(1e-3, 1e5))
    error_passive_fault_s: float = _f(0.1, "s", "nonnegative", doc="controller: its CAN interface error-passive for this "
                                      "long (simulated time: its own ticks, so a deaf controller is left to "
                                      "feedback_timeout_s) -> fault (bus_error); 0 disables", span=(0, 1e5))

    def _validate(self) -> None:
        if self.joint_min_deg >= self.joint_max_deg:
            self._fail("joint_min_deg", f"must be below joint_max_deg = {self.joint_max_deg}, got {self.joint_min_deg}")


_SECTIONS = {
    "robot": RobotParams,
    "drive": DriveParams,
    "amplifier": AmplifierParams,
    "daq": DAQParams,
    "timing": TimingParams,
    "controller": ControllerParams,
    "predictor": PredictorParams,
    "trajectory": TrajectoryParams,
    "safety": SafetyParams,
}


@dataclass(frozen=True)
class Config:
    """All parameters of one experiment; both nodes load the same one."""

    robot: RobotParams = field(default_factory=RobotParams)
    drive: DriveParams = field(default_factory=DriveParams)
    amplifier: AmplifierParams = field(default_factory=AmplifierParams)
    daq: DAQParams = field(default_factory=DAQParams)
    timing: TimingParams = field(default_factory=TimingParams)
    controller: ControllerParams = field(default_factory=ControllerParams)
    predictor: PredictorParams = field(default_factory=PredictorParams)
    trajectory: TrajectoryParams = field(default_factory=TrajectoryParams)
    safety: SafetyParams = field(default_factory=SafetyParams)

    def __post_init__(self) -> None:
        """Checks across sections: the plant's watchdog counts whole samples."""
        Ts, w = self.timing.sample_time_s, self.safety.watchdog_s
        n = w / Ts
        if w and (n < 1 - 1e-9 or abs(n - round(n)) > 1e-6):
            raise ConfigError(f"safety.watchdog_s must be 0 (off) or a positive whole number of samples of "
                              f"timing.sample_time_s = {Ts:g} s, got {w:g}")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Config:
        """Build from nested dicts (as TOML gives); unknown keys raise ConfigError."""
        if not isinstance(data, dict):
            raise ConfigError(f"configuration must be a table of sections, got {type(data).__name__}")
        sections = {}
        for name, values in data.items():
            if name not in _SECTIONS:
                raise ConfigError(f"unknown section [{name}]; accepted: {', '.join(_SECTIONS)}")
            if not isinstance(values, dict):
                raise ConfigError(f"[{name}] must be a table, got {values!r}")
            sec = _SECTIONS[name]
            known = {f.name for f in dataclasses.fields(sec)}
            for key in values:
                if key not in known:
                    raise ConfigError(f"unknown key {name}.{key}; accepted: {', '.join(sorted(known))}")
            sections[name] = sec(**values)
        return cls(**sections)

    def replace(self, **sections: dict[str, Any]) -> Config:
        """A copy with some fields of some sections changed, e.g. ``timing={"delay_s": 0.02}``."""
        changed = {}
        for name, values in sections.items():
            if name not in _SECTIONS:
                raise ConfigError(f"unknown section [{name}]; accepted: {', '.join(_SECTIONS)}")
            current = dataclasses.asdict(getattr(self, name))
            unknown = set(values) - set(current)
            if unknown:
                raise ConfigError(f"unknown key {name}.{sorted(unknown)[0]}; accepted: {', '.join(sorted(current))}")
            current.update(values)
            changed[name] = _SECTIONS[name](**current)
        return dataclasses.replace(self, **changed)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Plain nested dict (tuples as lists), suitable for JSON or TOML."""
        return {name: {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(getattr(self, name)).items()} for name in _SECTIONS}


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def dump_config(cfg: Config) -> str:
    """The configuration as TOML text that :func:`load_config` reads back to an equal Config."""
    lines = []
    for name, values in cfg.to_dict().items():
        lines.append(f"[{name}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in values.items()]
        lines.append("")
    return "\n".join(lines)


def read_toml(path: str | Path, what: str) -> dict[str, Any]:
    """A TOML file as a dict; ConfigError (one line naming ``what`` and the file) when it is missing or invalid."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
        if text.startswith("\ufeff"):
            raise ConfigError(f"{what} {p} starts with a UTF-8 byte-order mark (BOM), which TOML does not allow: "
                              "save it as UTF-8 without a BOM")
        return tomllib.loads(text)
    except FileNotFoundError:
        raise ConfigError(f"{what} {p} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{what} {p} cannot be read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{what} {p} is not valid TOML: {exc}") from None


def parse_setting(text: str) -> tuple[str, Any]:
    """``"section.key=value"`` -> ("section.key", value), the value in TOML syntax (``0.02``, ``true``,
    ``[1, 2, 3]``, ``"x"``; a bare word such as ``scalar`` is a string). ConfigError (one line) otherwise."""
    name, eq, raw = text.partition("=")
    name, raw = name.strip(), raw.strip()
    if not eq or name.count(".") != 1 or not all(name.split(".")) or not raw:
        raise ConfigError(f"a setting is section.key=value (e.g. predictor.input_map=scalar), got {text!r}")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        if not raw.replace("-", "").replace("_", "").isalnum():
            raise ConfigError(f"{name}: {raw!r} is not a TOML value (a number, true/false, [a, b], or a word)") from None
        value = raw
    return name, value


def nest(settings: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """``{"section.key": value}`` -> ``{"section": {"key": value}}`` (for :meth:`Config.replace`)."""
    out: dict[str, dict[str, Any]] = {}
    for name, value in settings.items():
        section, _, key = name.partition(".")
        if not section or not key:
            raise ConfigError(f"a setting is named section.key (e.g. timing.delay_s), got {name!r}")
        out.setdefault(section, {})[key] = value
    return out


def load_config(path: str | Path | None) -> Config:
    """Load a TOML configuration file; ``None`` gives the defaults."""
    if path is None:
        return Config()
    return Config.from_dict(read_toml(path, "configuration file"))


#: what a plant overlay may change (section: keys, None for all): the rig's physics and its real input delay. The
#: sample time, the DAQ (it must match the DBC), the safety settings and the controller's sections are one for both.
PLANT_OVERLAY: dict[str, tuple[str, ...] | None] = {"robot": None, "drive": None, "amplifier": None,
                                                     "timing": ("delay_s", "substeps")}


def plant_config(base: Config, overlay: dict[str, dict[str, Any]] | None) -> Config:
    """The plant's configuration in a model-mismatch run: ``base`` (the controller's nominal model) with
    ``overlay`` applied (None or empty: ``base``). ConfigError (one line) for a section or key the plant may not
    change (:data:`PLANT_OVERLAY`), an unknown key or a value out of range."""
    if not overlay:
        return base
    for name, values in overlay.items():
        if name not in PLANT_OVERLAY or not isinstance(values, dict):
            raise ConfigError(f"[{name}] cannot differ between plant and controller; "
                              f"accepted: {', '.join(f'[{s}]' for s in PLANT_OVERLAY)}")
        keys = PLANT_OVERLAY[name]
        if keys is not None and (bad := sorted(set(values) - set(keys))):
            raise ConfigError(f"{name}.{bad[0]} cannot differ between plant and controller; "
                              f"accepted in [{name}]: {', '.join(keys)}")
    return base.replace(**overlay)


def load_plant_overlay(path: str | Path, base: Config) -> dict[str, dict[str, Any]]:
    """A ``--plant-config`` TOML file: the overlay, checked against ``base`` (see :func:`plant_config`)."""
    data = read_toml(path, "plant configuration file")
    try:
        plant_config(base, data)
    except ConfigError as exc:
        raise ConfigError(f"plant configuration {path}: {exc}") from None
    return data
