"""Hyper-parameters of the tiny models the tests train in seconds, and the tiny ``agents.train`` run."""

from __future__ import annotations

from pathlib import Path

TINY = {"width": 32, "heads": 2, "layers": 1, "feedforward": 64, "class_dim": 16, "step_dim": 16}
TINY_CVAE = {
    "width": 32,
    "heads": 2,
    "layers": 1,
    "feedforward": 64,
    "class_dim": 16,
    "latent_dim": 4,
    "hidden_dim": 32,
}
AGENTS_TRAIN_ENV = "highway-fast-v0"


def agents_train_argv(out: Path, *extra: str, timesteps: int = 30, env: str = AGENTS_TRAIN_ENV) -> list[str]:
    """The arguments of issue 26's tiny RUN: ``python -m agents.train --env highway-fast-v0 --timesteps 30
    --eval-freq 30 --eval-episodes 1 --checkpoint-freq 10 --out RUN``, without progress bar or TensorBoard.

    :param out: the run folder (``--out``)
    :param extra: more arguments, after the others
    :param timesteps: ``--timesteps``
    :param env: ``--env``
    """
    quiet = ["--no-progress", "--no-tensorboard"]
    options = ["--eval-freq", "30", "--eval-episodes", "1", "--checkpoint-freq", "10", *quiet]
    return ["--env", env, "--timesteps", str(timesteps), *options, "--out", str(out), *extra]
