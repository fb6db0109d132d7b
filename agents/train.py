"""Train an SB3 ego policy on any registered environment.

    python -m agents.train --env TransfusorHighwayFast-v0 --algo dqn --timesteps 20000 \
        --n-envs 1 --seed 0 --out DIR [--resume | --overwrite] [--engine episode|batched]

Hyper-parameters come from ``agents/hyperparams/{algo}.yml`` (rl-zoo3's format; values from
highway-env's own SB3 examples); an env id that file does not list uses its highway-fast-v0
entry. With ``--engine episode`` (the default), K > 1 environments run in a SubprocVecEnv, every
environment wrapped in Monitor; with ``--engine batched``, the K environments are episodes of the
batched engine stepped in lockstep in this process, the policy acting on all of them with one
forward pass (TransfusorCutIn-v0 only). The learning curves go to ``training_episodes.csv`` (every
training episode: reward, length, crash, mean speed) and ``evaluations.csv`` (greedy episodes
every --eval-freq steps: with ``--eval-set stream``, the default, --eval-episodes of one
per-episode environment seeded the same each time; with ``--eval-set fixed``, a fixed set of
--eval-episodes seeds, the same for every run, on the batched engine for a batched run). The best
evaluation by ``--select`` (``reward``, the highest mean reward, the default; ``crashes``, the lowest
crash rate, ties by the higher mean speed; below ``--min-eval-speed`` m/s an evaluation ranks after
all others) is what ``--keep best`` saves. ``--hyperparams-entry``
names the file's entry to use instead of the env id's (``benchmark-reward``). A progress bar
comes along, and TensorBoard logs when tensorboard is installed (``--tensorboard`` insists on it,
``--no-tensorboard`` turns it off). Every --checkpoint-freq steps the run writes a resume state
(weights, optimizer, counters, DQN's replay buffer: safetensors, npz and JSON, never a pickle) to
``out/resume``; ``--resume`` continues from it, to a larger --timesteps if asked, with the
hyper-parameters it was trained with (a note lists any that today's file would change). The
resumed run meets new episodes (its environments, exploration and replay sampling are reseeded
past the steps already taken), so it is not bit-identical to an uninterrupted one. The policy is
saved as safetensors + JSON (``agents.policy_io``) with how it was trained.

Nothing in ``out`` is written or replaced before the run is validated: its arguments, its
hyper-parameters, its env config (one environment is built, reset and stepped in this process,
before any SubprocVecEnv worker starts) and, to resume, every file of the resume state, the
learning curves and ``best.json``. ``--overwrite`` then moves the old folder aside whole (one
rename, to ``OUT.replaced-N``); a run holds its folder's lock while it writes. Bad input is one
line on stderr and exit status 2; a failed write (a full disk) one line and exit status 1, the
files left as they were at the last resume state. ``--resume`` of a run already at --timesteps
(a re-launched job) trains and writes nothing, says so on stderr and exits 0.
"""

from __future__ import annotations

import argparse
import copy
import importlib
import os
import platform
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from safetensors import SafetensorError
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import CallbackList

from transfusor_agents.command_line import CommandFailed, run_command
from transfusor_agents.evaluation_callback import (  # noqa: F401  (the names callers import from here)
    CURVES,
    EVAL_SEED_OFFSET,
    EVALUATIONS,
    EVALUATIONS_HEADER,
    TRAINING_EPISODES,
    TRAINING_EPISODES_HEADER,
    LearningCurve,
    ResumePoint,
)
from transfusor_agents.policy_io import ALGORITHMS, save_policy
from transfusor_agents.resume import (  # noqa: F401  (the names callers import from here)
    BEST_JSON,
    BEST_WEIGHTS,
    REPLAY_BUFFER,
    RESUME,
    STATE_JSON,
    STATE_WEIGHTS,
    RunRecord,
    kept_hyperparameters,
    load_training_state,
    read_best,
    read_best_weights,
    read_training_state,
    resumable,
    save_training_state,
    trimmed_csv,
)
from transfusor_agents.train_options import (  # noqa: F401  (the names callers import from here)
    ENGINES,
    EVAL_SETS,
    HYPERPARAMS,
    KEEP,
    SELECTIONS,
    RunPlan,
    TrainOptions,
    check_count,
    check_hyperparameters,
    load_hyperparams,
    parse_env_config,
    parse_policy_kwargs,
    plan_run,
    qualified_env_id,
    tensorboard_folder,
)
from transfusor_agents.training_envs import CONFIG_ERRORS, evaluator, probe_env, training_env
from transfusor_env.files import (
    AlreadyTrained,
    FolderBusyError,
    atomic_write_text,
    move_aside,
    run_folder_lock,
)

# What the command line reports as a user's error (exit 2), and as a failed write (exit 1).
USER_ERRORS = (ValueError, FileNotFoundError, FolderBusyError, PermissionError, IsADirectoryError,
               NotADirectoryError, FileExistsError)  # fmt: skip
WRITE_ERRORS = (OSError, SafetensorError)


def machine_record() -> dict:
    """Where a training ran, for the policy's record."""
    return {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version()}


def build_model(
    algo: str, env, policy_kwargs: dict, algo_kwargs: dict, where: str, **kwargs
) -> BaseAlgorithm:
    """The SB3 algorithm on ``env``, or a ValueError naming ``where`` when it refuses the hyper-parameters.

    :param algo: the algorithm, one of ``ALGORITHMS``
    :param env: the environment or VecEnv it trains on
    :param policy_kwargs: the policy's arguments
    :param algo_kwargs: the algorithm's arguments
    :param where: where the hyper-parameters come from, for the message
    :param kwargs: passed on (seed, tensorboard_log)
    """
    try:
        return ALGORITHMS[algo](
            "MlpPolicy", env, policy_kwargs=copy.deepcopy(policy_kwargs), device="cpu", verbose=0,
            **kwargs, **algo_kwargs,
        )  # fmt: skip
    except CONFIG_ERRORS as error:
        raise ValueError(f"{where}: {algo} does not accept these hyper-parameters ({type(error).__name__}: "
                         f"{error})") from None  # fmt: skip


@dataclass
class _Start:
    """Where a run starts: from scratch, or from its resume state and what it kept of its curves."""

    done: int = 0
    best: dict | None = None
    curves: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)


def train(options: TrainOptions) -> Path:
    """Train, evaluate periodically and save a policy folder; returns it.

    Everything is validated before anything in ``options.out`` is written or replaced: the
    options, the hyper-parameters, the env config (one environment is built, reset and stepped
    here) and, on a resume, every file of the run. ``overwrite`` then moves the previous folder
    aside whole, to ``OUT.replaced-N`` (a note says where). The run holds the folder's lock while
    it writes it.

    :param options: the run (see :class:`TrainOptions`)
    :raises FolderBusyError: another process is writing ``options.out``
    """
    if not isinstance(options, TrainOptions):
        raise TypeError(f"train takes a TrainOptions, got {type(options).__name__}")
    plan = plan_run(options)
    record = RunRecord(
        options.algo, options.env_id, plan.env_config, options.seed, options.n_envs, options.engine,
        plan.hyperparameters, plan.timesteps,
    )  # fmt: skip
    tensorboard_log = tensorboard_folder(options.out, options.tensorboard)
    absolute = Path(os.path.abspath(options.out))
    if options.overwrite and (absolute == Path.cwd() or absolute in Path.cwd().parents):
        raise ValueError(
            f"--out {options.out} with --overwrite: the working folder cannot be moved aside; name a run "
            "folder"
        )
    with run_folder_lock(absolute):
        return _TrainingRun(options, plan, record, tensorboard_log).run()


class _TrainingRun:
    """One validated run in its locked folder, step by step (:func:`train`)."""

    def __init__(self, options: TrainOptions, plan: RunPlan, record: RunRecord, tensorboard_log: str | None):
        self.options, self.plan, self.record, self.tensorboard_log = options, plan, record, tensorboard_log
        self.out = options.out

    def run(self) -> Path:
        start = self._start()
        hyper = start.meta["hyperparameters"] if self.options.resume else self.record.hyperparameters
        policy_kwargs = hyper["policy_kwargs"]
        algo_kwargs = {k: v for k, v in hyper.items() if k != "policy_kwargs"}
        # Where the hyper-parameters come from.
        where = str(self.out / RESUME / STATE_JSON) if self.options.resume else self.plan.source
        transfusor_config = self._probe(policy_kwargs, algo_kwargs, where)
        if self.options.overwrite:
            moved = move_aside(self.out)
            if moved is not None:
                print(f"agents.train: the previous contents of {self.out} were moved to {moved}",
                      file=sys.stderr)  # fmt: skip
        self.out.mkdir(parents=True, exist_ok=True)
        model, curve = self._learn(start, policy_kwargs, algo_kwargs, where)
        training = self._training_record(transfusor_config, curve)
        weights = read_best_weights(self.out, model) if self.options.keep == "best" else None
        # The policy before the final resume state: if either write fails, the state is the last
        # checkpoint's and --resume finishes the run and writes both again.
        folder = save_policy(model, self.out, self.options.algo, policy_kwargs, training, weights=weights)
        save_training_state(model, self.out / RESUME, self.record)
        return folder

    def _start(self) -> _Start:
        """The folder's state checked against the options; a resume's state, curves and best read."""
        out, options = self.out, self.options
        if out.exists() and not out.is_dir():
            raise ValueError(f"--out {out} is a file; give a folder")
        has_state = (out / RESUME / STATE_JSON).is_file()
        if options.resume and not has_state:
            raise FileNotFoundError(f"nothing to resume: {out / RESUME} holds no training state")
        if not (options.resume or options.overwrite) and (has_state or (out / "policy.json").is_file()):
            raise ValueError(f"{out} already holds a policy or a training state: pass resume or overwrite")
        if not options.resume:
            return _Start()
        meta = read_training_state(out / RESUME)
        self.record.check_agrees(meta, out / RESUME)
        done = meta["num_timesteps"]
        if done >= self.plan.timesteps:
            raise AlreadyTrained(
                f"--resume: {out} has trained {done} steps already, not fewer than --timesteps "
                f"{self.plan.timesteps}: nothing to train, its policy is unchanged; give --timesteps above "
                f"{done} to go on"
            )
        kept = meta["hyperparameters"]
        check_hyperparameters(options.algo, kept, kept["policy_kwargs"], str(out / RESUME / STATE_JSON))
        curves = {name: trimmed_csv(out / name, header, done) for name, header in CURVES}
        best = read_best(out)
        if best is not None and best["timesteps"] > done:
            best = None  # an evaluation after the resume state: the resumed run repeats it
        if best is not None:
            self._check_best_agrees(best, out)
        return _Start(done, best, curves, meta)

    def best_extra(self) -> dict:
        """What ``best.json`` records beside the evaluation: how it was chosen and on which episodes."""
        options = self.options
        return {
            "select": options.select,
            "min_eval_speed": options.min_eval_speed,
            "eval_set": options.eval_set,
            "eval_episodes": options.eval_episodes,
        }

    def _check_best_agrees(self, best: dict, out: Path) -> None:
        """ValueError unless the resumed run's best was chosen as this run asks (old runs: reward/stream)."""
        recorded = {"select": "reward", "min_eval_speed": 0.0, "eval_set": "stream", **best}
        for key, asked in self.best_extra().items():
            if key in recorded and recorded[key] != asked:
                raise ValueError(
                    f"cannot resume: {out / BEST_JSON} was chosen with {key} {recorded[key]!r}, this run "
                    f"asks for {asked!r}; resume with the run's own evaluation options"
                )
        if self.options.select == "crashes" and not all(k in best for k in ("crash_rate", "mean_speed")):
            raise ValueError(f"cannot resume: {out / BEST_JSON} lacks crash_rate or mean_speed")

    def _probe(self, policy_kwargs: dict, algo_kwargs: dict, where: str) -> dict | None:
        """One environment run here (and, for a new run, the model built on it); its transfusor config."""
        probe = probe_env(self.plan.qualified_env_id, self.plan.env_config, self.options.seed)
        try:
            if not self.options.resume:  # the hyper-parameters meet SB3's constructor before a move aside
                build_model(self.options.algo, probe, policy_kwargs, algo_kwargs, where)
            return copy.deepcopy(probe.unwrapped.config.get("transfusor"))
        finally:
            probe.close()

    def _learn(self, start: _Start, policy_kwargs: dict, algo_kwargs: dict, where: str):
        """Build the environments and the model, restore a resume state, learn; the model and its curve."""
        options, plan = self.options, self.plan
        env = training_env(
            plan.qualified_env_id, plan.env_config, engine=options.engine, n_envs=options.n_envs,
            seed=options.seed + start.done, monitor_dir=self.out / "monitor", resume=options.resume,
        )  # fmt: skip
        evaluate = evaluator(
            plan.qualified_env_id, plan.env_config, eval_set=options.eval_set, engine=options.engine,
            episodes=options.eval_episodes, seed=options.seed + EVAL_SEED_OFFSET,
        )  # fmt: skip
        try:
            model = build_model(options.algo, env, policy_kwargs, algo_kwargs, where, seed=options.seed,
                                tensorboard_log=self.tensorboard_log)  # fmt: skip
            if options.resume:
                self._restore(model, start)
            self._reset_curves(start)
            curve = LearningCurve(self.out, evaluate, options.eval_freq, options.select,
                                  options.min_eval_speed, start.best, self.best_extra())  # fmt: skip
            callbacks = CallbackList([curve, ResumePoint(self.out, options.checkpoint_freq, self.record,
                                                         plan.timesteps)])  # fmt: skip
            model.learn(
                total_timesteps=plan.timesteps - start.done, callback=callbacks,
                progress_bar=options.progress_bar, reset_num_timesteps=not options.resume,
            )  # fmt: skip
            if curve.last_evaluated_at != model.num_timesteps:
                curve.evaluate()
        finally:
            env.close()
            evaluate.close()
        return model, curve

    def _restore(self, model: BaseAlgorithm, start: _Start) -> None:
        """A resumed run's model, counters and record as its resume state left them."""
        load_training_state(model, self.out / RESUME, start.meta)
        if start.best is not None:
            read_best_weights(self.out, model)
        self.record.wall_time_s = start.meta["wall_time_s"]
        self.record.hyperparameters = kept_hyperparameters(
            start.meta, self.record.hyperparameters, self.plan.source, self.out / RESUME
        )
        # The constructor seeded the env, numpy and torch with ``seed``, which would replay the first
        # episodes and exploration draws: the resumed run meets new ones, seeded past the steps taken.
        model.set_random_seed(self.options.seed + start.done)

    def _reset_curves(self, start: _Start) -> None:
        """Validated: the learning curves drop what the resumed run repeats (all of it for a new run)."""
        for name, header in CURVES:
            if self.options.resume:
                text = start.curves.get(name)
            else:
                text = ",".join(header) + "\n" if (self.out / name).is_file() else None
            if text is not None:
                atomic_write_text(self.out / name, text)
        if start.best is None:
            for name in (BEST_JSON, BEST_WEIGHTS):  # JSON first: weights without it are never read
                (self.out / name).unlink(missing_ok=True)

    def _training_record(self, transfusor_config: dict | None, curve: LearningCurve) -> dict:
        """How the policy was trained, as its policy.json records it."""
        options, record = self.options, self.record
        engine = {} if options.engine == "episode" else {"engine": options.engine}
        kept = {"weights": options.keep, **self.best_extra()}
        if options.keep == "best":
            kept["best_evaluation"] = curve.best
        return {
            "command": options.command,
            "env_id": record.env_id,
            "env_config": record.env_config,
            "transfusor_config": transfusor_config,
            "seed": options.seed,
            "timesteps": self.plan.timesteps,
            "n_envs": options.n_envs,
            **engine,
            "hyperparameters": record.hyperparameters,
            **({"hyperparams_entry": options.hyperparams_entry} if options.hyperparams_entry else {}),
            "wall_time_s": round(record.wall_time(), 1),
            "resumed": options.resume,
            "last_eval_mean_reward": curve.last_mean_reward,
            "kept": kept,
            "machine": machine_record(),
            "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``python -m agents.train``."""
    parser = argparse.ArgumentParser(prog="python -m agents.train", description=__doc__.splitlines()[0])
    add = parser.add_argument
    add("--env", required=True, help="registered env id, e.g. TransfusorHighwayFast-v0")
    add("--algo", choices=sorted(ALGORITHMS), default="dqn", help="SB3 algorithm")
    add("--timesteps", type=int, default=None, help="environment steps (default: the yml's)")
    add("--n-envs", type=int, default=1,
        help="environments at once (with --engine episode, a SubprocVecEnv if > 1)")  # fmt: skip
    add("--engine", choices=ENGINES, default="episode",
        help="episode: one highway-env episode per environment; batched: all of them in lockstep in this "
             "process on the batched engine (TransfusorCutIn-v0)")  # fmt: skip
    add("--seed", type=int, default=0, help="random seed")
    add("--out", required=True, help="output folder for the policy and its logs")
    add("--env-config", default=None, help="JSON of env config overrides")
    add("--eval-freq", type=int, default=5000, help="environment steps between evaluations")
    add("--eval-episodes", type=int, default=5, help="episodes per evaluation")
    add("--eval-set", choices=EVAL_SETS, default="stream",
        help="stream: one environment seeded the same each evaluation; fixed: episode k seeded 2**32 + k "
             "each time, the same set for every run (batched for a batched run)")  # fmt: skip
    add("--select", choices=SELECTIONS, default="reward",
        help="the best evaluation (--keep best): reward, the highest mean reward; crashes, the lowest crash "
             "rate, ties by the higher mean speed")  # fmt: skip
    add(
        "--min-eval-speed",
        type=float,
        default=0.0,
        help="m/s: evaluations slower than this rank after all others for --select, the faster first",
    )
    add(
        "--hyperparams-entry",
        default=None,
        help="the hyper-parameter file's entry to use instead of the env id's (e.g. benchmark-reward)",
    )
    add("--no-progress", action="store_true", help="hide the progress bar")
    add("--checkpoint-freq", type=int, default=10_000,
        help="environment steps between resume states (out/resume)")  # fmt: skip
    add("--keep", choices=KEEP, default="last", help="the policy saved: the last weights or the best greedy "
        "evaluation's")  # fmt: skip
    start = parser.add_mutually_exclusive_group()
    start.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --out up to --timesteps (the steps already taken included)",
    )
    start.add_argument("--overwrite", action="store_true",
                       help="start afresh in an --out that holds a policy or a resume state; once the "
                       "new run is validated, the old folder is moved aside whole, to "
                       "OUT.replaced-N")  # fmt: skip
    logging = parser.add_mutually_exclusive_group()
    logging.add_argument(
        "--tensorboard",
        dest="tensorboard",
        action="store_true",
        default=None,
        help="require TensorBoard logs (default: log when tensorboard is installed)",
    )
    logging.add_argument("--no-tensorboard", dest="tensorboard", action="store_false",
                         help="no TensorBoard logs")  # fmt: skip
    return parser


def _run(args: argparse.Namespace) -> int:
    options = TrainOptions(
        env_id=args.env, out=Path(args.out), algo=args.algo, timesteps=args.timesteps, n_envs=args.n_envs,
        engine=args.engine, seed=args.seed, env_config=parse_env_config(args.env_config),
        eval_freq=args.eval_freq, eval_episodes=args.eval_episodes, eval_set=args.eval_set,
        select=args.select, min_eval_speed=args.min_eval_speed, hyperparams_entry=args.hyperparams_entry,
        checkpoint_freq=args.checkpoint_freq,
        keep=args.keep, resume=args.resume, overwrite=args.overwrite, tensorboard=args.tensorboard,
        progress_bar=not args.no_progress, command=args.command,
    )  # fmt: skip
    try:
        folder = train(options)
    except AlreadyTrained as error:
        # Not a failure: the run asked for is done (a re-launched job finds it so), and nothing was
        # written, so it must not say "policy written".
        print(f"agents.train: {error}", file=sys.stderr)
        return 0
    except USER_ERRORS:  # some are OSErrors too: a user's error, not a failed write
        raise
    except WRITE_ERRORS as error:  # a full disk, a quota, a file size limit: every file stays whole
        raise CommandFailed(
            f"could not write the run in {args.out}: {error}. {resumable(Path(args.out))}", exit_status=1
        ) from None
    print(f"policy written to {folder}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m agents.train``: train a policy; 0, 2 for a user's error, 1 for a failed write.

    :param argv: the arguments (None: ``sys.argv[1:]``)
    """
    return run_command("agents.train", build_parser(), _run, argv, user_errors=USER_ERRORS)


if __name__ == "__main__":
    # From a checkout, ``python -m agents.train`` runs this file as ``__main__``: run the
    # installed module instead, so that worker processes and pickles name one module.
    sys.exit(importlib.import_module("transfusor_agents.train").main())
