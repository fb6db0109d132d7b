"""A cut-in episode as ASAM OpenSCENARIO 1.x (.xosc) with its road as ASAM OpenDRIVE 1.7 (.xodr).

Written with `scenariogeneration <https://pypi.org/project/scenariogeneration/>`_ (the optional
extra ``export``), so that a failure found in TransfusorCutIn-v0 can be watched and replayed in
esmini or CARLA's ScenarioRunner:

- the road: the environment's straight multi-lane highway, its lanes' count, width and length
  (highway-env's lane 0, the leftmost, is OpenDRIVE's lane -1; right-hand traffic);
- every vehicle of the episode (the ego ``Ego``, the cutter ``Cutter``, the background
  ``Vehicle1``, ...) with its size and category, its initial position, heading and speed in the
  Init, and its recorded motion as a ``FollowTrajectoryAction`` along a polyline of its positions
  and headings at every simulation step, timed absolutely (``ReferenceContext.absolute``).

The ego is replayed as recorded by default: the failure is what this ego did against this cutter,
and only its recorded path reproduces the failure (the crash, its time and place) in another
simulator, whose own drivers would not act as the policy did. ``ego="external"`` writes the ego's
initial state only, for a user's own driver (an external controller in esmini, CARLA's ego
agent) to face the recorded cutter and traffic. Either way the ego carries CARLA's
``type = ego_vehicle`` property.

Frames: highway-env's +y is the driver's right and its heading is clockwise; OpenSCENARIO's +y is
the left and its heading counter-clockwise: y and h change sign, x and the speeds are kept (the
numbers are written as Python's shortest repr, so they read back exactly). A vehicle's
reference point is its centre, as in highway-env.

:func:`schema_errors` checks a written file against the XSD schemas scenariogeneration ships
(OpenSCENARIO 1.0-1.3, OpenDRIVE 1.7), offline.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import math
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from functools import lru_cache
from pathlib import Path

from transfusor_env.export.recording import ActorFactory, EpisodeRecording, Track, record_cut_in
from transfusor_env.files import replace_together
from transfusor_env.limits import MAX_HIGHD_ACCELERATION, MAX_TRAJECTORY_SPEED

EGO_MODES = ("recorded", "external")
OSC_MINOR_VERSIONS = (0, 1, 2, 3)
OPENDRIVE_MINOR_VERSION = 7  # the OpenDRIVE schema scenariogeneration ships
HEIGHT = {"car": 1.5, "truck": 3.5}  # m, the bounding boxes' heights (highway-env's vehicles are flat)
WHEEL_DIAMETER = {"car": 0.7, "truck": 1.0}  # m
INSTALL = "the OpenSCENARIO export needs the 'export' extra: pip install 'transfusor-env[export]'"


def _xosc():
    try:
        from scenariogeneration import xodr, xosc
    except ImportError as error:
        raise ImportError(f"{INSTALL} ({error})") from None
    return xosc, xodr


def _osc_y(y: float) -> float:
    return -y + 0.0  # + 0.0: no -0.0 in the file


def _osc_heading(heading: float) -> float:
    """highway-env's clockwise heading as OpenSCENARIO's counter-clockwise one, in (-pi, pi]."""
    h = math.remainder(-heading, 2 * math.pi)
    return h + 0.0


def _road(recording: EpisodeRecording, name: str):
    """The OpenDRIVE road of the recording's lanes: parallel straight lanes along +x, equally wide."""
    xosc, xodr = _xosc()
    lanes = recording.lanes
    width = lanes[0].width
    start_x, end_x = lanes[0].start[0], lanes[0].end[0]
    for index, lane in enumerate(lanes):
        along_x = lane.start[1] == lane.end[1] and lane.end[0] > lane.start[0]
        same_span = (lane.start[0], lane.end[0], lane.width) == (start_x, end_x, width)
        adjacent = abs(lane.start[1] - (lanes[0].start[1] + index * width)) < 1e-9
        if not (along_x and same_span and adjacent):
            raise ValueError(
                "the export writes highway-env's straight highway (parallel lanes along +x, equally wide, "
                f"side by side); lane {index} is {lane}"
            )
    road = xodr.create_road(
        xodr.Line(end_x - start_x), id=1, left_lanes=0, right_lanes=len(lanes), lane_width=width
    )
    # The reference line runs along the left edge of highway-env's lane 0.
    road.planview.set_start_point(start_x, _osc_y(lanes[0].start[1] - width / 2), 0.0)
    opendrive = xodr.OpenDrive(name, revMinor=str(OPENDRIVE_MINOR_VERSION))
    opendrive.add_road(road)
    opendrive.adjust_roads_and_lanes()
    return opendrive


def _vehicle(track: Track):
    xosc, _ = _xosc()
    kind = "truck" if track.vehicle_type == "truck" else "car"
    height, wheel = HEIGHT[kind], WHEEL_DIAMETER[kind]
    axle = 0.3 * track.length
    track_width = max(track.width - 0.3, 0.5)
    vehicle = xosc.Vehicle(
        f"{kind}_{track.length:g}x{track.width:g}",
        xosc.VehicleCategory.truck if kind == "truck" else xosc.VehicleCategory.car,
        xosc.BoundingBox(track.width, track.length, height, 0.0, 0.0, height / 2),
        xosc.Axle(0.5, wheel, track_width, axle, wheel / 2),
        xosc.Axle(0.0, wheel, track_width, -axle, wheel / 2),
        MAX_TRAJECTORY_SPEED,
        MAX_HIGHD_ACCELERATION,
        MAX_HIGHD_ACCELERATION,
    )
    if track.role == "ego":
        vehicle.add_property("type", "ego_vehicle")  # CARLA ScenarioRunner's ego
    return vehicle


def _position(track: Track, step: int):
    xosc, _ = _xosc()
    return xosc.WorldPosition(
        track.x[step], _osc_y(track.y[step]), 0.0, _osc_heading(track.heading[step]), 0.0, 0.0
    )


def _replay_group(track: Track, times: list[float], minor: int):
    """The track's recorded motion: a polyline of its poses at every recorded time, followed by position."""
    xosc, _ = _xosc()
    polyline = xosc.Polyline(list(times), [_position(track, step) for step in range(len(times))])
    trajectory = xosc.Trajectory(f"{track.name}Trajectory", False)
    trajectory.add_shape(polyline)
    action = xosc.FollowTrajectoryAction(
        trajectory, xosc.FollowingMode.position, xosc.ReferenceContext.absolute, 1, 0
    )
    event = xosc.Event(
        f"{track.name}Replay", xosc.Priority.overwrite if minor < 2 else xosc.Priority.override
    )
    event.add_action(f"{track.name}FollowsRecording", action)
    event.add_trigger(_at_time(f"{track.name}Starts", 0.0, xosc.ConditionEdge.none))
    maneuver = xosc.Maneuver(f"{track.name}Maneuver")
    maneuver.add_event(event)
    group = xosc.ManeuverGroup(f"{track.name}Group")
    group.add_actor(track.name)
    group.add_maneuver(maneuver)
    return group


def _at_time(name: str, time: float, edge, kind: str = "start"):
    xosc, _ = _xosc()
    condition = xosc.SimulationTimeCondition(time, xosc.Rule.greaterThan)
    return xosc.ValueTrigger(name, 0, edge, condition, kind)


def _number(value: object) -> str:
    """A number as xsd:double spells it (INF, -INF, NaN)."""
    value = float(value)
    if math.isnan(value):
        return "NaN"
    if math.isinf(value):
        return "INF" if value > 0 else "-INF"
    return repr(value)


def _parameters(metadata: Mapping, minor: int):
    """What the episode was, as parameters: the replay's scenario and seed, and its outcome."""
    xosc, _ = _xosc()
    integer = xosc.ParameterType.integer if minor < 2 else xosc.ParameterType.int  # renamed in 1.2
    declarations = xosc.ParameterDeclarations()
    scenario, event = metadata.get("cut_in_scenario") or {}, metadata.get("cut_in") or {}
    string, double, boolean = xosc.ParameterType.string, xosc.ParameterType.double, xosc.ParameterType.boolean
    rows = [
        ("Seed", integer, str(int(metadata.get("seed", 0)))),
        ("Label", string, str(event.get("label", scenario.get("label", "")))),
        ("GapAtStart", double, _number(event.get("gap_at_start", float("nan")))),
        ("RelativeSpeedAtStart", double, _number(event.get("relative_speed_at_start", float("nan")))),
        ("Crashed", boolean, "true" if event.get("collided_with_cutter") else "false"),
        ("CollidedWithOther", boolean, "true" if event.get("collided_with_other") else "false"),
        ("MinTTC", double, _number(event.get("min_ttc", float("inf")))),
        # The config["cut_in_scenario"] that replays the episode (with the seed) in TransfusorCutIn-v0.
        ("TransfusorCutInScenario", string, json.dumps(scenario, sort_keys=True)),
    ]
    for name, kind, value in rows:
        declarations.add_parameter(xosc.Parameter(name, kind, value))
    return declarations


def write_openscenario(
    recording: EpisodeRecording,
    out_dir: str | Path,
    name: str,
    *,
    ego: str = "recorded",
    osc_minor_version: int = 0,
) -> Path:
    """Write ``out_dir/name.xosc`` and its road ``out_dir/name.xodr`` (together); the .xosc's path.

    :param recording: the episode (:func:`~transfusor_env.export.recording.record_cut_in`)
    :param name: the files' stem
    :param ego: "recorded" (the ego follows its recorded path: the failure reproduces) or
        "external" (its initial state only, for another driver)
    :param osc_minor_version: OpenSCENARIO 1.x's x: 0 (CARLA ScenarioRunner's) to 3
    """
    if ego not in EGO_MODES:
        raise ValueError(f"ego must be one of {', '.join(EGO_MODES)}, got {ego!r}")
    if osc_minor_version not in OSC_MINOR_VERSIONS:
        raise ValueError(f"osc_minor_version must be one of {OSC_MINOR_VERSIONS}, got {osc_minor_version!r}")
    if not name or Path(name).name != name:
        raise ValueError(f"name must be a file stem (no folder), got {name!r}")
    xosc, _ = _xosc()
    out_dir = Path(out_dir)
    xosc_path, xodr_path = out_dir / f"{name}.xosc", out_dir / f"{name}.xodr"
    opendrive = _road(recording, name)

    entities, init = xosc.Entities(), xosc.Init()
    step = xosc.TransitionDynamics(xosc.DynamicsShapes.step, xosc.DynamicsDimension.time, 0)
    act = xosc.Act("Replay", _at_time("ReplayStarts", 0.0, xosc.ConditionEdge.none))
    for track in recording.tracks:
        entities.add_scenario_object(track.name, _vehicle(track))
        init.add_init_action(track.name, xosc.TeleportAction(_position(track, 0)))
        init.add_init_action(track.name, xosc.AbsoluteSpeedAction(track.speed[0], step))
        if track.role != "ego" or ego == "recorded":
            act.add_maneuver_group(_replay_group(track, recording.times, osc_minor_version))
    story = xosc.Story("CutIn")
    story.add_act(act)
    end = recording.times[-1]
    storyboard = xosc.StoryBoard(init, _at_time("EpisodeEnds", end, xosc.ConditionEdge.rising, "stop"))
    storyboard.add_story(story)
    metadata = recording.metadata
    event = metadata.get("cut_in") or {}
    description = (
        f"{metadata.get('env_id', 'TransfusorCutIn-v0')} seed {metadata.get('seed')}: a {event.get('label')} "
        f"cut-in, gap {event.get('gap_at_start', float('nan')):.2f} m, relative speed "
        f"{event.get('relative_speed_at_start', float('nan')):.2f} m/s; "
        + (
            "the ego crashed into the cutter"
            if event.get("collided_with_cutter")
            else "no crash with the cutter"
        )
    )
    scenario = xosc.Scenario(
        description,
        "transfusor-env",
        _parameters(metadata, osc_minor_version),
        entities,
        storyboard,
        xosc.RoadNetwork(roadfile=xodr_path.name),  # relative to the .xosc, as esmini and CARLA read it
        xosc.Catalog(),
        osc_minor_version=osc_minor_version,
        creation_date=datetime.datetime.now().replace(microsecond=0),
    )
    replace_together(
        {
            xodr_path: lambda temporary: opendrive.write_xml(str(temporary)),
            xosc_path: lambda temporary: scenario.write_xml(str(temporary)),  # last: it names the road
        }
    )
    return xosc_path


def export_name(scenario: Mapping, seed: int, env_config: Mapping | None = None) -> str:
    """A file stem for an episode: its label, seed and a digest of what it replays from."""
    key = json.dumps(
        {"scenario": scenario, "seed": int(seed), "env_config": env_config or {}},
        sort_keys=True,
        default=repr,
    )
    label = str(scenario.get("label", "cut-in")) if isinstance(scenario.get("label"), str) else "cut-in"
    return f"cut_in_{label}_seed{int(seed)}_{hashlib.sha256(key.encode()).hexdigest()[:10]}"


def export_cut_in(
    scenario: dict,
    seed: int,
    out_dir: Path,
    *,
    env_config: dict | None = None,
    make_actor: ActorFactory | None = None,
    ego: str = "recorded",
    name: str | None = None,
    osc_minor_version: int = 0,
) -> Path:
    """Run (or replay) a seeded TransfusorCutIn-v0 episode and write it as .xosc + .xodr; the .xosc's path.

    :param scenario: the episode's ``config["cut_in_scenario"]`` (a failure's, with its recorded
        ``"trajectory"``, replays it bit for bit)
    :param seed: the reset's seed
    :param out_dir: the folder to write to (created)
    :param env_config: the rest of the environment's config
    :param make_actor: the environment -> the ego's policy (observation -> action): the policy that
        failed; None: an ego that keeps its lane and target speed
    :param ego: "recorded" or "external" (:func:`write_openscenario`)
    :param name: the files' stem; None: :func:`export_name` of the replayed scenario
    :param osc_minor_version: OpenSCENARIO 1.x's x (0: 1.0, the version CARLA reads)
    """
    recording = record_cut_in(scenario, seed, env_config=env_config, make_actor=make_actor)
    if name is None:
        name = export_name(recording.metadata["cut_in_scenario"], seed, env_config)
    return write_openscenario(recording, out_dir, name, ego=ego, osc_minor_version=osc_minor_version)


@lru_cache(maxsize=8)
def _schema(filename: str):
    import importlib.metadata

    import xmlschema

    try:
        files = importlib.metadata.files("scenariogeneration") or []
    except importlib.metadata.PackageNotFoundError:
        raise ImportError(INSTALL) from None
    for file in files:
        if file.parent.name == "schemas" and file.name == filename:
            return xmlschema.XMLSchema(str(file.locate()))
    raise FileNotFoundError(f"scenariogeneration ships no schema {filename} (it ships them from 0.16.4)")


def schema_errors(path: str | Path) -> list[str]:
    """The XSD validation errors of a written .xosc (by its FileHeader's revMinor) or .xodr (OpenDRIVE
    1.7); empty if it is valid. Offline: the schemas are scenariogeneration's."""
    root = ET.parse(path).getroot()
    if root.tag == "OpenSCENARIO":
        header = root.find("FileHeader")
        major, minor = header.get("revMajor"), header.get("revMinor")
        if major != "1" or minor not in {str(v) for v in OSC_MINOR_VERSIONS}:
            return [f"OpenSCENARIO {major}.{minor}: this checks 1.0 to 1.3"]
        schema = _schema(f"OpenSCENARIO_1_{'3_1' if minor == '3' else minor}.xsd")
    elif root.tag == "OpenDRIVE":
        schema = _schema(f"opendrive_1{OPENDRIVE_MINOR_VERSION}_core.xsd")
    else:
        return [f"{path}: root element {root.tag!r} is neither OpenSCENARIO nor OpenDRIVE"]
    return [str(error) for error in schema.iter_errors(str(path))]


def quality_issues(path: str | Path) -> list[str]:
    """The ASAM Quality Checker's findings on a written .xosc (``asam-qc-openscenarioxml``, offline):
    its issues and the checks that could not run; empty if it passes. Checks other than the XML,
    header and schema ones are defined from OpenSCENARIO 1.2 on and skipped for older files."""
    try:
        from qc_baselib import Configuration, Result, StatusType
        from qc_openscenario import constants
        from qc_openscenario.main import run_checks
    except ImportError as error:
        raise ImportError(f"{INSTALL} ({error})") from None
    config = Configuration()
    config.set_config_param("InputFile", str(path))
    result = Result()
    result.register_checker_bundle(
        name=constants.BUNDLE_NAME, description="OpenSCENARIO checker bundle", version="1", summary=""
    )
    result.set_result_version(version="1.0.0")
    run_checks(config, result)
    findings = []
    for checker in result.get_checker_bundle_result(constants.BUNDLE_NAME).checkers:
        if checker.status == StatusType.ERROR:
            findings.append(f"{checker.checker_id}: could not run: {checker.summary}")
        findings += [f"{checker.checker_id}: {issue.description}" for issue in checker.issues]
    return findings
