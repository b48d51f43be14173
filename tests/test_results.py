"""The nodes' results files: one dataclass each, the same for the node that writes it and the launcher that reads it."""
import dataclasses
import json

from delta_hil.runtime.results import VERSION, ControllerResults, PlantResults


def test_what_a_node_writes_reads_back_field_for_field(tmp_path):
    plant = PlantResults(status="completed", reason="", ticks=15000, mode="realtime", wall_s=15.2, missed_commands=3,
                         watchdog={"state": "armed", "trips": []}, rx={"sent": {"Feedback1": 15000}, "rejected": {"crc": 2}},
                         id_conflict={"at_s": 1.0, "reason": "two senders"})
    (tmp_path / "plant.json").write_text(plant.to_json())
    back = PlantResults.read(tmp_path / "plant.json")
    assert back.written
    assert back == plant
    assert back.rejected == {"crc": 2}
    data = json.loads((tmp_path / "plant.json").read_text())
    assert data["version"] == VERSION
    assert "written" not in data  # what is on disk, not how it was read


def test_a_missing_foreign_or_other_version_file_reads_as_not_written(tmp_path):
    assert not ControllerResults.read(tmp_path / "none.json").written
    for text in ("not json", "[1, 2]", json.dumps({"status": "completed", "version": VERSION + 1}),
                 json.dumps({"status": "completed", "version": VERSION, "surprise": 1})):
        (tmp_path / "c.json").write_text(text)
        got = ControllerResults.read(tmp_path / "c.json")
        assert not got.written
        assert got == ControllerResults()
    defaults = ControllerResults()
    assert defaults.status is None
    assert defaults.b0 is None
    assert defaults.rejected == {}  # nothing a run did not say


def test_a_controllers_file_is_not_a_plants():
    plant_only = {f.name for f in dataclasses.fields(PlantResults)} - {f.name for f in dataclasses.fields(ControllerResults)}
    assert {"missed_commands", "watchdog", "wall_s"} <= plant_only
