"""The `transfusor` command line: synth | extract | stats | train | sample | evaluate | figures | exposure |
export-scenario, and the ego agents' jobs: stress-test | ego-report | train-ego | train-egos | train-rllib |
convert-policy."""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import zipfile
from collections.abc import Sequence

from transfusor_env.files import FolderBusyError
from transfusor_env.generation.schedule import SAMPLERS, SPACINGS, check_spacing
from transfusor_env.limits import MAX_DPI


def _print_json(document: object) -> None:
    json.dump(document, sys.stdout, indent=2)
    sys.stdout.write("\n")


# --- data commands -------------------------------------------------------------------------


def _add_synth(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser("synth", help="write a calibrated synthetic highD-format corpus")
    parser.add_argument("--out", required=True, help="folder for the NN_*.csv recordings")
    parser.add_argument(
        "--recordings", type=int, default=60, help="number of recordings (lane changes scale with it)"
    )
    parser.add_argument("--seed", type=int, default=0, help="random seed")
    parser.add_argument(
        "--overwrite", action="store_true", help="replace the highD files the folder already holds"
    )
    parser.set_defaults(handler=_run_synth)


def _run_synth(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from transfusor_env.data.synthetic import DEFAULT_SETTINGS, write_corpus

    settings = replace(DEFAULT_SETTINGS, recordings=args.recordings)
    prefixes = write_corpus(args.out, settings, seed=args.seed, overwrite=args.overwrite)
    print(f"wrote {len(prefixes)} highD-format recordings to {args.out}", file=sys.stderr)
    return 0


def _add_extract(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser("extract", help="extract labelled lane changes from highD files")
    parser.add_argument("--highd", required=True, help="folder of highD recordings, or one recording")
    parser.add_argument("--window", choices=("fixed", "dynamic"), default="fixed", help="window kind")
    parser.add_argument(
        "--half-width", type=int, default=75, help="fixed window: frames before and after the CBT"
    )
    parser.add_argument("--out", required=True, help="npz file for the LaneChangeDataset")
    parser.add_argument(
        "--test-fraction",
        type=float,
        default=None,
        help="also write OUT_train.npz and OUT_test.npz, split by recording",
    )
    parser.add_argument("--split-seed", type=int, default=0, help="seed of the split by recording")
    parser.add_argument("--json", action="store_true", help="print the extraction summary as JSON")
    parser.set_defaults(handler=_run_extract)


def _run_extract(args: argparse.Namespace) -> int:
    from pathlib import Path

    from transfusor_env.data.extract import extract_lane_changes
    from transfusor_env.data.highd import recording_files

    stem = Path(args.out).with_suffix("")
    outputs = [Path(args.out)]
    if args.test_fraction is not None:
        outputs += [Path(f"{stem}_train.npz"), Path(f"{stem}_test.npz")]
    inputs = {path.resolve() for path in recording_files(args.highd)}
    for output in outputs:
        if output.resolve() in inputs:
            raise ValueError(f"--out would overwrite the input {output}; choose another file")
        if output.is_dir():
            raise ValueError(f"--out {output} is a folder; give an npz file name")
    dataset = extract_lane_changes(args.highd, window=args.window, half_width=args.half_width)
    # Split before anything is written: a split that fails leaves no half-done output.
    splits = {}
    if args.test_fraction is not None:
        train, test = dataset.split_by_recording(args.test_fraction, seed=args.split_seed)
        splits = {"train": train, "test": test}
    out = dataset.save(args.out)
    summary = {"out": str(out), "lane_changes": len(dataset), **dataset.extraction}
    for (split, part), path in zip(splits.items(), outputs[1:], strict=True):
        summary[split] = {"out": str(part.save(path)), "lane_changes": len(part)}
    if args.json:
        _print_json(summary)
    else:
        skipped = ", ".join(f"{k} {v}" for k, v in dataset.extraction["skipped"].items())
        print(
            f"{len(dataset)} lane changes from {dataset.extraction['crossings']} laneId changes "
            f"in {dataset.extraction['recordings']} recordings ({args.window} window) -> {out}\n"
            f"skipped: {skipped}"
        )
        for split in ("train", "test"):
            if split in summary:
                print(f"{split}: {summary[split]['lane_changes']} -> {summary[split]['out']}")
    return 0


def _add_stats(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser("stats", help="print the paper's Table 1 for a dataset")
    parser.add_argument("dataset", help="npz file written by `transfusor extract`")
    parser.add_argument("--json", action="store_true", help='print {"rows": [...]} as JSON')
    parser.set_defaults(handler=_run_stats)


def _run_stats(args: argparse.Namespace) -> int:
    from transfusor_env.data.dataset import LaneChangeDataset
    from transfusor_env.data.labelling import format_table1

    dataset = LaneChangeDataset.load(args.dataset)
    rows = dataset.table1()
    if args.json:
        _print_json({"window": dataset.window, "rows": rows})
    else:
        print(format_table1(rows, title=f"{args.dataset}: {dataset.window} window"))
    return 0


# --- model commands ------------------------------------------------------------------------


def _add_train(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser("train", help="train the Transfusor or the CVAE baseline")
    parser.add_argument("--data", required=True, help="lane-change dataset npz (training split)")
    parser.add_argument(
        "--model", choices=("transfusor", "cvae"), default="transfusor", help="which model to train"
    )
    parser.add_argument("--speed-conditioned", action="store_true", help="condition on the initial speed too")
    parser.add_argument("--out", required=True, help="checkpoint folder, e.g. checkpoints/NAME")
    parser.add_argument("--epochs", type=int, default=200, help="(maximum) epochs")
    parser.add_argument(
        "--minutes",
        type=float,
        default=None,
        help="time budget; the LR schedule follows it and training stops after it",
    )
    parser.add_argument("--seed", type=int, default=0, help="random seed")
    parser.add_argument("--batch-size", type=int, default=128, help="trajectories per step")
    parser.add_argument("--lr", type=float, default=1e-3, help="peak Adam learning rate")
    parser.add_argument("--warmup-steps", type=int, default=200, help="LR warm-up steps")
    parser.add_argument("--ema-decay", type=float, default=0.999, help="EMA decay of the weights")
    parser.add_argument(
        "--class-balance",
        type=float,
        default=0.0,
        help="sample weight count(class)**-x: 0 uniform, 1 class-balanced",
    )
    parser.add_argument(
        "--gate", choices=("condition", "x"), default="condition", help="gate of the condition-induced layers"
    )
    parser.add_argument(
        "--schedule", choices=("linear", "cosine"), default="linear", help="beta schedule of the diffusion"
    )
    parser.add_argument(
        "--sampler",
        choices=SAMPLERS,
        default="dpmsolver++",
        help="the checkpoint's default sampler (10 steps, or ddpm's all; guidance 2)",
    )
    parser.add_argument(
        "--spacing",
        choices=SPACINGS,
        default="linspace",
        help="the checkpoint's default grid of the dpmsolver++ samplers",
    )
    parser.add_argument("--checkpoint-every", type=int, default=25, help="epochs between checkpoints")
    parser.add_argument(
        "--keep-snapshots",
        action="store_true",
        help="keep a copy of every periodic checkpoint in OUT/snapshots/epoch_NNNN",
    )
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out")
    parser.add_argument(
        "--overwrite", action="store_true", help="start afresh in an --out that holds a checkpoint"
    )
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.set_defaults(handler=_run_train)


def _default_sampling(sampler: str, spacing: str) -> dict:
    """A trained checkpoint's sampler settings: 10 steps (ddpm all K), guidance 2."""
    check_spacing(sampler, spacing)
    sampling = {"sampler": sampler, "steps": 100 if sampler == "ddpm" else 10, "guidance": 2.0}
    return sampling if spacing == "linspace" else {**sampling, "spacing": spacing}


def _run_train(args: argparse.Namespace) -> int:
    from transfusor_env.files import AlreadyTrained
    from transfusor_env.generation.train import TrainingDiverged, TrainOptions, train

    _set_threads(args.threads)
    options = TrainOptions(
        model=args.model,
        speed_conditioned=args.speed_conditioned,
        epochs=args.epochs,
        minutes=args.minutes,
        batch_size=args.batch_size,
        learning_rate=args.lr,
        warmup_steps=args.warmup_steps,
        ema_decay=args.ema_decay,
        seed=args.seed,
        class_balance=args.class_balance,
        checkpoint_every=args.checkpoint_every,
        keep_snapshots=args.keep_snapshots,
        sampling=_default_sampling(args.sampler, args.spacing),
        gate=args.gate,
        schedule=args.schedule,
    )
    command = "transfusor " + " ".join(sys.argv[1:]) if sys.argv[1:] else None
    try:
        out = train(
            args.data,
            args.out,
            options,
            resume=args.resume,
            command=command,
            progress=not args.no_progress,
            overwrite=args.overwrite,
        )
    except TrainingDiverged as error:
        print(f"transfusor train: {error}", file=sys.stderr)
        return 1
    except AlreadyTrained as error:
        # Not a failure: the run the command asks for is done (re-running a finished command is
        # fine), but nothing was written, so it must not say "checkpoint written".
        print(f"transfusor train: {error}", file=sys.stderr)
        return 0
    print(f"checkpoint written to {out}")
    return 0


def _add_sample(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser("sample", help="generate lane changes from a checkpoint")
    parser.add_argument("--label", required=True, help="class such as car-left-over")
    parser.add_argument("--n", type=int, default=20, help="number of trajectories")
    parser.add_argument(
        "--speed", type=float, default=None, help="initial speed in m/s (speed-conditioned checkpoints)"
    )
    parser.add_argument(
        "--checkpoint", default=None, help="checkpoint folder or shipped name (default: transfusor)"
    )
    parser.add_argument("--steps", type=int, default=None, help="fast-sampler steps")
    parser.add_argument("--guidance", type=float, default=None, help="guidance scale")
    parser.add_argument(
        "--sampler", choices=SAMPLERS, default=None, help="diffusion sampler (ddpm = the paper's)"
    )
    parser.add_argument(
        "--spacing",
        choices=SPACINGS,
        default=None,
        help="grid of the dpmsolver++ samplers (default: the checkpoint's)",
    )
    parser.add_argument("--seed", type=int, default=0, help="random seed")
    parser.add_argument("--out", required=True, help="npz file for positions (n, 15, 2)")
    parser.add_argument("--plot", default=None, help="optional image of the trajectories")
    parser.set_defaults(handler=_run_sample)


def _run_sample(args: argparse.Namespace) -> int:
    from pathlib import Path

    import numpy as np

    from transfusor_env.files import atomic_savefig, staged
    from transfusor_env.generation.checkpoint_files import check_guidance
    from transfusor_env.generation.sampler import TrajectorySampler
    from transfusor_env.labels import Label
    from transfusor_env.limits import MAX_SAMPLES

    label = str(Label.parse(args.label))
    if not 1 <= args.n <= MAX_SAMPLES:
        raise ValueError(f"--n must be in 1..{MAX_SAMPLES:,}, got {args.n}")
    if args.guidance is not None:
        check_guidance(args.guidance, "--guidance")
    out = Path(args.out)
    out = out if out.suffix == ".npz" else out.with_name(f"{out.name}.npz")  # as numpy names it
    for path, option in ((out, "--out"), (args.plot, "--plot")):
        if path is not None and Path(path).is_dir():
            raise ValueError(f"{option} {path} is a folder; give a file name")
    sampler = TrajectorySampler.from_checkpoint(args.checkpoint)
    positions = sampler.sample(
        label,
        n=args.n,
        initial_speed=args.speed,
        seed=args.seed,
        steps=args.steps,
        guidance=args.guidance,
        sampler=args.sampler,
        spacing=args.spacing,
    )
    with staged(out) as temporary, temporary.open("wb") as handle:
        np.savez_compressed(
            handle,
            positions=positions,
            label=np.array(label),
            checkpoint=np.array(str(sampler.checkpoint.path)),
        )
    print(f"{len(positions)} trajectories of {label} written to {out}")
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        figure, axes = plt.subplots(figsize=(8, 3))
        for trajectory in positions:
            axes.plot(np.r_[0, trajectory[:, 0]], np.r_[0, trajectory[:, 1]], lw=0.8)
        axes.set_xlabel("x along the road (m)")
        axes.set_ylabel("y to the left (m)")
        axes.set_title(f"{label}, {sampler.checkpoint.path.name}")
        figure.tight_layout()
        atomic_savefig(figure, args.plot, dpi=120)
        plt.close(figure)
        print(f"plot written to {args.plot}")
    return 0


# --- evaluation commands -------------------------------------------------------------------


def _add_evaluate(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "evaluate", help="coverage c1/c2 (the paper's Table 2), realism and control of checkpoints"
    )
    parser.add_argument(
        "--checkpoint",
        action="append",
        default=None,
        help="checkpoint folder or shipped name, repeatable (default: every shipped checkpoint)",
    )
    parser.add_argument(
        "--data", default=None, help="reference lane changes npz (default: the default corpus's test split)"
    )
    parser.add_argument(
        "--train",
        default=None,
        help="training split npz for the data ceiling and memorisation (default: next to --data as "
        "train.npz or NAME_train.npz, else the default corpus's training split)",
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of the generation and of the ceiling's draw"
    )
    parser.add_argument(
        "--min-per-class", type=int, default=20, help="fewest generated trajectories per class"
    )
    parser.add_argument(
        "--guidance-weights",
        type=float,
        nargs="*",
        default=None,
        help="guidance weights of the sweep (default 0 0.5 1 1.5 2 3); none given skips the sweep",
    )
    parser.add_argument("--json", action="store_true", help="print the whole report as one JSON document")
    parser.add_argument("--csv", default=None, help="also write the coverage rows to this CSV file")
    parser.add_argument(
        "--markdown", default=None, help="also write the report as markdown (what is printed without --json)"
    )
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.set_defaults(handler=_run_evaluate)


def _set_threads(threads: int | None) -> None:
    """torch's CPU threads from --threads: checked, and no more than the CPUs (see run_threads)."""
    if threads is None:
        return
    from transfusor_env.generation.numpy_diffusion import check_threads, run_threads

    count = run_threads(check_threads(threads, "--threads"))
    import torch

    torch.set_num_threads(count)


def _training_split_beside(data: str) -> str:
    from pathlib import Path

    path = Path(data)
    stem = path.stem
    candidate = path.with_name("train.npz") if stem == "test" else path.with_name(f"{stem[:-5]}_train.npz")
    if (stem == "test" or stem.endswith("_test")) and candidate.is_file():
        return str(candidate)
    raise ValueError(
        f"--data {data} needs --train (the training split, for the data ceiling and memorisation); "
        "no train.npz or NAME_train.npz lies beside it"
    )


def _run_evaluate(args: argparse.Namespace) -> int:
    from transfusor_env.data.corpus import build_default_corpus
    from transfusor_env.data.dataset import LaneChangeDataset
    from transfusor_env.evaluation.protocol import DEFAULT_GUIDANCE_WEIGHTS, Protocol, evaluate
    from transfusor_env.evaluation.report import format_csv, format_markdown
    from transfusor_env.files import atomic_write_text
    from transfusor_env.generation.checkpoint_files import SHIPPED, check_guidance

    _set_threads(args.threads)
    # Arguments first: a bad one must not wait for the default corpus to be built.
    weights = DEFAULT_GUIDANCE_WEIGHTS if args.guidance_weights is None else tuple(args.guidance_weights)
    for weight in weights:
        check_guidance(weight, "--guidance-weights")
    protocol = Protocol(seed=args.seed, min_per_class=args.min_per_class, guidance_weights=weights)
    if args.data is None:
        paths = build_default_corpus()
        data, train = str(paths["test"]), args.train or str(paths["train"])
    else:
        data = args.data
        train = args.train or _training_split_beside(args.data)
        if args.train is None:
            print(f"transfusor evaluate: training split {train}", file=sys.stderr)
    report = evaluate(
        args.checkpoint or list(SHIPPED),
        LaneChangeDataset.load(data),
        LaneChangeDataset.load(train),
        protocol,
        sweep=bool(weights),
    )
    report.protocol.update(reference=data, train=train)
    if args.csv:
        out = atomic_write_text(args.csv, format_csv(report))
        print(f"transfusor evaluate: coverage rows written to {out}", file=sys.stderr)
    if args.markdown:
        out = atomic_write_text(args.markdown, format_markdown(report) + "\n")
        print(f"transfusor evaluate: markdown report written to {out}", file=sys.stderr)
    if args.json:
        _print_json(report.to_dict())
    else:
        print(format_markdown(report))
    return 0


def _add_figures(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser("figures", help="draw the paper's figures 3, 4, 6, 7 and 8 as PNG")
    parser.add_argument("--out", required=True, help="folder for the PNG files")
    parser.add_argument(
        "--data", default=None, help="lane changes of figures 3 and 4 (default: the whole default corpus)"
    )
    parser.add_argument("--transfusor", default="transfusor", help="diffusion checkpoint of figures 6 and 8")
    parser.add_argument("--cvae", default="cvae", help="CVAE checkpoint of figure 7")
    parser.add_argument("--label", default="car-left-normal", help="class of figure 8")
    parser.add_argument("--seed", type=int, default=0, help="sampling seed")
    parser.add_argument("--dpi", type=int, default=100, help="resolution of the PNG files")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.set_defaults(handler=_run_figures)


def _run_figures(args: argparse.Namespace) -> int:
    from transfusor_env.data.corpus import build_default_corpus
    from transfusor_env.data.dataset import LaneChangeDataset
    from transfusor_env.evaluation.figures import write_figures

    if not 10 <= args.dpi <= MAX_DPI:
        raise ValueError(f"--dpi must be in 10..{MAX_DPI}, got {args.dpi}")
    _set_threads(args.threads)
    data = args.data or build_default_corpus()["all"]
    written = write_figures(
        args.out,
        LaneChangeDataset.load(data),
        transfusor=args.transfusor,
        cvae=args.cvae,
        label=args.label,
        seed=args.seed,
        dpi=args.dpi,
    )
    for name, path in written.items():
        print(f"{name}: {path}")
    return 0


def _add_exposure(commands: argparse._SubParsersAction) -> None:
    # Defaults None: transfusor_env.evaluation.exposure.run fills in its own (not imported here: it
    # imports the environments).
    parser = commands.add_parser(
        "exposure", help="fit the naturalistic cut-in exposure (rate and density) of a highD-format corpus"
    )
    parser.add_argument(
        "--highd", default=None,
        help="folder of highD recordings, or one recording (default: the default synthetic corpus, built "
        "with its recordings kept unless cached)",
    )  # fmt: skip
    parser.add_argument("--out", required=True, help="JSON file for the fitted exposure")
    parser.add_argument(
        "--components", type=int, default=None, help="most mixture components per label, BIC picks (4)"
    )
    parser.add_argument("--seed", type=int, default=None, help="seed of the fits and the normalisers (0)")
    parser.add_argument(
        "--normaliser-samples", type=int, default=None,
        help="Monte Carlo draws of each label's normaliser (1,000,000)",
    )  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print the fitted exposure as JSON")
    parser.set_defaults(handler=_run_exposure)


def _run_exposure(args: argparse.Namespace) -> int:
    from transfusor_env.evaluation.exposure import run

    return run(args)


def _add_export_scenario(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "export-scenario",
        help="write a TransfusorCutIn-v0 episode (e.g. a stress test failure) as OpenSCENARIO + OpenDRIVE",
    )
    parser.add_argument(
        "--scenario", required=True,
        help="config['cut_in_scenario'] as JSON text or a JSON file; a failure record of the stress test "
        '({"cut_in_scenario": ..., "seed": ...}) too',
    )  # fmt: skip
    parser.add_argument("--seed", type=int, default=None, help="the reset's seed (default: the record's)")
    parser.add_argument("--out", required=True, help="folder for the .xosc and .xodr files")
    parser.add_argument(
        "--policy", default=None,
        help="the ego: a reference driver (idm, constant) or a policy folder (default: keeps its lane and "
        "target speed)",
    )  # fmt: skip
    parser.add_argument(
        "--ego", choices=("recorded", "external"), default="recorded",
        help="replay the ego's recorded path, or write its initial state only (for another driver)",
    )  # fmt: skip
    parser.add_argument(
        "--osc-version", choices=("1.0", "1.1", "1.2", "1.3"), default="1.0", help="OpenSCENARIO version"
    )
    parser.add_argument("--name", default=None, help="the files' stem (default: label, seed and a digest)")
    parser.set_defaults(handler=_run_export_scenario)


def _run_export_scenario(args: argparse.Namespace) -> int:
    from pathlib import Path

    from transfusor_env.envs.settings import check_count
    from transfusor_env.export.openscenario import INSTALL, export_cut_in
    from transfusor_env.files import read_json
    from transfusor_env.limits import MAX_SEED

    try:
        import scenariogeneration  # noqa: F401
    except ImportError:
        raise ValueError(INSTALL) from None

    text = args.scenario.strip()
    document = json.loads(text) if text.startswith("{") else read_json(text)
    if not isinstance(document, dict):
        raise ValueError(f"--scenario must hold a JSON object, got {type(document).__name__}")
    seed = args.seed
    if "cut_in_scenario" in document:  # a failure record
        seed = document.get("seed") if seed is None else seed
        document = document["cut_in_scenario"]
    if seed is None:
        raise ValueError("--seed is needed (the scenario is not a failure record holding one)")
    check_count(seed, "--seed", MAX_SEED, low=0)
    make_actor = None
    if args.policy is not None:
        from transfusor_agents.stress_test import make_actor as actor_of

        make_actor = lambda env: actor_of(args.policy, env)  # noqa: E731
    path = export_cut_in(
        document, seed, Path(args.out), make_actor=make_actor, ego=args.ego, name=args.name,
        osc_minor_version=int(args.osc_version.split(".")[1]),
    )  # fmt: skip
    print(f"openscenario: {path}")
    print(f"opendrive: {path.with_suffix('.xodr')}")
    return 0


# --- the ego agents' jobs --------------------------------------------------------------------

# Command -> (the transfusor_agents module whose ``main(argv)`` runs it, its one-line help). Each
# takes the options of ``python -m agents.X`` and prints that command's help; the module is
# imported only when its command runs (torch, SB3 and Ray stay unloaded for the others).
AGENT_COMMANDS: dict[str, tuple[str, str]] = {
    "stress-test": ("transfusor_agents.stress_test", "the cut-in benchmark of ego policies"),
    "ego-report": ("transfusor_agents.ego_report", "learning curves and targets of agents.train_egos runs"),
    "train-ego": ("transfusor_agents.train", "train one SB3 ego policy"),
    "train-egos": ("transfusor_agents.train_egos", "train the ego policies of both setups over seeds"),
    "train-rllib": ("transfusor_agents.train_rllib", "train an ego policy with RLlib, on Ray"),
    "convert-policy": ("transfusor_agents.convert_policy", "an SB3 or rl-zoo3 .zip to a policy folder"),
}


def run_agent_command(command: str, argv: Sequence[str]) -> int:
    """Run an agent command's module ``main`` on the arguments after the command's name.

    :param command: a key of AGENT_COMMANDS
    :param argv: the arguments after it, as ``python -m agents.X`` takes them
    """
    if command not in AGENT_COMMANDS:
        raise ValueError(f"unknown agent command {command!r}; valid: {', '.join(AGENT_COMMANDS)}")
    module, _ = AGENT_COMMANDS[command]
    return int(importlib.import_module(module).main(list(argv)) or 0)


# --- entry point ---------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="transfusor", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    for add in (
        _add_synth, _add_extract, _add_stats, _add_train, _add_sample, _add_evaluate, _add_figures,
        _add_exposure, _add_export_scenario,
    ):  # fmt: skip
        add(commands)
    for command, (_, help_line) in AGENT_COMMANDS.items():  # listed here; main hands them their arguments
        commands.add_parser(command, help=help_line, add_help=False)
    return parser


# Errors a user causes with a bad argument or file: one line on stderr and exit status 2.
# (json.JSONDecodeError is a ValueError; readers turn truncated or foreign files into ValueErrors
# naming the file, and these catch what the operating system says about a path.)
USER_ERRORS = (ValueError, FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError,
               FileExistsError, zipfile.BadZipFile, EOFError, FolderBusyError)  # fmt: skip


def _one_line(error: BaseException) -> str:
    return str(error).splitlines()[0] if str(error).strip() else type(error).__name__


def main(argv: Sequence[str] | None = None) -> int:
    from safetensors import SafetensorError

    arguments = sys.argv[1:] if argv is None else list(argv)
    if arguments and arguments[0] in AGENT_COMMANDS:  # its module parses and reports its own errors
        return run_agent_command(arguments[0], arguments[1:])
    args = build_parser().parse_args(arguments)
    try:
        return int(args.handler(args) or 0)
    except USER_ERRORS as error:
        print(f"transfusor {args.command}: error: {_one_line(error)}", file=sys.stderr)
        return 2
    except (OSError, SafetensorError) as error:
        # What the system says about a write or read that failed (a full disk, a file size limit,
        # an I/O error): the files the project writes are replaced atomically, so the old ones stand.
        print(f"transfusor {args.command}: error: {_one_line(error)}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
