"""The paper's headline setting (Figure 3): 21 DoF, 30k train / 5k test, seeds 0–2.

3 Kuka arms, 25 obstacles, default arrangement, uniform sampling. Each seed's data are labelled
once by PyBullet and shared by every model. Prints accuracy / TPR / TNR / train s / µs per
configuration (batch 5 000, FK included, CPU, torch's thread count stated) as mean ± std over
seeds, next to the paper's numbers (method.md §F.1–F.2) and PyBullet's µs per configuration
on the same test configurations.

    python benchmarks/headline.py                 # the full setting (~1 h on 2 cores)
    python benchmarks/headline.py --quick         # 3k/1k, 1 seed: a smoke run in minutes
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import torch

from deepcollide_core.kinematics import SceneKinematics
from deepcollide_core.models import fit_model
from deepcollide_core.pipeline import evaluate, label_request
from deepcollide_core.spec import TrainingRequest, resolve_scene

OUT = Path(__file__).parent / "out"

MODELS: dict[str, dict[str, Any]] = {
    "deepcollide-paper": {
        "kind": "deepcollide",
        "params": {"frequencies": 12, "sigma": 1.0, "beta": 1.0, "recipe": "paper"},
    },
    "deepcollide-default": {
        "kind": "deepcollide",
        "params": {"frequencies": 12, "sigma": 1.0, "beta": 1.0, "recipe": "default"},
    },
    "fastron-30k": {
        "kind": "fastron",
        "params": {"gamma": 1.0, "beta": 1.0, "max_updates": 30000, "max_support": 30000},
    },
    "fastron-5k": {
        "kind": "fastron",
        "params": {"gamma": 5.0, "beta": 500.0, "max_updates": 5000, "max_support": 3000},
    },
}

PAPER = {
    "deepcollide-paper": "87.61 ± 1.33 / 89.9 / 81.9 / 14.1 (GPU) / 45.1",
    "deepcollide-default": "(paper recipe: 87.61 ± 1.33)",
    "fastron-30k": "80.45 ± 2.3 / 84.8 / 69.4 / 42.1 / 401",
    "fastron-5k": "62.78 (γ=5, β=500, 5k/3k)",
}


def request_for(seed: int, model: dict[str, Any], train: int, test: int) -> TrainingRequest:
    return TrainingRequest.model_validate(
        {
            "scene": {"generate": {"robots": 3, "obstacles": 25, "seed": seed}},
            "dataset": {"train": train, "test": test, "seed": seed},
            "model": model,
        }
    )


def run_seed(seed: int, names: list[str], train: int, test: int) -> dict[str, dict[str, Any]]:
    first = request_for(seed, MODELS[names[0]], train, test)
    scene = resolve_scene(first.scene)
    began = time.perf_counter()
    labelled, pybullet_seconds = label_request(first, scene)
    print(
        f"seed {seed}: labelled {train + test} in {time.perf_counter() - began:.0f} s, "
        f"test collision rate {labelled['test'].collision_rate:.3f}",
        flush=True,
    )
    kinematics = SceneKinematics.from_scene(scene)
    fit_part, validation = labelled["train"].split(first.dataset.validation_fraction)
    results = {}
    for name in names:
        request = request_for(seed, MODELS[name], train, test)
        fit = fit_model(
            request.model,
            kinematics,
            fit_part.q,
            fit_part.y,
            validation.q,
            validation.y,
            terms_train=fit_part.terms,
            terms_val=validation.terms,
            term_names=fit_part.term_names,
        )
        results[name] = evaluate(
            fit.model, labelled["test"], validation, pybullet_seconds, fit.train_seconds
        )
        print(
            f"  {name}: accuracy {results[name]['accuracy']:.4f}, train {fit.train_seconds:.0f} s",
            flush=True,
        )
    return results


def mean_std(values: list[float], scale: float = 1.0, digits: int = 2) -> str:
    scaled = [v * scale for v in values]
    if len(scaled) == 1:
        return f"{scaled[0]:.{digits}f}"
    return f"{statistics.mean(scaled):.{digits}f} ± {statistics.stdev(scaled):.{digits}f}"


def table(per_seed: list[dict[str, dict[str, Any]]], names: list[str]) -> str:
    columns = [
        "model", "accuracy %", "TPR %", "TNR %", "train s", "µs/config (CPU)",
        "PyBullet µs/config", "speed-up vs PyBullet", "paper: acc / TPR / TNR / train s / µs",
    ]  # fmt: skip
    header = "| " + " | ".join(columns) + " |\n|" + "---|" * len(columns) + "\n"
    rows = []
    for name in names:
        runs = [seed[name] for seed in per_seed]
        cpu = [r["inference_seconds_per_config"]["cpu"] for r in runs]
        bullet = [r["pybullet_seconds_per_config"] for r in runs]
        ratio = [b / c for b, c in zip(bullet, cpu, strict=True)]
        rows.append(
            f"| {name} | {mean_std([r['accuracy'] for r in runs], 100)} | "
            f"{mean_std([r['tpr'] for r in runs], 100, 1)} | "
            f"{mean_std([r['tnr'] for r in runs], 100, 1)} | "
            f"{mean_std([r['train_seconds'] for r in runs], 1, 0)} | "
            f"{mean_std(cpu, 1e6, 1)} | {mean_std(bullet, 1e6, 0)} | "
            f"{mean_std(ratio, 1, 1)}× | {PAPER[name]} |"
        )
    majority = [seed[names[0]]["majority_accuracy"] for seed in per_seed]
    rows.append(f"| majority rule | {mean_std(majority, 100)} | | | | | | | ≈ 62 |")
    return header + "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--train", type=int, default=30_000)
    parser.add_argument("--test", type=int, default=5_000)
    parser.add_argument("--models", nargs="+", default=list(MODELS), choices=list(MODELS))
    parser.add_argument("--quick", action="store_true", help="3k/1k samples, seed 0 only")
    args = parser.parse_args(argv)
    if args.quick:
        args.seeds, args.train, args.test = [0], 3_000, 1_000
    per_seed = [run_seed(seed, args.models, args.train, args.test) for seed in args.seeds]
    machine = (
        f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} torch threads, "
        f"torch {torch.__version__}"
    )
    text = table(per_seed, args.models)
    print(f"\nseeds {args.seeds}, {args.train} train / {args.test} test, {machine}\n")
    print(text)
    OUT.mkdir(exist_ok=True)
    (OUT / "headline.json").write_text(
        json.dumps({"args": vars(args), "machine": machine, "results": per_seed}, indent=2)
    )
    (OUT / "headline.md").write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
