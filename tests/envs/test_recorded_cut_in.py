"""config["cut_in_scenario"]["trajectory"]: a cutter following a recorded lane change, and replays."""

import json

import gymnasium as gym
import numpy as np
import pytest

import transfusor_env  # noqa: F401  (registers the environments)
from transfusor_agents.reference_drivers import IDMDriver
from transfusor_env.data.dataset import LaneChangeDataset
from transfusor_env.envs.recorded_trajectories import write_trajectories
from transfusor_env.export.recording import record_cut_in

ENV = "TransfusorCutIn-v0"
KEY = 'config["cut_in_scenario"]["trajectory"]'
# A close, slow cut-in: the IDM ego brakes hard (and may crash), so the replay has something to match.
SCENARIO = {"label": "car-left-normal", "onset_gap": [5.0, 12.0], "relative_speed": [-8.0, -3.0]}


def states(recording):
    return {
        track.name: np.array([track.x, track.y, track.heading, track.speed, track.crashed])
        for track in recording.tracks
    }


def assert_same_episode(original, replay):
    assert replay.times == original.times
    first, second = states(original), states(replay)
    assert first.keys() == second.keys()
    for name in first:
        np.testing.assert_array_equal(second[name], first[name], err_msg=name)  # bit for bit
    assert replay.metadata["cut_in"] == original.metadata["cut_in"]


@pytest.fixture(scope="module")
def sampled():
    """A sampled episode (IDM ego, every simulation step recorded) and its replay scenario."""
    recording = record_cut_in(SCENARIO, seed=7, make_actor=IDMDriver)
    return recording, recording.metadata["cut_in_scenario"]


@pytest.mark.slow
def test_replay_scenario_holds_the_draws_and_the_cutters_trajectory(sampled):
    recording, replay = sampled
    assert replay["label"] == "car-left-normal"
    assert 5.0 <= replay["onset_gap"] <= 12.0 and -8.0 <= replay["relative_speed"] <= -3.0
    assert np.shape(replay["trajectory"]) == (15, 2)
    assert replay["onset_gap"] == pytest.approx(recording.metadata["cut_in"]["gap_at_start"], abs=1e-6)
    json.dumps(replay)  # the stress test's failure list stores it as JSON


def test_a_recorded_trajectory_from_a_sampled_episode_replays_bit_for_bit(sampled):
    original, replay = sampled
    stored = json.loads(json.dumps(replay))  # as the failure list holds it
    assert_same_episode(original, record_cut_in(stored, seed=7, make_actor=IDMDriver))


@pytest.mark.slow
@pytest.mark.parametrize("suffix", [".npz", ".csv"])
def test_a_trajectory_file_replays_bit_for_bit(sampled, tmp_path, suffix):
    original, replay = sampled
    path = write_trajectories(tmp_path / f"cutter{suffix}", np.array(replay["trajectory"]))
    from_file = record_cut_in({**replay, "trajectory": str(path)}, seed=7, make_actor=IDMDriver)
    assert_same_episode(original, from_file)
    assert from_file.metadata["cut_in_scenario"]["trajectory"] == replay["trajectory"]


def test_another_checkpoint_replays_the_same_cut_in(sampled):
    """The replay does not sample: the trajectory, not the checkpoint, decides the cutter's path."""
    original, replay = sampled
    distilled = {"transfusor": {"checkpoint": "transfusor_distilled"}}
    assert_same_episode(original, record_cut_in(replay, seed=7, env_config=distilled, make_actor=IDMDriver))


def test_a_lane_change_dataset_file_drives_the_cutter(sampled, tmp_path):
    _, replay = sampled
    mirrored = np.array(replay["trajectory"]) * [1.0, -1.0]  # the same change to the right
    dataset = LaneChangeDataset(
        positions=np.stack([np.array(replay["trajectory"]), mirrored]).astype(np.float32),
        vehicle_type=["car", "car"], direction=["left", "right"], speed_ratio=[0.05, 0.05],
        recording_id=[1, 1], vehicle_id=[1, 2], cbt_frame=[100, 200], duration=[6.0, 6.0],
    )  # fmt: skip
    path = dataset.save(tmp_path / "mine.npz")
    env = gym.make(ENV, config={"cut_in_scenario": {"label": ["car-left-over", "car-right-less"],
                                                    "trajectory": str(path)}})  # fmt: skip
    seen = set()
    for seed in range(6):
        env.reset(seed=seed)
        core = env.unwrapped
        direction = core.event.label.split("-")[1]
        expected = dataset.positions[0 if direction == "left" else 1].astype(np.float64)
        np.testing.assert_array_equal(core.cutter_trajectory, expected)
        seen.add(direction)
    assert seen == {"left", "right"}


def test_an_array_edited_in_place_is_used_at_the_next_reset(sampled):
    _, replay = sampled
    env = gym.make(ENV, config={"cut_in_scenario": SCENARIO})
    env.reset(seed=1)
    trajectory = np.array(replay["trajectory"])
    env.unwrapped.config["cut_in_scenario"]["trajectory"] = trajectory
    env.reset(seed=2)
    np.testing.assert_array_equal(env.unwrapped.cutter_trajectory, trajectory)
    env.reset(seed=3)  # the same array: no rebuild, no ambiguous array comparison
    np.testing.assert_array_equal(env.unwrapped.cutter_trajectory, trajectory)


def _trajectory() -> np.ndarray:
    """A plain left lane change: 10 m a step forward, 3.5 m to the left over the window."""
    t = np.arange(1, 16) / 15
    return np.stack([10.0 * np.arange(1, 16), 3.5 * (3 * t**2 - 2 * t**3)], axis=1)


def _bad(kind: str, tmp_path):
    good = _trajectory()
    if kind == "shape":
        return good[:14]
    if kind == "nan":
        return np.where(np.arange(15)[:, None] == 4, np.nan, good)
    if kind == "teleport":
        return good + np.where(np.arange(15)[:, None] == 6, [500.0, 0.0], 0.0)
    if kind == "wrong direction":
        return good * [1.0, -1.0]
    if kind == "standing":
        return good * [0.0, 1.0]
    if kind == "text":
        return "a lane change"
    if kind == "number":
        return 3.0
    if kind == "csv columns":
        path = tmp_path / "bad.csv"
        path.write_text("a,b\n1,2\n")
        return str(path)
    if kind == "csv rows":
        path = tmp_path / "short.csv"
        path.write_text("x,y\n" + "".join(f"{float(x)!r},{float(y)!r}\n" for x, y in good[:10]))
        return str(path)
    if kind == "csv numbers":
        path = tmp_path / "words.csv"
        path.write_text("x,y\n" + "".join(f"{float(x)!r},{float(y)!r}\n" for x, y in good[:14]) + "ten,one\n")
        return str(path)
    if kind == "npz arrays":
        path = tmp_path / "two.npz"
        np.savez(path, a=good, b=good)
        return str(path)
    if kind == "npz truncated":
        path = tmp_path / "cut.npz"
        np.savez(path, positions=good)
        path.write_bytes(path.read_bytes()[:50])
        return str(path)
    raise AssertionError(kind)


@pytest.mark.parametrize(
    "kind, message",
    [
        ("shape", "has shape (14, 2)"),
        ("nan", "non-finite"),
        ("teleport", "beyond 100 m/s"),
        ("wrong direction", "no left lane change"),
        ("standing", "no left lane change"),
        ("text", "a .npz or a .csv file"),
        ("number", "must be None, an array"),
        ("csv columns", "columns x and y"),
        ("csv rows", "15 rows"),
        ("csv numbers", "line 16"),
        ("npz arrays", "'positions'"),
        ("npz truncated", "not a (complete) npz"),
    ],
)
def test_bad_recorded_trajectories_are_refused_at_make_naming_the_key(kind, message, tmp_path):
    with pytest.raises(ValueError, match=r"cut_in_scenario.*trajectory") as error:
        gym.make(
            ENV, config={"cut_in_scenario": {"label": "car-left-normal", "trajectory": _bad(kind, tmp_path)}}
        )
    assert KEY in str(error.value) and message in str(error.value)


def test_a_missing_file_a_highway_env_label_and_a_dynamic_window_are_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="trajectory file"):
        gym.make(ENV, config={"cut_in_scenario": {"trajectory": str(tmp_path / "none.csv")}})
    with pytest.raises(ValueError, match="highway-env") as error:
        gym.make(ENV, config={"cut_in_scenario": {"label": None, "trajectory": _trajectory()}})
    assert KEY in str(error.value)
    dataset = LaneChangeDataset(
        positions=_trajectory()[None], vehicle_type=["car"], direction=["left"], speed_ratio=[0.05],
        recording_id=[1], vehicle_id=[1], cbt_frame=[100], duration=[8.0], window="dynamic",
    )  # fmt: skip
    path = dataset.save(tmp_path / "dynamic.npz")
    with pytest.raises(ValueError, match="dynamic window"):
        gym.make(ENV, config={"cut_in_scenario": {"label": "car-left-less", "trajectory": str(path)}})


def test_one_of_several_recorded_lane_changes_is_drawn_per_episode():
    shapes = np.stack([_trajectory() * [1.0, scale] for scale in (0.9, 1.0, 1.1)])  # three left changes
    env = gym.make(ENV, config={"cut_in_scenario": {"label": "car-left-normal", "trajectory": shapes}})
    chosen = []
    for seed in range(8):
        env.reset(seed=seed)
        matches = [k for k in range(3) if np.array_equal(env.unwrapped.cutter_trajectory, shapes[k])]
        assert len(matches) == 1
        chosen.append(matches[0])
    assert len(set(chosen)) > 1
    env.reset(seed=3)
    again = env.unwrapped.cutter_trajectory
    env.reset(seed=3)
    np.testing.assert_array_equal(env.unwrapped.cutter_trajectory, again)  # drawn from the seeded stream
