"""Convert a plain SB3 or rl-zoo3 model (``model.save(...)``, a ``.zip``) into a benchmark policy folder.

    python -m agents.convert_policy MODEL.zip --env TransfusorCutIn-v0 --out DIR [--algo dqn|ppo]
        [--env-config JSON]
    transfusor convert-policy MODEL.zip --env TransfusorCutIn-v0 --out DIR

An SB3 ``.zip`` holds pickled objects (cloudpickle): loading it runs code from the file. Running
this converter is the explicit opt-in to trust the file, once; it writes the safetensors + JSON
folder that ``agents.policy_io.load_policy`` and the stress test read without unpickling anything.
The model's observation and action spaces are checked against the environment's (``--env`` with
``--env-config``), its policy must be an ``MlpPolicy`` whose only policy_kwargs is ``net_arch``.
A model trained under rl-zoo3's ``normalize: true`` expects normalised observations, which the
folder does not carry: convert only models that act on the environment's own observations.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import stable_baselines3

from transfusor_agents.command_line import run_command
from transfusor_agents.policy_io import ALGORITHMS, load_sb3_zip, save_policy, sb3_zip_algorithm

BENCHMARK_ENV = "TransfusorCutIn-v0"


@dataclass(frozen=True, kw_only=True)
class ConvertOptions:
    """One conversion, checked when it is made.

    :param model: the ``.zip`` SB3's ``model.save`` wrote
    :param out: the policy folder to write
    :param env_id: the environment the policy will act in (its spaces are checked)
    :param env_config: that environment's config overrides
    :param algo: the algorithm the zip must hold (None: the one it names)
    """

    model: Path
    out: Path
    env_id: str = BENCHMARK_ENV
    env_config: dict | None = None
    algo: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "model", Path(self.model))
        object.__setattr__(self, "out", Path(self.out))
        if self.model.suffix.lower() != ".zip":
            raise ValueError(f"{self.model} is not a .zip: give the file SB3's model.save wrote")
        if not self.model.is_file():
            raise FileNotFoundError(f"model {self.model} does not exist")
        if self.algo is not None and self.algo not in ALGORITHMS:
            raise ValueError(f"unknown algo (--algo) {self.algo!r}; valid: {', '.join(ALGORITHMS)}")


def policy_net_arch(model) -> dict:
    """The policy_kwargs a policy folder records for ``model``: its net_arch, refused if it needs more.

    :param model: the loaded SB3 model
    """
    where = f"the {type(model).__name__} model"
    if type(model.policy).__name__ not in ("DQNPolicy", "ActorCriticPolicy"):  # what "MlpPolicy" builds
        raise ValueError(
            f"{where} has a {type(model.policy).__name__}; the benchmark runs MlpPolicy policies"
        )
    extra = sorted(set(model.policy_kwargs or {}) - {"net_arch"})
    if extra:
        raise ValueError(
            f"{where} was built with policy_kwargs {extra}; a policy folder keeps net_arch only (JSON values)"
        )
    return {"net_arch": model.policy.net_arch}


def convert(options: ConvertOptions) -> Path:
    """Unpickle ``options.model`` (the caller trusts it), check it against the environment, write the folder.

    :param options: the conversion (see :class:`ConvertOptions`)
    """
    import highway_env  # noqa: F401  (registers highway-env's ids)

    import transfusor_env  # noqa: F401  (registers the Transfusor ids)

    algo = sb3_zip_algorithm(options.model)
    if options.algo is not None and options.algo != algo:
        raise ValueError(f"{options.model} holds a {algo} model, not {options.algo} (--algo)")
    if options.env_id not in gym.registry:
        raise ValueError(f"unknown env id (--env) {options.env_id!r}")
    env = gym.make(options.env_id, config=dict(options.env_config or {}))
    try:
        model = load_sb3_zip(options.model, env)  # its spaces checked against the env's
    finally:
        env.close()
    training = {
        "converted_from": str(options.model),
        "stable_baselines3_version": stable_baselines3.__version__,
        "env_id": options.env_id,
        "env_config": options.env_config or {},
    }
    return save_policy(model, options.out, algo, policy_net_arch(model), training)


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``python -m agents.convert_policy``."""
    parser = argparse.ArgumentParser(
        prog="python -m agents.convert_policy", description=__doc__.splitlines()[0],
        epilog="The .zip is unpickled, which runs code from the file: convert only a file you trust. "
        "The folder written is read without unpickling.",
    )  # fmt: skip
    parser.add_argument("model", help="the .zip of SB3's model.save (unpickled: a file you trust)")
    parser.add_argument("--out", required=True, help="the policy folder to write")
    parser.add_argument("--env", default=BENCHMARK_ENV,
                        help="env id the policy acts in (its spaces are checked)")  # fmt: skip
    parser.add_argument("--env-config", default=None, help="JSON of that env's config overrides")
    parser.add_argument("--algo", choices=sorted(ALGORITHMS), default=None,
                        help="the algorithm the .zip must hold (default: the one it names)")  # fmt: skip
    return parser


def _run(args: argparse.Namespace) -> int:
    from transfusor_agents.train_options import parse_env_config

    options = ConvertOptions(
        model=Path(args.model), out=Path(args.out), env_id=args.env,
        env_config=parse_env_config(args.env_config), algo=args.algo,
    )  # fmt: skip
    print(f"policy written to {convert(options)}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m agents.convert_policy``: 0, or 2 for a user's error (a bad file, other spaces).

    :param argv: the arguments (None: ``sys.argv[1:]``)
    """
    return run_command("agents.convert_policy", build_parser(), _run, argv)


if __name__ == "__main__":
    # From a checkout, ``python -m agents.convert_policy`` runs this file as ``__main__``: run the
    # installed module instead, so that its classes are the installed ones.
    sys.exit(importlib.import_module("transfusor_agents.convert_policy").main())
