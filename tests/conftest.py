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


@pytest.fixture
def tolerant() -> tuple[str, ...]:
    """`delta-hil run` arguments for a real-time run whose subject is not the watchdog: the plant's 20 ms watchdog
    (and the controller's backlog limit, which follows it) would trip on a loaded machine's 20 ms stall and end the
    run in its safe state; 0.5 s does not (test_third_party gives the node itself the same, by a config file)."""
    return ("--set", "safety.watchdog_s=0.5")


def pytest_collection_modifyitems(config, items):
    """vcan (sja1000) tests skip where vcan0 (can0 and can1) are not up; with DELTA_HIL_REQUIRE_VCAN=1
    (DELTA_HIL_REQUIRE_SJA1000=1), inside the VM, they must run."""
    import os
    from pathlib import Path

    from delta_hil.core.buses import vcan_is_up

    need = {"vcan": (vcan_is_up("vcan0"), "DELTA_HIL_REQUIRE_VCAN", "no SocketCAN vcan0 here (run them with tools/vcan-vm)"),
            "sja1000": (all(Path(f"/sys/class/net/{i}/type").exists() for i in ("can0", "can1")), "DELTA_HIL_REQUIRE_SJA1000",
                        "no CAN controllers can0 and can1 here (run them with tools/vcan-vm --sja1000)")}
    for marker, (up, required, why) in need.items():
        if up:
            continue
        if os.environ.get(required) == "1":
            raise pytest.UsageError(f"{required}=1 but the interfaces of the {marker} tests are not up")
        for item in items:
            if marker in item.keywords:
                item.add_marker(pytest.mark.skip(reason=why))
