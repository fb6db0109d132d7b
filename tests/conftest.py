"""Fixtures shared by the tests of every folder."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch
from highd_builders import write_tiny_recording

from transfusor_env.data.cut_ins import CutInEvents


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """Tiny models gain nothing from threads, and spinning torch threads crawl when other
    processes share the 2 cores."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def tiny_recording(tmp_path_factory) -> Path:
    """A folder holding the tiny highD recording 01 of highd_builders; tests copy it before changing it."""
    folder = tmp_path_factory.mktemp("tiny_recording")
    write_tiny_recording(folder)
    return folder


CUT_IN_LABELS = ("car-left-normal", "car-right-over", "truck-right-normal")


@pytest.fixture(scope="session")
def cut_in_events() -> Callable[..., CutInEvents]:
    """A builder of random cut-ins seen over 150 km: ``build(n, seed, unplayable)``, labels 60/37/3 %
    of CUT_IN_LABELS, the first ``unplayable`` with a gap of -3 m."""

    def build(n: int = 600, seed: int = 0, unplayable: int = 0) -> CutInEvents:
        rng = np.random.default_rng(seed)
        labels = rng.choice(CUT_IN_LABELS, size=n, p=[0.6, 0.37, 0.03])
        gap = rng.gamma(2.0, 10.0, n)
        gap[:unplayable] = -3.0  # beside the follower at the onset: the environment cannot play these
        return CutInEvents(
            label=labels,
            gap=gap,
            relative_speed=rng.normal(-2.0, 3.0, n),
            ego_speed=rng.normal(28.0, 4.0, n),
            recording_id=np.zeros(n),
            vehicle_id=np.arange(n),
            follower_id=np.arange(n) + n,
            frame=np.zeros(n),
            cbt_frame=np.zeros(n),
            follower_km=150.0,
        )

    return build
