"""Shared fixtures: parameter sets used across the tests."""
import pytest

from delta_hil.core.params import Config


@pytest.fixture
def cfg() -> Config:
    return Config()


@pytest.fixture
def ideal_cfg() -> Config:
    """No friction, no ripple, no back EMF (for energy conservation)."""
    return Config().replace(
        drive={"coulomb": 0.0, "stribeck_peak": 0.0, "viscous": 0.0, "ripple_amplitude": 0.0, "K2": 0.0},
    )


def pytest_collection_modifyitems(config, items):
    """vcan tests skip where vcan0 is not up; with DELTA_HIL_REQUIRE_VCAN=1 (inside the VM) they must run."""
    import os

    from delta_hil.core.buses import vcan_is_up

    if vcan_is_up("vcan0"):
        return
    if os.environ.get("DELTA_HIL_REQUIRE_VCAN") == "1":
        raise pytest.UsageError("DELTA_HIL_REQUIRE_VCAN=1 but vcan0 is not up")
    mark = pytest.mark.skip(reason="no SocketCAN vcan0 here (run them with tools/vcan-vm)")
    for item in items:
        if "vcan" in item.keywords:
            item.add_marker(mark)
