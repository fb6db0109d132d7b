"""Record what the project computes for fixed seeds; compare two records (a refactoring changes none of it).

    python scripts/check_behaviour.py record --out before.json [--work DIR]
    python scripts/check_behaviour.py compare before.json after.json

``record`` runs, each with a fixed seed: a synthetic highD corpus (every file's digest), its
extraction (every array's digest and the summary) and its ``transfusor stats --json``, one epoch
of training of both models (weights and losses), samples of every shipped checkpoint with every
sampler, ``transfusor evaluate --json`` of the shipped transfusor and cvae, episodes of every
registered environment (observations, rewards, flags and info, step by step) and a small stress
test with both suites. Floats are compared bit for bit; wall times and CPU seconds are left out.
``compare`` prints every entry that differs and exits 1 if any does.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

# Keys whose values are times, machines or paths: they differ between any two runs.
VOLATILE = {"wall_s", "cpu_s", "episode_cpu_s", "timing", "seconds", "wall_time_s", "elapsed_s", "machine"}
SAMPLERS = ("ddpm", "ddim", "dpmsolver++")


def digest(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()[:16]


# Where a checkout and the work folder lie differs between two records: strings name them by role.
PLACES: dict[str, str] = {}


def without_places(text: str) -> str:
    for place, role in PLACES.items():
        text = text.replace(place, role)
    return text


def array_digest(array: np.ndarray) -> str:
    if array.dtype.kind == "U":  # a path's length is in the dtype: the text alone is compared
        text = "\0".join(without_places(str(item)) for item in array.ravel())
        return f"str{list(array.shape)}:{digest(text.encode())}"
    array = np.ascontiguousarray(array)
    return f"{array.dtype}{list(array.shape)}:{digest(array.tobytes())}"


def strip_volatile(value):
    if isinstance(value, dict):
        return {k: strip_volatile(v) for k, v in value.items() if k not in VOLATILE}
    if isinstance(value, list):
        return [strip_volatile(v) for v in value]
    return without_places(value) if isinstance(value, str) else value


def transfusor(*args: str) -> str:
    done = subprocess.run(
        [sys.executable, "-m", "transfusor_env.cli", *args], capture_output=True, text=True, check=False
    )
    if done.returncode != 0:
        raise RuntimeError(f"transfusor {' '.join(args)} failed:\n{done.stderr[-2000:]}")
    return done.stdout


def npz_digests(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as arrays:
        return {name: array_digest(arrays[name]) for name in sorted(arrays.files)}


def record_data(work: Path) -> dict:
    highd = work / "highd"
    transfusor("synth", "--out", str(highd), "--recordings", "2", "--seed", "3")
    corpus = {p.name: digest(p.read_bytes()) for p in sorted(highd.iterdir())}
    summary = json.loads(
        transfusor("extract", "--highd", str(highd), "--out", str(work / "lc.npz"), "--json")
    )
    extracted = {p.name: npz_digests(p) for p in sorted(work.glob("lc*.npz"))}
    stats = {p.name: json.loads(transfusor("stats", str(p), "--json")) for p in sorted(work.glob("lc*.npz"))}
    return {
        "corpus": corpus,
        "extract_summary": strip_volatile(summary),
        "extracted": extracted,
        "stats": stats,
    }


def record_training(work: Path) -> dict:
    from safetensors.numpy import load_file

    train_split = work / "lc.npz"
    trained = {}
    for model in ("transfusor", "cvae"):
        out = work / f"trained_{model}"
        transfusor("train", "--data", str(train_split), "--model", model, "--epochs", "1", "--seed", "0",
                   "--out", str(out), "--threads", "1", "--no-progress")  # fmt: skip
        weights = load_file(out / "model.safetensors")
        with (out / "loss.csv").open(newline="") as handle:
            losses = [{k: v for k, v in row.items() if "time" not in k and k not in VOLATILE}
                      for row in csv.DictReader(handle)]  # fmt: skip
        trained[model] = {"weights": {k: array_digest(v) for k, v in sorted(weights.items())}, "loss": losses}
    return trained


def record_samples(work: Path) -> dict:
    from transfusor_env import TrajectorySampler

    samples = {}
    for checkpoint in ("transfusor", "transfusor_distilled", "transfusor_paper", "cvae"):
        speed = ["--speed", "28"] if TrajectorySampler.from_checkpoint(checkpoint).speed_conditioned else []
        # The CVAE has no sampler to choose: its one way to generate is recorded once.
        for sampler in SAMPLERS if checkpoint != "cvae" else (None,):
            out = work / f"sample_{checkpoint}_{sampler}.npz"
            chosen = ["--sampler", sampler] if sampler else []
            # dpmsolver++ takes fewer steps than the schedule has (transfusor_paper: 100 of 100).
            chosen += ["--steps", "20"] if sampler == "dpmsolver++" else []
            transfusor("sample", "--checkpoint", checkpoint, "--label", "car-left-over", "--n", "6",
                       *chosen, "--seed", "5", *speed, "--out", str(out))  # fmt: skip
            samples[f"{checkpoint}/{sampler}"] = npz_digests(out)
    return samples


def record_evaluation() -> dict:
    report = json.loads(transfusor("evaluate", "--checkpoint", "transfusor", "--checkpoint", "cvae", "--json",
                                   "--seed", "0", "--threads", "1"))  # fmt: skip
    return strip_volatile(report)


def record_episodes() -> dict:
    import gymnasium as gym

    import transfusor_env

    episodes = {}
    for env_id in transfusor_env.ENV_IDS:
        env = gym.make(env_id)
        for seed in (0, 1):
            obs, info = env.reset(seed=seed)
            steps = [array_digest(obs)]
            for t in range(40):
                obs, reward, terminated, truncated, info = env.step((t // 3) % env.action_space.n)
                flat = json.dumps(info, sort_keys=True, default=repr)
                steps.append(
                    f"{array_digest(obs)} {float(reward)!r} {terminated} {truncated} {digest(flat.encode())}"
                )
                if terminated or truncated:
                    break
            episodes[f"{env_id}/seed{seed}"] = steps
        env.close()
    return episodes


def record_stress_test() -> dict:
    from transfusor_agents.stress_test import stress_test

    document = stress_test(
        ["idm", "ego_highway"], suite="all", episodes=1, out=None, seed=11, workers=1, gaps=[10.0, 40.0],
        relative_speeds=[-10.0, 0.0], labels=["car-left-over", "truck-right-less", "highway-env"],
        progress=False, plain_episodes=2,
    )  # fmt: skip
    return strip_volatile(document)


def record(out: Path, work: Path | None) -> None:
    with tempfile.TemporaryDirectory() as temporary:
        work = Path(work or temporary)
        work.mkdir(parents=True, exist_ok=True)
        PLACES[str(work.resolve())] = "<work>"
        import transfusor_env  # the checkout recorded: the one Python imports, wherever this script lies

        PLACES[str(Path(transfusor_env.__file__).resolve().parents[1])] = "<checkout>"
        parts = {}
        for name, step in (
            ("data", lambda: record_data(work)),
            ("training", lambda: record_training(work)),
            ("samples", lambda: record_samples(work)),
            ("evaluation", record_evaluation),
            ("episodes", record_episodes),
            ("stress_test", record_stress_test),
        ):
            print(f"recording {name}", file=sys.stderr, flush=True)
            parts[name] = step()
    out.write_text(json.dumps(parts, indent=1, sort_keys=True, default=repr))


def differences(a, b, where: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        found = [f"{where}/{k}: only in the first" for k in sorted(set(a) - set(b))]
        found += [f"{where}/{k}: only in the second" for k in sorted(set(b) - set(a))]
        for key in sorted(set(a) & set(b)):
            found += differences(a[key], b[key], f"{where}/{key}")
        return found
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [
            d for i, (x, y) in enumerate(zip(a, b, strict=True)) for d in differences(x, y, f"{where}[{i}]")
        ]
    return [] if a == b else [f"{where}: {json.dumps(a)[:120]} != {json.dumps(b)[:120]}"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    recording = commands.add_parser("record", help="record the outputs of this checkout")
    recording.add_argument("--out", required=True, type=Path, help="JSON file to write")
    recording.add_argument("--work", type=Path, default=None, help="keep the intermediate files here")
    comparing = commands.add_parser("compare", help="compare two records")
    comparing.add_argument("first", type=Path)
    comparing.add_argument("second", type=Path)
    args = parser.parse_args(argv)
    if args.command == "record":
        record(args.out, args.work)
        return 0
    found = differences(json.loads(args.first.read_text()), json.loads(args.second.read_text()))
    for line in found:
        print(line)
    print(f"{len(found)} difference(s)")
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
