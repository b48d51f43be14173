"""Sensoray 626 model: bipolar DAC codes and wrapping quadrature encoder counters."""
from __future__ import annotations

import math
import operator

from delta_hil.model.params import DAQParams

__all__ = ["DAC", "Encoder"]


class DAC:
    """Two's-complement DAC: code k gives k * lsb volts, k in [-2^(bits-1), 2^(bits-1) - 1]."""

    def __init__(self, params: DAQParams | None = None) -> None:
        self.params = params or DAQParams()
        self.lsb = self.params.dac_lsb_v
        self.lo, self.hi = self.params.dac_code_range

    def check(self, code) -> int:
        """Validate one code; raises ValueError naming the accepted range."""
        try:
            k = operator.index(code)
        except TypeError:
            raise ValueError(f"DAC code must be an integer, got {code!r}") from None
        if not self.lo <= k <= self.hi:
            raise ValueError(f"DAC code {k} outside [{self.lo}, {self.hi}]")
        return k

    def volts(self, code: int) -> float:
        """Output voltage of a (valid) code [V]."""
        return code * self.lsb

    def code(self, volts: float) -> int:
        """Nearest code for volts; raises ValueError outside the DAC's range (no silent clamp)."""
        if not math.isfinite(volts):
            raise ValueError(f"DAC voltage must be finite, got {volts!r}")
        k = round(volts / self.lsb)
        if not self.lo <= k <= self.hi:
            raise ValueError(f"DAC voltage {volts} V outside [{self.lo * self.lsb}, {self.hi * self.lsb}] V")
        return k


class Encoder:
    """Incremental encoder and counter of one joint.

    The counter holds ``counter_preload`` at the start pose, which sits in the
    middle of a count (assumed), and counts round((theta - theta0) / q) with
    q = 2 pi / (lines * decoding) on the output shaft, or q / N on the motor
    shaft; it wraps modulo 2^counter_bits like the Sensoray 626 counters.
    """

    def __init__(self, params: DAQParams | None = None, gear_ratio: float = 1.0) -> None:
        p = self.params = params or DAQParams()
        shaft = gear_ratio if p.encoder_location == "motor" else 1.0
        self.counts_per_rad = p.encoder_lines * p.decoding * shaft / (2.0 * math.pi)
        self.modulus = 2**p.counter_bits

    def count(self, theta: float, theta0: float) -> int:
        """Raw (wrapped) counter value for link angle theta [rad]."""
        return (round((theta - theta0) * self.counts_per_rad) + self.params.counter_preload) % self.modulus

    def unwrap(self, raw: int, previous_total: int) -> int:
        """Total count nearest to previous_total that matches the wrapped raw value."""
        m = self.modulus
        delta = (raw - previous_total) % m
        if delta >= m // 2:
            delta -= m
        return previous_total + delta

    def angle(self, total: int, theta0: float) -> float:
        """Link angle [rad] of an unwrapped total count."""
        return theta0 + (total - self.params.counter_preload) / self.counts_per_rad
