import json

import gymnasium as gym
import pytest

import transfusor_env  # noqa: F401
from transfusor_agents.reference_drivers import ConstantDriver, IDMDriver, reference_driver
from transfusor_agents.stress_results import Cell, summarise
from transfusor_agents.stress_test import (
    Task,
    _init_worker,
    main,
    make_actor,
    naturalistic_estimate,
    resolve_policy_name,
    run_episode,
    stress_test,
)

TINY = {"gaps": [8.0], "relative_speeds": [-10.0, 0.0], "labels": ["highway-env", "car-left-over"]}
CELL_KEYS = {"label", "gap", "relative_speed", "episodes", "crashes", "crash_probability", "min_ttc"}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("stress")
    document = stress_test(
        ["idm", "constant"],
        suite="all",
        episodes=2,
        out=out,
        workers=2,
        progress=False,
        plain_episodes=3,
        **TINY,
    )
    return out, document


@pytest.mark.slow
def test_document_follows_the_schema_and_counts_per_event(run):
    out, document = run
    assert set(document) >= {"suite", "grid", "action_space", "policies"} and document["suite"] == "all"
    assert document["action_space"]["cut-in"]["target_speeds"][0] == 0.0
    # One ego in both suites: a policy meets plain traffic at the frequency it meets cut-ins.
    assert document["action_space"]["plain"] == document["action_space"]["cut-in"]
    for name in ("idm", "constant"):
        policy = document["policies"][name]
        assert len(policy["cells"]) == 4 and all(set(cell) >= CELL_KEYS for cell in policy["cells"])
        for cell in policy["cells"]:
            p = cell["crash_probability"]
            assert cell["episodes"] == 2 and p["low"] <= p["value"] == cell["crashes"] / 2 <= p["high"]
            assert set(cell["min_ttc"]) == {"0.1", "0.5", "0.9"}
        assert set(policy["by_aggressiveness"]) == {"over", "highway-env"}
        assert policy["by_aggressiveness"]["over"]["episodes"] == 4
        assert set(policy["plain"]) >= {"episodes", "crashes", "crash_probability", "mean_speed"}
        assert policy["plain"]["episodes"] == 3
        assert "naturalistic" not in policy  # a grid over a subset of labels has no naturalistic weights
    # A 8 m gap closing at 10 m/s is a crash for a constant-speed ego whatever the label.
    constant = {(c["label"], c["relative_speed"]): c for c in document["policies"]["constant"]["cells"]}
    assert constant["highway-env", -10.0]["crashes"] == 2 and constant["highway-env", 0.0]["crashes"] == 0
    for path in (
        "stress_test.json",
        "comparison.md",
        "min_ttc.png",
        "idm/crash_heat_map.png",
        "idm/stress_test.md",
    ):
        assert (out / path).is_file()
    assert json.loads((out / "stress_test.json").read_text()) == document


@pytest.mark.slow
def test_same_seeds_reproduce_an_episode_whatever_the_process(run):
    _, document = run
    _init_worker({})
    cell = next(c for c in document["policies"]["idm"]["cells"] if c["label"] == "car-left-over")
    tasks = [Task("idm", "cut-in", "car-left-over", cell["gap"], cell["relative_speed"], k, 0 + 1000 * 2 + k)
             for k in range(2)]  # fmt: skip
    first, second = ([{k: v for k, v in run_episode(task).items() if k != "cpu_s"} for task in tasks]
                     for _ in range(2))  # fmt: skip
    assert first == second
    assert cell["crashes"] == sum(r["crashed"] for r in first)
    lowest = cell["min_ttc"]["0.1"]  # null in JSON: never on a collision course
    assert (float("inf") if lowest is None else lowest) == pytest.approx(min(r["min_ttc"] for r in first))


def test_naturalistic_estimate_weights_cells_by_the_measured_cut_ins():
    def outcome(crashed: bool) -> dict:
        return {"crashed": crashed, "collided_with_cutter": crashed, "peak_deceleration": 3.0, "min_ttc": 2.0,
                "time_ttc_below_1_5": 0.0, "distance_km": 0.1}  # fmt: skip

    cells = [
        Cell("highway-env", 10.0, -5.0, summarise([outcome(k < 5) for k in range(10)])),
        Cell("highway-env", 30.0, -5.0, summarise([outcome(False)] * 10)),
    ]
    episodes = [outcome(False)] * 20
    measurement = {
        "distance_km": 100.0,
        "cut_ins": [{"label": "highway-env", "gap": 12.0, "relative_speed": -5.0}]
        + [{"label": "highway-env", "gap": 80.0, "relative_speed": 1.0}] * 3,  # beyond the grid: edge cell
    }
    estimate = naturalistic_estimate(cells, episodes, measurement, [10.0, 30.0], [-5.0])
    p = estimate.crash_probability_per_cut_in
    assert p["value"] == pytest.approx(0.25 * 0.5) and p["low"] < p["value"] < p["high"]
    assert estimate.crashes_per_km["value"] == pytest.approx(0.04 * 0.125)
    assert estimate.share_beyond_grid == pytest.approx(0.75) and estimate.acceleration_factor > 1
    assert list(estimate.to_json())[:2] == ["crash_probability_per_cut_in", "crashes_per_km"]


def test_reference_drivers_and_shipped_policies_resolve_and_act():
    scenario = {"label": "highway-env", "onset_gap": 6.0}
    env = gym.make("TransfusorCutIn-v0", config={"cut_in_scenario": scenario})
    obs, _ = env.reset(seed=0)
    assert resolve_policy_name("idm") == "idm" and isinstance(reference_driver("idm", env), IDMDriver)
    assert isinstance(reference_driver("constant", env), ConstantDriver)
    action = make_actor(resolve_policy_name("ego_transfusor"), env)(obs)
    assert action in range(5)
    # IDM ignores the cutter until highway-env's neighbour search puts it in the ego's lane, then
    # (20 m ahead, closing at 5 m/s) asks to slow down.
    scenario = {"label": "highway-env", "onset_gap": 20.0, "relative_speed": -5.0}
    env = gym.make("TransfusorCutIn-v0", config={"cut_in_scenario": scenario})
    obs, _ = env.reset(seed=0)
    core, idm = env.unwrapped, IDMDriver(env)
    while core.road.neighbour_vehicles(core.vehicle, core.vehicle.lane_index)[0] is not core.cutter:
        assert idm(obs) == core.action_type.actions_indexes["IDLE"]
        obs, *_ = env.step(idm(obs))
    assert idm.acceleration() < -3 and idm(obs) == core.action_type.actions_indexes["SLOWER"]


def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys):
    with pytest.raises(FileNotFoundError, match=r"nor a reference driver \(idm, constant\)"):
        resolve_policy_name(tmp_path / "missing")
    assert main(["--policy", "idm", "--suite", "cut-ins", "--out", str(tmp_path)]) == 2
    assert "unknown suite 'cut-ins'; valid: cut-in, plain, all" in capsys.readouterr().err
    assert main(["--policy", "idm", "--labels", "car-left-wild", "--out", str(tmp_path)]) == 2
    with pytest.raises(ValueError, match=r"episodes \(--episodes\) must be an int in 1\.\."):
        stress_test(["idm"], episodes=0, out=None)


@pytest.mark.slow
def test_a_render_paints_the_ego_unlike_every_label_and_names_each_colour():
    from transfusor_agents.cut_in_render import (
        EGO_COLOUR,
        LEGEND_ROW_HEIGHT,
        legend_entries,
        paint_ego,
        with_legend,
    )
    from transfusor_env.labels import AGGRESSIVENESS_COLOURS

    entries = dict(legend_entries())
    assert entries["ego"] == EGO_COLOUR and len(set(entries.values())) == len(entries)
    assert all(colour in entries.values() for colour in AGGRESSIVENESS_COLOURS.values())
    env = gym.make("TransfusorCutIn-v0", render_mode="rgb_array")
    env.reset(seed=0)
    paint_ego(env)
    frame = env.render()
    env.close()
    assert (frame == EGO_COLOUR).all(axis=-1).any(), "no pixel of the ego's colour in the render"
    shown = with_legend(frame)
    assert shown.shape[1:] == frame.shape[1:] and (shown.shape[0] - frame.shape[0]) % LEGEND_ROW_HEIGHT == 0
    assert (shown[: frame.shape[0]] == frame).all()
    strip = shown[frame.shape[0] :]
    for colour in entries.values():
        assert (strip == colour).all(axis=-1).any(), f"the legend lacks {colour}"


def test_options_are_frozen_and_normalised_once():
    from dataclasses import FrozenInstanceError

    from transfusor_agents.stress_options import StressTestOptions

    options = StressTestOptions(episodes=3, gaps=[8, 9], out="o", workers=1)
    assert options.plain_episodes == 3 and options.gaps == (8.0, 9.0) and options.out.is_absolute()
    with pytest.raises(FrozenInstanceError):
        options.episodes = 4
    with pytest.raises(ValueError, match=r"unknown suite 'city'; valid: cut-in, plain, all, naturalistic"):
        StressTestOptions(suite="city")
    with pytest.raises(TypeError):
        stress_test(["idm"], "cut-in")  # the options are keyword-only
