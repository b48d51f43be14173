"""delta-hil doctor against links as iproute2 prints them (`ip -details -json link show dev can0`)."""
import shutil

import pytest

from delta_hil.app.cli import main
from delta_hil.app.doctor import diagnose
from delta_hil.bus.protocol import load_database, worst_case_bus_load


def _can(bitrate=1_000_000, restart_ms=100, txqlen=100, state="ERROR-ACTIVE", up=True, tx=0, rx=0):
    """A CAN link in iproute2's JSON layout (ip/iplink_can.c: state, berr_counter, restart_ms, bittiming)."""
    return {"ifname": "can0", "flags": ["NOARP", "UP", "LOWER_UP", "ECHO"] if up else ["NOARP", "ECHO"],
            "operstate": "UP" if up else "DOWN", "txqlen": txqlen, "link_type": "can",
            "linkinfo": {"info_kind": "can", "info_data": {
                "ctrlmode": [], "state": state, "berr_counter": {"tx": tx, "rx": rx}, "restart_ms": restart_ms,
                "bittiming": {"bitrate": bitrate, "sample_point": "0.875", "tq": 125}}}}


def test_a_rig_ready_link_is_all_ok():
    found = diagnose(_can(), load_database())
    assert [f.level for f in found] == ["ok"] * len(found)
    assert len(found) == 4


def test_the_mistakes_users_make_are_named_with_their_fix():
    db = load_database()
    load_250k, _ = worst_case_bus_load(db, 250_000)
    found = diagnose(_can(bitrate=250_000, restart_ms=0, txqlen=10, state="ERROR-PASSIVE", tx=128), db)
    by = {f.what.split()[0]: f for f in found}
    assert by["bitrate"].level == "fail"
    assert f"{load_250k:.0f} %" in by["bitrate"].what
    assert "bitrate 1000000" in by["bitrate"].fix
    assert by["txqueuelen"].level == "warn"
    assert "ENOBUFS" in by["txqueuelen"].what
    assert "txqueuelen 100" in by["txqueuelen"].fix
    assert by["restart-ms"].level == "warn"
    assert "restart-ms 100" in by["restart-ms"].fix
    assert by["state"].level == "warn"
    assert "tx 128" in by["state"].what
    assert "terminated" in by["state"].fix
    off = {f.what.split()[0]: f for f in diagnose(_can(state="BUS-OFF", up=True), db)}
    assert off["state"].level == "fail"
    assert off["state"].fix.endswith("type can restart")
    down = {f.what.split()[-1]: f for f in diagnose(_can(up=False), db)}
    assert down["down"].level == "fail"
    assert "up type can bitrate 1000000" in down["down"].fix


def test_a_500k_bus_is_a_warning_and_a_vcan_says_it_has_no_wire():
    db = load_database()
    half = {f.what.split()[0]: f for f in diagnose(_can(bitrate=500_000), db)}
    assert half["bitrate"].level == "warn"  # 86 %: it carries the frames but they wait for the bus
    vcan = diagnose({"ifname": "vcan0", "flags": ["NOARP", "UP", "LOWER_UP"], "operstate": "UNKNOWN", "txqlen": 1000,
                     "link_type": "none", "linkinfo": {"info_kind": "vcan"}}, db)
    assert vcan[0].level == "warn"
    assert "no wire" in vcan[0].what
    assert all(f.level != "fail" for f in vcan)


def test_doctor_refuses_what_it_cannot_read_with_one_line(capsys):
    assert main(["doctor", "-c", "no-such-if0"]) == 2
    assert main(["doctor", "-i", "pcan", "-c", "PCAN_USBBUS1"]) == 2
    err = capsys.readouterr().err
    assert "no network interface 'no-such-if0'" in err
    assert "SocketCAN links only" in err
    assert "Traceback" not in err


@pytest.mark.skipif(shutil.which("ip") is None, reason="no ip command (iproute2)")
def test_doctor_on_a_link_that_is_not_can_fails(capsys):
    assert main(["doctor", "-c", "lo"]) == 1
    assert "not a CAN interface" in capsys.readouterr().out


@pytest.mark.skipif(shutil.which("ip") is None, reason="no ip command (iproute2)")
def test_doctor_json_on_stdout_says_what_the_lines_say(capsys):
    import json

    assert main(["doctor", "-c", "lo"]) == 1
    lines = capsys.readouterr().out
    assert main(["doctor", "-c", "lo", "--json", "-"]) == 1
    result = json.loads(capsys.readouterr().out)
    assert result["channel"] == "lo"
    assert result["ready"] is False
    assert [f["level"] for f in result["findings"]]
    assert all(f["what"] in lines for f in result["findings"])


def test_doctor_without_a_channel_checks_every_can_link_here_and_says_how_to_make_one_when_there_is_none(
        capsys, monkeypatch):
    """``delta-hil doctor`` alone used to stop at "the following arguments are required: -c/--channel": it checks
    each SocketCAN link ``ip link`` lists (not the others), and where there is none says how to make a vcan0."""
    from delta_hil.app import doctor

    vcan = {"ifname": "vcan0", "flags": ["NOARP", "UP", "LOWER_UP"], "operstate": "UNKNOWN", "txqlen": 0,
            "link_type": "none", "linkinfo": {"info_kind": "vcan"}}
    lo = {"ifname": "lo", "flags": ["LOOPBACK", "UP"], "operstate": "UNKNOWN", "txqlen": 1000, "link_type": "loopback"}
    monkeypatch.setattr(doctor, "_ip_links", lambda *dev: [lo, _can(bitrate=125_000), vcan])
    assert main(["doctor"]) == 1  # can0 at 125 kbit/s cannot carry the protocol
    out = capsys.readouterr().out
    assert "can0: must be fixed before a run" in out
    assert "vcan0: ready (see the warnings)" in out
    assert "lo" not in out.split()
    monkeypatch.setattr(doctor, "_ip_links", lambda *dev: [lo])
    assert main(["doctor"]) == 1
    out = capsys.readouterr().out
    assert out.startswith("no SocketCAN interface here")
    assert doctor.make_vcan() in out


@pytest.mark.skipif(shutil.which("ip") is None, reason="no ip command (iproute2)")
def test_doctor_on_a_vcan_that_is_not_there_says_how_to_make_it(capsys):
    assert main(["doctor", "-c", "vcan9"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "no network interface 'vcan9' here" in err[0]
    assert "sudo modprobe vcan && sudo ip link add dev vcan9 type vcan && sudo ip link set up vcan9" in err[0]
