"""Coverage, realism, controllability, the evaluation protocol and the figures, on tiny data."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
from tiny_models import TINY, TINY_CVAE

from transfusor_env.cli import main
from transfusor_env.data.dataset import LaneChangeDataset
from transfusor_env.evaluation.coverage import (
    ceiling_indices,
    coverage_by_class,
    nearest_ade,
    pairwise_ade,
    speed_matched_indices,
    threshold_curve,
)
from transfusor_env.evaluation.figures import FIGURE_FILES, write_figures
from transfusor_env.evaluation.protocol import (
    SPEED_FOLLOWING_SPEEDS,
    Protocol,
    evaluate,
    evaluate_sampler,
    generate,
    speed_bands,
)
from transfusor_env.evaluation.realism import (
    controllability,
    data_controllability,
    feasibility,
    memorisation,
    trajectory_speed_ratio,
    wasserstein_by_class,
)
from transfusor_env.evaluation.report import format_csv, format_markdown
from transfusor_env.generation.checkpoint import Normalisation, build_model, save_checkpoint
from transfusor_env.generation.diffusion import DiffusionConfig
from transfusor_env.labels import LABELS, TIME_STEP

TIME = np.arange(1, 16) * TIME_STEP


def lane_changes(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(n, 15, 2) smooth lane changes with varied speed and sharpness, vehicle types, directions."""
    rng = np.random.default_rng(seed)
    vehicle_type = rng.choice(["car", "truck"], n)
    direction = rng.choice(["left", "right"], n)
    speed = rng.uniform(20, 35, n)
    sharpness = rng.uniform(0.8, 3.0, n)
    sign = np.where(direction == "left", 1.0, -1.0)
    y = sign[:, None] * 3.5 / (1 + np.exp(-(TIME[None] - 3.0) * sharpness[:, None]))
    positions = np.stack([speed[:, None] * TIME[None], y - y[:, :1] + 0.01 * sign[:, None]], axis=-1)
    return positions, vehicle_type, direction


def tiny_dataset(n: int = 240, seed: int = 0) -> LaneChangeDataset:
    """A dataset whose stored speed ratio is the one measured from its own positions."""
    positions, vehicle_type, direction = lane_changes(n, seed)
    return LaneChangeDataset(
        positions=positions,
        vehicle_type=vehicle_type,
        direction=direction,
        speed_ratio=trajectory_speed_ratio(positions),
        recording_id=np.arange(n) % 5,
        vehicle_id=np.arange(n),
        cbt_frame=np.full(n, 100),
        duration=np.full(n, 6.0),
    )


@pytest.fixture(scope="module")
def splits() -> tuple[LaneChangeDataset, LaneChangeDataset]:
    train, test = tiny_dataset().split_by_recording(0.2, seed=0)
    return train, test


@pytest.fixture(scope="module")
def tiny_checkpoints(tmp_path_factory, splits):
    """Untrained tiny checkpoints (speed-conditioned Transfusor, CVAE): fast, valid, meaningless."""
    train, _ = splits
    root = tmp_path_factory.mktemp("checkpoints")
    normalisation = Normalisation.fit(train.increments, train.labels)
    paths = {}
    for name, kind, hyper, diffusion in (
        ("transfusor", "transfusor", {**TINY, "speed_dim": 8}, DiffusionConfig()),
        ("cvae", "cvae", TINY_CVAE, None),
    ):
        model = build_model(kind, hyper)
        sampling = {"sampler": "dpmsolver++", "steps": 2, "guidance": 1.0} if diffusion else {}
        paths[name] = save_checkpoint(root / name, model, kind, normalisation, diffusion, sampling=sampling)
    return paths


class ReplaySampler:
    """Stands in for TrajectorySampler: returns given trajectories per class, records its calls."""

    kind = "transfusor"
    is_diffusion = True
    checkpoint = SimpleNamespace(path="replay", config={})
    default_guidance = 1.0
    built_in_guidance = None

    def __init__(self, source: LaneChangeDataset, speed_conditioned: bool = True) -> None:
        self.source = source
        self.speed_conditioned = speed_conditioned
        self.calls: list[dict] = []

    def sample(self, labels, initial_speed=None, seed=None, **options):
        self.calls.append({"labels": list(labels), "initial_speed": initial_speed, "seed": seed, **options})
        out = []
        for label in labels:
            members = self.source.positions[self.source.label_strings == label]
            out.append(members[len(out) % len(members)])
        return np.stack(out)


def test_pairwise_and_nearest_ade_match_the_definition():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(7, 15, 2)), rng.normal(size=(5, 15, 2))
    brute = np.sqrt(((a[:, None] - b[None]) ** 2).sum(-1)).mean(-1)
    np.testing.assert_allclose(pairwise_ade(a, b), brute)
    for chunk in (1, 3, 100):
        to_b, to_a = nearest_ade(a, b, chunk=chunk)
        np.testing.assert_allclose(to_b, brute.min(axis=1))
        np.testing.assert_allclose(to_a, brute.min(axis=0))
    with pytest.raises(ValueError, match="shape"):
        pairwise_ade(a[..., 0], b)
    with pytest.raises(ValueError, match="both sides"):
        nearest_ade(a[:0], b)


def test_a_set_against_itself_covers_one():
    positions, _, _ = lane_changes(30)
    labels = np.array(LABELS)[np.arange(30) % 4]
    for coverage in coverage_by_class(positions, labels, positions, labels):
        if coverage.label in labels:
            assert coverage.c1(0.5) == coverage.c2(0.5) == 1.0
            assert coverage.c1(0.01) == 1.0


@pytest.mark.parametrize("threshold", [0.5, 1.0])
def test_coverage_drops_from_one_to_zero_as_the_shift_passes_the_threshold(threshold):
    # Trajectories 20 m apart laterally: only a trajectory's own shifted copy can be near it.
    positions = np.zeros((6, 15, 2))
    positions[..., 0] = TIME * 25
    positions[..., 1] = 20.0 * np.arange(6)[:, None]
    labels = ["car-left-normal"] * 6
    direction = np.array([0.6, 0.8])  # a unit vector: every point moves by exactly d
    for d, expected in ((0.0, 1.0), (threshold * 0.5, 1.0), (threshold - 1e-6, 1.0), (threshold + 1e-6, 0.0)):
        shifted = positions + d * direction
        (coverage,) = [c for c in coverage_by_class(shifted, labels, positions, labels) if c.n_reference]
        assert coverage.c1(threshold) == coverage.c2(threshold) == expected, d


def test_empty_classes_are_na_never_zero():
    positions, _, _ = lane_changes(10)
    labels = ["car-left-normal"] * 10
    coverages = coverage_by_class(positions, labels, positions[:5], labels[:5])
    rows = {c.label: c.row() for c in coverages}
    assert rows["car-left-normal"]["c1"] == {"0.5": 1.0, "1.0": 1.0}
    assert rows["truck-right-over"] == {
        "label": "truck-right-over",
        "n_reference": 0,
        "n_generated": 0,
        "c1": {"0.5": None, "1.0": None},
        "c2": {"0.5": None, "1.0": None},
    }
    curve = threshold_curve(coverages, (0.25, 2.0))
    assert curve["mean"]["c1"] == [1.0, 1.0] and curve["truck-right-over"]["c1"] == [None, None]
    assert wasserstein_by_class(positions, labels, positions, labels)[-1]["peak_jerk"] is None


def test_unknown_classes_are_clear_errors(tmp_path):
    positions, _, _ = lane_changes(4)
    with pytest.raises(ValueError, match=r"unknown class 'bus-left-normal'.*car-left-less"):
        coverage_by_class(positions, ["bus-left-normal"] * 4, positions, ["car-left-normal"] * 4)
    with pytest.raises(ValueError, match="outside 0..11"):
        coverage_by_class(positions, [12] * 4, positions, [0] * 4)
    # A dataset file with a vehicle type outside the classes fails at the door.
    dataset = tiny_dataset(20)
    path = dataset.save(tmp_path / "bus.npz")
    with np.load(path) as archive:
        arrays = dict(archive)
    arrays["vehicle_type"] = np.where(arrays["vehicle_type"] == "car", "bus", arrays["vehicle_type"])
    np.savez(path, **arrays)
    with pytest.raises(ValueError, match=r"unknown vehicle_type \['bus'\]"):
        LaneChangeDataset.load(path)


def test_the_dataset_labelled_by_its_own_rules_is_fully_consistent(splits):
    train, test = splits
    for data in (train, test):
        control = data_controllability(data)
        assert control.direction_accuracy == 1.0
        assert control.aggressiveness_accuracy == 1.0
        matrix = np.array(control.aggressiveness_confusion["matrix"])
        assert matrix.trace() == len(data) and set(np.flatnonzero(matrix.sum(axis=1))) == {0, 1, 2}


def test_controllability_sees_wrong_directions(splits):
    _, test = splits
    flipped = test.positions * np.array([1.0, -1.0])
    control = controllability(flipped, test.labels, test.thresholds)
    assert control.direction_accuracy == 0.0
    assert control.direction_confusion["matrix"][0][0] == 0


def test_feasibility_and_memorisation():
    positions, _, _ = lane_changes(20)
    assert feasibility(positions).feasible_share == 1.0
    reversing = positions.copy()
    reversing[0, 5:, 0] = reversing[0, 4, 0] - 1.0
    result = feasibility(reversing)
    assert result.no_reversing_share == 0.95 and result.feasible_share == 0.95
    train, test = positions[:10], positions[10:]
    copied = memorisation(train + 0.001, test, train)
    assert copied.memorised and copied.generated[0] < copied.test[0]
    assert not memorisation(test, test, train).memorised


def test_ceiling_draw_without_replacement_or_all():
    labels = np.array([0] * 10 + [1] * 3)
    counts = [5, 20] + [0] * 10
    chosen = ceiling_indices(labels, counts, seed=0)
    assert np.sum(labels[chosen] == 0) == 5 and np.sum(labels[chosen] == 1) == 3
    assert len(set(chosen.tolist())) == len(chosen)
    np.testing.assert_array_equal(chosen, ceiling_indices(labels, counts, seed=0))


def test_speed_matched_ceiling_takes_the_nearest_unused_speed():
    labels = np.array([0, 0, 0, 1])
    speeds = np.array([20.0, 25.0, 30.0, 22.0])
    chosen = speed_matched_indices(labels, speeds, [0, 0, 0, 0, 1], [29.0, 29.0, 21.0, 24.0, 40.0])
    np.testing.assert_array_equal(chosen, [2, 1, 0, 1, 3])
    with pytest.raises(ValueError, match="no car-left-over"):
        speed_matched_indices(labels, speeds, [2], [25.0])


def test_protocol_counts_speeds_and_seed(splits):
    train, test = splits
    protocol = Protocol(min_per_class=20)
    sampler = ReplaySampler(train)
    _, classes = generate(sampler, test, protocol)
    reference_counts = np.bincount(test.labels, minlength=12)
    np.testing.assert_array_equal(
        np.bincount(classes, minlength=12),
        np.where(reference_counts > 0, np.maximum(reference_counts, 20), 0),
    )
    call = sampler.calls[-1]
    assert call["seed"] == 0 and len(call["initial_speed"]) == len(classes)
    first = int(np.flatnonzero(reference_counts)[0])
    np.testing.assert_allclose(
        call["initial_speed"][: reference_counts[first]], test.initial_speed[test.labels == first]
    )
    assert generate(ReplaySampler(train, speed_conditioned=False), test, protocol)[0].shape[1:] == (15, 2)


def test_evaluate_sampler_reports_na_for_classes_without_reference(splits):
    train, test = splits
    missing = int(np.bincount(test.labels, minlength=12).argmax())
    reference = test.subset(test.labels != missing)
    sampler = ReplaySampler(train)
    result = evaluate_sampler(sampler, reference, train, Protocol(guidance_weights=(1.0, 2.0)))
    row = result.measures.coverage.rows[missing]
    assert row["n_reference"] == 0 and row["c1"]["1.0"] is None
    assert result.guidance_sweep.weights == [1.0, 2.0]
    # The default weight's samples are reused in the sweep: one call for it, one for weight 2,
    # one for the speed-following check.
    assert len(sampler.calls) == 3
    assert len(result.speed_following.speeds) == len(SPEED_FOLLOWING_SPEEDS)
    assert 0 <= result.measures.direction_accuracy <= 1 and result.measures.memorisation is not None
    assert "memorisation" in result.to_dict() and "default" not in result.to_dict()
    with pytest.raises(ValueError, match="no lane changes"):
        evaluate_sampler(ReplaySampler(train), test.subset(test.labels < 0), train)


def test_pooled_coverage_counts_every_trajectory_once_whatever_its_class():
    from transfusor_env.evaluation.coverage import ClassCoverage, mean_coverage

    big = ClassCoverage("car-left-normal", 9, 9, np.zeros(9), np.zeros(9))  # all covered
    lone = ClassCoverage("truck-left-over", 1, 1, np.full(1, 5.0), np.full(1, 5.0))  # none
    empty = ClassCoverage("truck-left-less", 2, 0, np.zeros(0), np.zeros(0))
    assert mean_coverage([big, lone, empty], 1.0)["c1"] == 0.5  # the lone truck weighs a class
    pooled = mean_coverage([big, lone, empty], 1.0, pooled=True)
    assert pooled == {"c1": 0.9, "c2": 0.9, "classes": 2}
    assert mean_coverage([empty], 1.0, pooled=True)["c1"] is None


def test_speed_bands_split_both_sides_by_their_own_initial_speed(splits):
    _, test = splits
    bands = {band.band: band for band in speed_bands(test.positions, test.labels, test, Protocol())}
    assert list(bands) == ["<15", "15-25", "25-35", ">35"]
    assert sum(band.n_reference for band in bands.values()) == len(test)
    for name in ("15-25", "25-35"):  # the tiny data's speeds are 20-35 m/s
        assert bands[name].n_reference == bands[name].n_generated > 0
        assert bands[name].c1["1.0"] == bands[name].c2["1.0"] == 1.0
        assert bands[name].direction_accuracy == 1.0
        assert bands[name].wasserstein["peak_jerk"] == 0.0  # the reference itself: same distribution
    assert bands[">35"].n_reference == 0 and bands[">35"].c1["1.0"] is None
    assert bands[">35"].wasserstein["peak_jerk"] is None
    assert bands["<15"].direction_accuracy is None
    # Generated trajectories 2 m to the side cover nothing, in every band.
    shifted = test.positions + np.array([0.0, 2.0])
    bands = speed_bands(shifted, test.labels, test, Protocol())
    assert all(band.c1["1.0"] in (0.0, None) for band in bands)
    assert bands[2].wasserstein["lateral_displacement"] == pytest.approx(2.0)  # each moved 2 m sideways
    # Generated trajectories all at 30 m/s: only the 25-35 band has generated ones.
    slow = test.positions.copy()
    slow[..., 0] = 30.0 * TIME
    counts = [band.n_generated for band in speed_bands(slow, test.labels, test, Protocol())]
    assert counts == [0, 0, len(test), 0]


@pytest.mark.slow
def test_evaluate_report_cli_and_bad_checkpoint(tmp_path, splits, tiny_checkpoints, capsys):
    train, test = splits
    reference = test.subset(test.labels != int(np.bincount(test.labels, minlength=12).argmax()))
    data, train_path = reference.save(tmp_path / "small_test.npz"), train.save(tmp_path / "small_train.npz")
    checkpoints = [str(tiny_checkpoints["transfusor"]), str(tiny_checkpoints["cvae"])]
    report = evaluate(checkpoints, reference, train, Protocol(guidance_weights=(1.0,)))
    assert set(report.models) == {"transfusor", "cvae"}
    assert not any(result.default for result in report.models.values())
    assert [band.band for band in report.ceiling.measures.speed_bands] == ["<15", "15-25", "25-35", ">35"]
    assert "Per initial-speed band" in format_markdown(report)
    assert report.models["cvae"].guidance_sweep is None
    assert "guidance_sweep" not in report.to_dict()["models"]["cvae"]
    markdown, table = format_markdown(report), format_csv(report)
    assert "n/a" in markdown and "data ceiling" in markdown and "different data" in markdown
    assert ",n/a," in table and "paper transfusor (real highD, different data)" in table
    assert any(t.target.startswith("mean c1") for t in report.targets)

    csv_path = tmp_path / "out" / "table.csv"
    markdown_path = tmp_path / "out" / "report.md"
    arguments = ["evaluate", "--data", str(data), "--json", "--csv", str(csv_path), "--guidance-weights"]
    assert main([*arguments, "--markdown", str(markdown_path), "--checkpoint", checkpoints[1]]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["protocol"]["train"] == str(train_path) and csv_path.is_file()
    assert markdown_path.read_text().startswith("**Table 2, ADE threshold 0.5 m**")
    assert {"rows", "direction_accuracy", "aggressiveness_accuracy", "feasible_share"} <= set(
        printed["models"]["cvae"]
    )
    assert len(printed["ceiling"]["rows"]) == 12

    # A checkpoint whose class order differs from LABELS: a clear error, before any work.
    config_path = tiny_checkpoints["cvae"] / "config.json"
    config = json.loads(config_path.read_text())
    bad = tmp_path / "reordered"
    bad.mkdir()
    (bad / "model.safetensors").write_bytes((tiny_checkpoints["cvae"] / "model.safetensors").read_bytes())
    (bad / "config.json").write_text(json.dumps({**config, "labels": config["labels"][::-1]}))
    with pytest.raises(ValueError, match="class order"):
        evaluate([str(bad)], reference, train)
    assert main(["evaluate", "--data", str(data), "--checkpoint", str(bad)]) == 2
    assert "class order" in capsys.readouterr().err
    assert main(["evaluate", "--data", str(tmp_path / "elsewhere.npz"), "--checkpoint", str(bad)]) == 2
    assert "needs --train" in capsys.readouterr().err


@pytest.mark.slow
def test_figures_write_pngs(tmp_path, splits, tiny_checkpoints):
    train, _ = splits
    written = write_figures(
        tmp_path / "figures",
        train,
        transfusor=str(tiny_checkpoints["transfusor"]),
        cvae=str(tiny_checkpoints["cvae"]),
        dpi=30,
    )
    assert set(written) == set(FIGURE_FILES)
    for name, path in written.items():
        assert path.name == FIGURE_FILES[name]
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="CVAE checkpoint"):
        write_figures(tmp_path / "again", train, transfusor=str(tiny_checkpoints["cvae"]), cvae=None)


@pytest.mark.slow
def test_the_checkpoint_from_checkpoint_loads_is_marked_default(splits):
    from transfusor_env.generation.checkpoint import DEFAULT_CHECKPOINT

    train, test = splits
    reference = test.subset(np.flatnonzero(test.labels == np.bincount(test.labels).argmax())[:10])
    report = evaluate([DEFAULT_CHECKPOINT], reference, train, Protocol(min_per_class=1), sweep=False)
    assert report.models[DEFAULT_CHECKPOINT].default is True
    assert report.to_dict()["models"][DEFAULT_CHECKPOINT]["default"] is True
    assert report.targets  # about the default model


class _SpeedScaledSampler:
    """Starts every trajectory at ``factor`` times the asked speed (a stand-in for a model)."""

    speed_conditioned = True

    def __init__(self, factor: float) -> None:
        self.factor = factor

    def sample(self, labels, initial_speed, seed):
        positions = np.zeros((len(labels), 15, 2), dtype=np.float32)
        positions[:, :, 0] = np.outer(initial_speed * self.factor * 0.4, np.arange(1, 16))
        return positions


def test_speed_following_measures_the_initial_speed_against_the_asked_one():
    from transfusor_env.evaluation.protocol import speed_following
    from transfusor_env.evaluation.targets import TARGET_SPEED_FOLLOWING

    protocol = Protocol(following_speeds=(3.0, 45.0), following_per_class=2)
    exact = speed_following(_SpeedScaledSampler(1.0), protocol)
    assert exact.speeds == [3.0, 45.0] and max(exact.median_relative_error) < 1e-6
    slow = speed_following(_SpeedScaledSampler(0.9), protocol)
    assert slow.median_relative_error == pytest.approx([0.1, 0.1], abs=1e-6)
    assert slow.worst_median > TARGET_SPEED_FOLLOWING
    assert set(slow.to_dict()) >= {"speeds", "median_relative_error", "worst_median_relative_error"}


def test_realism_targets_hold_peak_jerk_and_lateral_acceleration_to_twice_the_ceilings_w1():
    from types import SimpleNamespace

    from transfusor_env.evaluation.targets import _realism_targets

    def measured(jerk, lateral):
        rows = [{"peak_jerk": jerk, "peak_lateral_acceleration": lateral}, {"peak_jerk": None}]
        return SimpleNamespace(measures=SimpleNamespace(wasserstein=rows))

    report = SimpleNamespace(ceiling=measured(0.3, 0.1))
    jerk, lateral = _realism_targets(report, measured(0.59, 0.21))
    assert jerk.met and "peak jerk <= 2 x ceiling (0.600)" in jerk.target
    assert not lateral.met and lateral.value == pytest.approx(0.21)
    # The margin is signed by the target's direction: met above 0, missed below.
    assert jerk.margin == pytest.approx(0.01) and lateral.margin == pytest.approx(-0.01)
    assert jerk.to_dict()["margin"] == jerk.margin
    # The key leaves out the bound, which moves with the seed: the same target keeps its key.
    moved = _realism_targets(SimpleNamespace(ceiling=measured(0.35, 0.1)), measured(0.59, 0.21))[0]
    assert moved.target != jerk.target and moved.key == jerk.key == "W1 of peak jerk <= 2 x ceiling"


def test_student_targets_are_named_after_each_distilled_student_that_is_not_the_default(monkeypatch):
    from types import SimpleNamespace

    from transfusor_env.evaluation import targets as module
    from transfusor_env.evaluation.results import Target

    models = {
        "transfusor": SimpleNamespace(distilled=False, default=True),
        "student": SimpleNamespace(distilled=True, default=False),
        "default_student": SimpleNamespace(distilled=True, default=True),
    }
    asked = []
    monkeypatch.setattr(
        module, "targets", lambda report, model: asked.append(model) or [Target("feasible", 1.0, True)]
    )
    named = module.student_targets(SimpleNamespace(models=models))
    assert asked == ["student"] and [t.target for t in named] == ["student: feasible"]
    assert [t.key for t in named] == ["student: feasible"]
