"""Energy-distance distillation into a one-pass student, on a tiny untrained teacher and tiny data."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from transfusor_env.generation.checkpoint import read_config
from transfusor_env.generation.energy_distill import (
    BANK_FILE,
    EnergyDistillOptions,
    TeacherBank,
    block_scales,
    condition_weights,
    distance_features,
    distil_energy,
    energy_distance,
    feature_blocks,
    first_increment,
    main,
)
from transfusor_env.generation.sampler import TrajectorySampler


def test_the_energy_distance_is_smallest_for_the_teachers_own_distribution():
    generator = torch.Generator().manual_seed(0)
    teacher = torch.randn(256, 8, 6, generator=generator)
    same = torch.randn(256, 8, 6, generator=generator)
    shifted = same + 0.5
    collapsed = torch.zeros(256, 8, 6)  # the mean, without the spread
    too_wide = 2 * same
    at_teacher = energy_distance(same, teacher)
    for other in (shifted, collapsed, too_wide):
        assert energy_distance(other, teacher) > at_teacher + 0.05


def test_a_gradient_step_moves_collapsed_draws_towards_the_teachers_spread():
    generator = torch.Generator().manual_seed(1)
    teacher = 3.0 + torch.randn(64, 8, 4, generator=generator)
    draws = (torch.randn(64, 8, 4, generator=generator) * 0.01).requires_grad_(True)
    optimizer = torch.optim.Adam([draws], lr=0.05)
    for _ in range(300):
        optimizer.zero_grad()
        energy_distance(draws, teacher).backward()
        optimizer.step()
    draws = draws.detach()
    assert abs(float(draws.mean()) - 3.0) < 0.2
    assert 0.7 < float(draws.std(dim=1).mean()) < 1.3


def test_the_features_are_speeds_positions_jerks_and_peak_jerks_each_scaled_by_the_teachers_spread():
    x = torch.randn(3, 5, 15, 2, generator=torch.Generator().manual_seed(2))
    blocks = feature_blocks(x)
    assert [block.shape[-1] for block in blocks] == [15, 15, 15, 15, 13, 13, 1, 1]
    torch.testing.assert_close(blocks[2], torch.cumsum(x, dim=-2)[..., 0])
    torch.testing.assert_close(blocks[7][..., 0], torch.diff(x[..., 1], n=2).abs().amax(dim=-1))
    scales = block_scales(x)
    features = distance_features(x, scales)
    assert features.shape == (3, 5, 88)
    torch.testing.assert_close(features[..., :15], x[..., 0] / scales[0])
    # each block divided by its scale has unit spread among the draws at one condition
    rescaled = block_scales(torch.stack([x[..., 0] / scales[0], x[..., 1] / scales[1]], dim=-1))
    torch.testing.assert_close(rescaled[:2], torch.ones(2))


def test_the_pinned_first_increment_is_the_asked_speed_times_the_time_step():
    normalisation = read_config("transfusor")["normalisation"]
    from transfusor_env.generation.checkpoint import Normalisation

    stats = Normalisation(**normalisation)
    speed = torch.tensor([3.0, 25.0, 45.0])
    asked = first_increment((speed - stats.speed_mean) / stats.speed_std, stats)
    metres = asked * stats.increment_std[0] + stats.increment_mean[0]
    torch.testing.assert_close(metres, speed * stats.time_step)


def test_speed_balance_weighs_every_5_m_s_band_alike():
    from transfusor_env.generation.checkpoint import Normalisation

    stats = Normalisation(**read_config("transfusor")["normalisation"])
    speeds = torch.tensor([6.0, 31.0, 32.0, 33.0, 34.0, 12.0])
    bank = TeacherBank(torch.zeros(6, dtype=torch.long), (speeds - stats.speed_mean) / stats.speed_std, None)
    even = condition_weights(bank, stats, 1.0)
    assert even[1:5].sum() == pytest.approx(even[0]) == pytest.approx(even[5])  # bands 5, 30, 10
    assert torch.equal(condition_weights(bank, stats, 0.0), torch.ones(6, dtype=torch.float64))


@pytest.mark.slow
def test_distil_writes_a_one_pass_student_and_resumes(teacher, tmp_path):
    folder, data = teacher
    options = EnergyDistillOptions(
        conditions=12, teacher_samples=2, batch_conditions=4, iterations=4, checkpoint_every=2
    )
    student = distil_energy(folder, data, tmp_path / "run", options, command="test")
    config = read_config(student)
    assert config["sampling"] == {"sampler": "ddim", "steps": 1, "guidance": 1.0}
    assert config["training"]["distillation"]["guidance"] == 2.0
    assert config["training"]["iterations"] == 4 and config["training"]["finished"]
    bank = np.load(tmp_path / "run" / BANK_FILE)
    assert bank["samples"].shape == (12, 2, 15, 2)
    assert json.loads(str(bank["settings"]))["conditions"] == 12
    sampler = TrajectorySampler.from_checkpoint(student)
    assert sampler.built_in_guidance == 2.0
    passes = []
    denoise = sampler.model.denoise
    sampler.model.denoise = lambda x, terms: passes.append(len(x)) or denoise(x, terms)
    assert sampler.sample("car-left-normal", n=3, initial_speed=25.0, seed=0).shape == (3, 15, 2)
    assert passes == [3]  # one conditional pass
    # Asked for more steps, the run goes on from its state: the bank is reused, not drawn again.
    stamp = (tmp_path / "run" / BANK_FILE).stat().st_mtime_ns
    longer = EnergyDistillOptions(**{**options.__dict__, "iterations": 6})
    distil_energy(folder, data, tmp_path / "run", longer, command="test")
    assert (tmp_path / "run" / BANK_FILE).stat().st_mtime_ns == stamp
    rows = (student / "loss.csv").read_text().splitlines()
    assert [row.split(",")[0] for row in rows] == ["iteration", "2", "4", "6"]
    # Other bank settings: a new bank.
    other = EnergyDistillOptions(**{**options.__dict__, "conditions": 8, "iterations": 2})
    distil_energy(folder, data, tmp_path / "other", other, command="test")
    assert np.load(tmp_path / "other" / BANK_FILE)["samples"].shape[0] == 8


def test_the_peak_jerk_weight_sharpens_only_the_peak_jerk_blocks(teacher, tmp_path):
    folder, data = teacher
    options = EnergyDistillOptions(conditions=8, teacher_samples=2, batch_conditions=2, iterations=1)
    scales = {}
    for weight in (1.0, 4.0):
        weighted = EnergyDistillOptions(**{**options.__dict__, "peak_jerk_weight": weight})
        student = distil_energy(folder, data, tmp_path / f"run{weight:g}", weighted, command="test")
        scales[weight] = np.array(read_config(student)["training"]["distillation"]["block_scales"])
    np.testing.assert_allclose(scales[4.0][:-2], scales[1.0][:-2])
    np.testing.assert_allclose(scales[4.0][-2:], scales[1.0][-2:] / 4, rtol=1e-4)


def test_bad_options_and_cli_errors(teacher, tmp_path, capsys):
    with pytest.raises(ValueError, match="student_samples must be >= 2"):
        EnergyDistillOptions(student_samples=1)
    with pytest.raises(ValueError, match="peak_jerk_weight must be a finite weight > 0"):
        EnergyDistillOptions(peak_jerk_weight=0.0)
    with pytest.raises(ValueError, match="class_balance must be in"):
        EnergyDistillOptions(class_balance=1.5)
    with pytest.raises(SystemExit) as exit_info:
        main(["--teacher", "cvae", "--data", str(teacher[1]), "--out", str(tmp_path / "x")])
    assert exit_info.value.code == 2
    assert "only a transfusor checkpoint" in capsys.readouterr().err


@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_the_shipped_student_takes_one_pass_and_follows_the_speed(backend):
    student = TrajectorySampler.from_checkpoint("transfusor_distilled", backend=backend)
    batches = []
    if backend == "torch":
        student.model.register_forward_hook(lambda module, inputs, output: batches.append(len(inputs[0])))
    else:
        denoise = student.model.denoise
        student.model.denoise = lambda x, terms: batches.append(len(x)) or denoise(x, terms)
    samples = student.sample("car-right-normal", n=3, initial_speed=[15.0, 25.0, 35.0], seed=0)
    assert batches == [3]  # one DDIM step, no unconditional pass
    np.testing.assert_allclose(samples[:, 0, 0] / 0.4, [15.0, 25.0, 35.0], rtol=0.05)
    assert np.all(samples[:, -1, 1] < -1.0)  # right lane changes move right
