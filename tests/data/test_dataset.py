import numpy as np
import pytest

from transfusor_env.data.dataset import LaneChangeDataset
from transfusor_env.data.labelling import AggressivenessThresholds
from transfusor_env.labels import TIME_STEP


def make_dataset(n=120, recordings=6, seed=0):
    rng = np.random.default_rng(seed)
    positions = np.cumsum(rng.normal([12, 0.2], 0.1, (n, 15, 2)), axis=1)
    return LaneChangeDataset(
        positions=positions,
        vehicle_type=rng.choice(["car", "truck"], n),
        direction=rng.choice(["left", "right"], n),
        speed_ratio=rng.lognormal(np.log(0.02), 0.3, n),
        recording_id=np.arange(n) % recordings + 1,
        vehicle_id=np.arange(n),
        cbt_frame=np.arange(n) * 10,
        duration=np.full(n, 6.0),
    )


def test_save_load_round_trip(tmp_path):
    data = make_dataset()
    loaded = LaneChangeDataset.load(data.save(tmp_path / "d.npz"))
    np.testing.assert_array_equal(loaded.positions, data.positions)
    np.testing.assert_array_equal(loaded.labels, data.labels)
    assert loaded.thresholds == data.thresholds
    assert loaded.window == "fixed"


def test_increments_sum_to_positions():
    data = make_dataset()
    np.testing.assert_allclose(np.cumsum(data.increments, axis=1), data.positions, atol=1e-4)
    np.testing.assert_allclose(data.initial_speed, data.positions[:, 0, 0] / TIME_STEP, rtol=1e-6)


def test_labels_follow_their_own_rules():
    data = make_dataset(n=400)
    for (vehicle_type, direction), mu in data.thresholds.mean.items():
        sigma = data.thresholds.std[vehicle_type, direction]
        group = (data.vehicle_type == vehicle_type) & (data.direction == direction)
        ratio = data.speed_ratio[group]
        level = data.aggressiveness[group]
        assert np.all((level == "over") == (ratio > mu + sigma))
        assert np.all((level == "less") == (ratio < mu - sigma))
        assert mu == pytest.approx(ratio.mean())
    assert all(
        s.startswith(f"{t}-{d}-")
        for s, t, d in zip(data.label_strings, data.vehicle_type, data.direction, strict=True)
    )


def test_split_by_recording_keeps_recordings_apart_and_uses_train_thresholds():
    data = make_dataset(n=300, recordings=10)
    train, test = data.split_by_recording(test_fraction=0.3, seed=1)
    assert not set(train.recording_id) & set(test.recording_id)
    assert len(train) + len(test) == len(data)
    assert test.thresholds == train.thresholds
    refit = AggressivenessThresholds.fit(train.speed_ratio, train.vehicle_type, train.direction)
    assert train.thresholds == refit
    assert test.thresholds != AggressivenessThresholds.fit(
        test.speed_ratio, test.vehicle_type, test.direction
    )


def test_split_by_recording_puts_congested_recordings_on_both_sides():
    data = make_dataset(n=400, recordings=20)
    slow = np.isin(data.recording_id, [3, 9, 15])  # three congested recordings, at 6 m/s
    positions = data.positions.copy()
    positions[slow, :, 0] *= 0.5
    data = LaneChangeDataset(
        positions, data.vehicle_type, data.direction, data.speed_ratio,
        data.recording_id, data.vehicle_id, data.cbt_frame, data.duration,
    )  # fmt: skip
    for seed in range(10):
        train, test = data.split_by_recording(test_fraction=0.2, seed=seed)
        assert (test.initial_speed < 20).any() and (train.initial_speed < 20).any()
        assert len(np.unique(test.recording_id)) == 4  # 20 % of each kind: 1 of 3, 3 of 17


def test_bad_inputs_are_clear(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        LaneChangeDataset.load(tmp_path / "missing.npz")
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(ValueError, match="missing arrays"):
        LaneChangeDataset.load(tmp_path / "other.npz")
    with pytest.raises(ValueError, match="unknown vehicle_type.*bus"):
        LaneChangeDataset(np.zeros((1, 15, 2)), ["bus"], ["left"], [0.02], [1], [1], [1], [6.0])
    with pytest.raises(ValueError, match="at least 2 recordings"):
        make_dataset(recordings=1).split_by_recording()


def _tampered(tmp_path, **changes):
    """A saved dataset with some arrays replaced, as a hostile editor of the npz would."""
    path = make_dataset(n=20).save(tmp_path / "d.npz")
    with np.load(path) as archive:
        arrays = {name: archive[name] for name in archive.files}
    for name, (index, value) in changes.items():
        arrays[name] = arrays[name].copy()
        arrays[name][index] = value
    np.savez_compressed(path, **arrays)
    return path


@pytest.mark.parametrize(
    "changes, message",
    [
        # These loaded silently (#26): 1e300 wrecks the thresholds; a negative duration the speeds.
        ({"speed_ratio": (7, 1e300)}, r"d.npz: array speed_ratio holds 1e\+300 at index 7; .* in \[0, 10\]"),
        ({"speed_ratio": (3, -0.5)}, r"array speed_ratio holds -0.5 at index 3"),
        ({"duration": (4, -6.0)}, r"d.npz: array duration holds -6.0 at index 4; .* > 0 and <= 300 s"),
        ({"duration": (0, 0.0)}, r"array duration holds 0.0 at index 0"),
        ({"vehicle_id": (2, -1)}, r"array vehicle_id holds -1 at index 2; ids and frames must be >= 0"),
        ({"positions": ((5, 3, 1), np.nan)}, r"positions holds nan at index 5; positions must be finite"),
        ({"positions": ((9, 0, 0), 1e6)}, r"array positions holds 1000000.0 at index 9; .* at most 100 m/s"),
    ],
)
def test_tampered_values_name_file_array_and_index(tmp_path, changes, message):
    with pytest.raises(ValueError, match=message):
        LaneChangeDataset.load(_tampered(tmp_path, **changes))
