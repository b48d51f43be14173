"""Shared fixtures: parameter sets used across the tests."""
import pytest

from delta_hil.params import Config


@pytest.fixture
def cfg() -> Config:
    return Config()


@pytest.fixture
def ideal_cfg() -> Config:
    """No friction, no ripple, no back EMF (for energy conservation)."""
    return Config().replace(
        drive={"coulomb": 0.0, "stribeck_peak": 0.0, "viscous": 0.0, "ripple_amplitude": 0.0, "K2": 0.0},
    )
