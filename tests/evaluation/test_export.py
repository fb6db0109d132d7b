"""The OpenSCENARIO / OpenDRIVE export of a cut-in episode (transfusor_env/export/openscenario.py)."""

import json
import xml.etree.ElementTree as ET

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("scenariogeneration", reason="the 'export' extra is not installed")

import transfusor_env  # noqa: E402, F401  (registers the environments)
from transfusor_env.export.openscenario import (  # noqa: E402
    export_cut_in,
    export_name,
    quality_issues,
    schema_errors,
    write_openscenario,
)
from transfusor_env.export.recording import record_cut_in  # noqa: E402

# A close right cut-in the constant-speed ego crashes into (seed 0).
FAILURE = {"label": "car-right-over", "onset_gap": 3.0, "relative_speed": -5.0}
SEED = 0


@pytest.fixture(scope="module")
def failure():
    recording = record_cut_in(FAILURE, SEED)
    assert recording.metadata["cut_in"]["collided_with_cutter"]
    return recording


@pytest.fixture(scope="module")
def exported(failure, tmp_path_factory):
    """The failure written in every OpenSCENARIO 1.x version: minor version -> .xosc path."""
    folder = tmp_path_factory.mktemp("export")
    return {
        minor: write_openscenario(failure, folder, f"v{minor}", osc_minor_version=minor) for minor in range(4)
    }


def world_positions(element: ET.Element) -> list[tuple[float, float, float]]:
    return [(float(p.get("x")), float(p.get("y")), float(p.get("h"))) for p in element.iter("WorldPosition")]


def init_states(path) -> dict[str, tuple[tuple[float, float, float], float]]:
    """entity -> ((x, y, h), speed) of the Init."""
    states = {}
    for private in ET.parse(path).getroot().iter("Private"):
        (position,) = world_positions(private)
        speed = float(next(private.iter("AbsoluteTargetSpeed")).get("value"))
        states[private.get("entityRef")] = (position, speed)
    return states


@pytest.mark.slow
@pytest.mark.parametrize("minor", range(4))
def test_the_xosc_and_its_xodr_validate_against_the_asam_schemas(exported, minor):
    path = exported[minor]
    assert ET.parse(path).getroot().find("FileHeader").get("revMinor") == str(minor)
    assert schema_errors(path) == []
    assert schema_errors(path.with_suffix(".xodr")) == []
    road = ET.parse(path).getroot().find("RoadNetwork/LogicFile").get("filepath")
    assert road == path.with_suffix(".xodr").name  # beside it, relative: as esmini and CARLA read it


@pytest.mark.parametrize("minor", [0, 3])
def test_the_asam_quality_checker_passes_the_xosc(exported, minor):
    pytest.importorskip("qc_openscenario", reason="asam-qc-openscenarioxml is not installed")
    assert quality_issues(exported[minor]) == []


@pytest.mark.slow
def test_the_schema_check_finds_a_broken_file(exported, tmp_path):
    broken = tmp_path / "broken.xosc"
    text = exported[0].read_text(encoding="utf-8")
    broken.write_text(text.replace('<AbsoluteTargetSpeed value="', '<AbsoluteTargetSpeed speed="', 1))
    assert schema_errors(broken)
    road = tmp_path / "broken.xodr"
    road.write_text(
        exported[0].with_suffix(".xodr").read_text().replace('<lane id="-1" type="driving"', "<lane")
    )
    assert schema_errors(road)


def test_the_xodr_is_the_environments_highway(exported, failure):
    root = ET.parse(exported[0].with_suffix(".xodr")).getroot()
    (road,) = root.findall("road")
    lanes = road.findall("lanes/laneSection/right/lane")
    assert [int(lane.get("id")) for lane in lanes] == [-1, -2, -3]  # the benchmark's 3 lanes
    assert road.findall("lanes/laneSection/left/lane") == []
    assert all(lane.get("type") == "driving" and float(lane.find("width").get("a")) == 4.0 for lane in lanes)
    geometry = road.find("planView/geometry")
    assert float(road.get("length")) == float(geometry.get("length")) == 10_000.0
    # The reference line along the left edge of highway-env's lane 0 (its centre at y = 0).
    assert (float(geometry.get("x")), float(geometry.get("y")), float(geometry.get("hdg"))) == (0.0, 2.0, 0.0)
    assert geometry.find("line") is not None


def test_the_exported_initial_states_are_the_episodes(exported, failure):
    """Read back exactly: OpenSCENARIO's y and heading are highway-env's negated (+y to the left)."""
    env = gym.make("TransfusorCutIn-v0", config={"cut_in_scenario": FAILURE})
    env.reset(seed=SEED)
    core = env.unwrapped
    background = [v for v in core.road.vehicles if v is not core.vehicle and v is not core.cutter]
    vehicles = {"Ego": core.vehicle, "Cutter": core.cutter}
    vehicles.update({f"Vehicle{i}": vehicle for i, vehicle in enumerate(background, start=1)})
    states = init_states(exported[0])
    assert states.keys() == vehicles.keys()
    for name, vehicle in vehicles.items():
        (x, y, h), speed = states[name]
        assert (x, y, speed) == (vehicle.position[0], -vehicle.position[1], vehicle.speed), name
        assert h == pytest.approx(-vehicle.heading, abs=1e-12)
    cutter = (
        ET.parse(exported[0])
        .getroot()
        .find(".//ScenarioObject[@name='Cutter']/Vehicle/BoundingBox/Dimensions")
    )
    assert (float(cutter.get("length")), float(cutter.get("width"))) == (
        core.cutter.LENGTH,
        core.cutter.WIDTH,
    )


def test_every_vehicle_follows_its_recorded_path_at_every_simulation_step(exported, failure):
    root = ET.parse(exported[0]).getroot()
    for track in failure.tracks:
        group = root.find(f".//ManeuverGroup[@name='{track.name}Group']")
        assert group.find("Actors/EntityRef").get("entityRef") == track.name
        vertices = group.findall(".//Polyline/Vertex")
        assert [float(v.get("time")) for v in vertices] == failure.times  # 10 Hz, not only decisions
        positions = np.array(world_positions(group))
        np.testing.assert_array_equal(positions[:, 0], track.x)
        np.testing.assert_array_equal(positions[:, 1], -np.array(track.y))
        timing = group.find(".//FollowTrajectoryAction/TimeReference/Timing")
        assert timing.get("domainAbsoluteRelative") == "absolute"
    stop = root.find("Storyboard/StopTrigger//SimulationTimeCondition")
    assert float(stop.get("value")) == failure.times[-1]


@pytest.mark.slow
def test_a_failure_exports_from_its_replay_scenario_with_what_replays_it(failure, tmp_path):
    replay = failure.metadata["cut_in_scenario"]
    stored = json.loads(json.dumps(replay))  # as the stress test's failure list holds it
    path = export_cut_in(stored, SEED, tmp_path)
    assert path.suffix == ".xosc" and path.with_suffix(".xodr").is_file()
    assert path.stem == export_name(replay, SEED)  # the same failure, the same name
    assert schema_errors(path) == []
    parameters = {
        p.get("name"): p.get("value") for p in ET.parse(path).getroot().iter("ParameterDeclaration")
    }
    assert parameters["Crashed"] == "true" and int(parameters["Seed"]) == SEED
    assert json.loads(parameters["TransfusorCutInScenario"]) == stored
    original = ET.parse(export_cut_in(FAILURE, SEED, tmp_path, name="sampled")).getroot()
    replayed = ET.parse(path).getroot()
    assert world_positions(replayed.find("Storyboard")) == world_positions(original.find("Storyboard"))


@pytest.mark.slow
def test_an_external_ego_has_its_initial_state_only(failure, tmp_path):
    path = write_openscenario(failure, tmp_path, "external", ego="external", osc_minor_version=3)
    root = ET.parse(path).getroot()
    assert root.find(".//ManeuverGroup[@name='EgoGroup']") is None
    assert root.find(".//ManeuverGroup[@name='CutterGroup']") is not None
    assert "Ego" in init_states(path)
    ego = root.find(".//ScenarioObject[@name='Ego']/Vehicle/Properties/Property")
    assert (ego.get("name"), ego.get("value")) == ("type", "ego_vehicle")  # CARLA ScenarioRunner's ego
    assert schema_errors(path) == []


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"ego": "policy"}, "ego must be one of recorded, external"),
        ({"osc_minor_version": 4}, "osc_minor_version must be one of"),
        ({"name": "../elsewhere"}, "name must be a file stem"),
    ],
)
def test_bad_export_arguments_are_refused(failure, tmp_path, kwargs, message):
    with pytest.raises(ValueError, match=message):
        write_openscenario(failure, tmp_path, **{"name": "x", **kwargs})


@pytest.mark.slow
def test_the_command_line_exports_a_failure_record(failure, tmp_path, capsys):
    from transfusor_env.cli import main

    record = {"cut_in_scenario": failure.metadata["cut_in_scenario"], "seed": SEED}
    (tmp_path / "failure.json").write_text(json.dumps(record))
    out = tmp_path / "out"
    argv = ["export-scenario", "--scenario", str(tmp_path / "failure.json"), "--out", str(out)]
    assert main([*argv, "--policy", "constant", "--osc-version", "1.3", "--name", "failure"]) == 0
    assert f"openscenario: {out / 'failure.xosc'}" in capsys.readouterr().out
    assert schema_errors(out / "failure.xosc") == [] and schema_errors(out / "failure.xodr") == []
    parameters = {
        p.get("name"): p.get("value")
        for p in ET.parse(out / "failure.xosc").getroot().iter("ParameterDeclaration")
    }
    assert parameters["Crashed"] == "true"
    assert main(["export-scenario", "--scenario", json.dumps(FAILURE), "--out", str(out)]) == 2
    assert "--seed is needed" in capsys.readouterr().err
    assert (
        main(["export-scenario", "--scenario", json.dumps(FAILURE), "--seed", "-1", "--out", str(out)]) == 2
    )
    bad = {**FAILURE, "trajectory": [[1.0, 2.0]]}
    assert main(["export-scenario", "--scenario", json.dumps(bad), "--seed", "0", "--out", str(out)]) == 2
    assert "trajectory" in capsys.readouterr().err
