"""The paper's 21-DoF test bed shared by headline.py and beyond.py: requests, cached labels.

3 Kuka arms, 25 obstacles, default arrangement, seed s = the authors' environment s; uniform
sampling; configurations seeded by the same s. Labels are deterministic, so each (seed, train,
test) is labelled once and cached as .npz under benchmarks/out/data.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import statistics
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from deepcollide_core.clearance import world_factory
from deepcollide_core.dataset import Dataset
from deepcollide_core.evaluation import time_inference
from deepcollide_core.fastpath import serving_module
from deepcollide_core.models import import_model
from deepcollide_core.pipeline import PYBULLET_TIMING_ROWS, label_request, run_training
from deepcollide_core.registry import Registry
from deepcollide_core.simulation import CollisionWorld
from deepcollide_core.spec import TrainingRequest, resolve_scene

OUT = Path(__file__).parent / "out"
PAPER_DEEPCOLLIDE = {"frequencies": 12, "sigma": 1.0, "beta": 1.0}
"""The paper's fixed DeepCollide configuration (|L| = 12, σ = 1, β = 1)."""


def deepcollide_model(recipe: str) -> dict[str, Any]:
    """The paper's DeepCollide configuration trained on `recipe` ("paper": the authors' L1
    and SGD; "default": ours): one spec, so headline.py and beyond.py train the same model."""
    return {"kind": "deepcollide", "params": {**PAPER_DEEPCOLLIDE, "recipe": recipe}}


def request_for(seed: int, model: dict[str, Any], train: int, test: int) -> TrainingRequest:
    return TrainingRequest.model_validate(
        {
            "scene": {"generate": {"robots": 3, "obstacles": 25, "seed": seed}},
            "dataset": {"train": train, "test": test, "seed": seed},
            "model": model,
        }
    )


def labelled_data(request: TrainingRequest) -> dict[str, Dataset]:
    """Every split of a request's data, labelled once (by the labeler its kind needs) and
    cached under the sizes, the scene and the labeler."""
    dataset = request.dataset
    labeler = world_factory(request).__name__
    stem = (
        f"seed{dataset.seed}-{dataset.train}-{dataset.test}-{dataset.calibration}-{labeler}-"
        f"{dataset.sampling}-{request.scene.model_dump_json()}"
    )
    key = hashlib.sha256(stem.encode()).hexdigest()[:12]
    splits = [s for s in ("train", "test", "calibration") if getattr(dataset, s)]
    paths = {s: OUT / "data" / f"seed{dataset.seed}-{key}-{s}.npz" for s in splits}
    if all(p.exists() for p in paths.values()):
        return {split: Dataset.load_npz(p) for split, p in paths.items()}
    paths["train"].parent.mkdir(parents=True, exist_ok=True)
    labelled = label_request(request, resolve_scene(request.scene))
    for split, path in paths.items():
        labelled[split].save_npz(path)
    return labelled


def mean_std(values: list[float], scale: float = 1.0, digits: int = 1) -> str:
    """`mean ± std` over seeds (just the value for one seed)."""
    scaled = [v * scale for v in values]
    if len(scaled) == 1:
        return f"{scaled[0]:.{digits}f}"
    return f"{statistics.mean(scaled):.{digits}f} ± {statistics.stdev(scaled):.{digits}f}"


def parse_args(description: str, models: list[str], argv: list[str] | None) -> argparse.Namespace:
    """The options both scripts take; `--quick` is a 3k/1k single-seed smoke run."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--train", type=int, default=30_000)
    parser.add_argument("--test", type=int, default=5_000)
    parser.add_argument("--models", nargs="+", default=models, choices=models)
    parser.add_argument("--quick", action="store_true", help="3k/1k samples, seed 0 only")
    args = parser.parse_args(argv)
    if args.quick:
        args.seeds, args.train, args.test = [0], 3_000, 1_000
    return args


def evaluate_models(
    args: argparse.Namespace, models: dict[str, dict[str, Any]]
) -> dict[str, list[dict[str, Any]]]:
    """Per model name, the manifest `evaluation` of each seed: every seed is labelled once,
    then each model is trained, evaluated and published (benchmarks/out/registry, so a re-run
    reuses finished models). Timings are then measured again, all models and PyBullet back to
    back in one phase after training (`retime`): a re-run on an idle machine gives clean
    speed figures without retraining."""
    registry = Registry(OUT / "registry")
    results: dict[str, list[dict[str, Any]]] = {name: [] for name in args.models}
    for seed in args.seeds:
        began = time.perf_counter()
        labelled = labelled_data(request_for(seed, models[args.models[0]], args.train, args.test))
        print(
            f"seed {seed}: {args.train} + {args.test} labels in {time.perf_counter() - began:.0f}"
            f" s, test collision rate {labelled['test'].collision_rate:.3f}",
            flush=True,
        )
        for name in args.models:
            request = request_for(seed, models[name], args.train, args.test)
            model_id = run_training(request, registry, labelled=labelled)
            evaluation = registry.get_manifest(model_id).evaluation.model_dump()
            results[name].append(evaluation)
            print(
                f"  {name}: accuracy {evaluation['accuracy']:.4f}, "
                f"train {evaluation['train_seconds']:.0f} s, model {model_id}",
                flush=True,
            )
    retime(args, models, results, registry)
    return results


def retime(
    args: argparse.Namespace,
    models: dict[str, dict[str, Any]],
    results: dict[str, list[dict[str, Any]]],
    registry: Registry,
) -> None:
    """Measure every model (served and float32 eager, batch 5 000, FK included) and PyBullet
    on each seed's test configurations now, replacing the figures recorded at training."""
    for index, seed in enumerate(args.seeds):
        first = request_for(seed, models[args.models[0]], args.train, args.test)
        test = labelled_data(first)["test"]
        with CollisionWorld(resolve_scene(first.scene)) as world:
            pybullet = world.seconds_per_configuration(test.q[:PYBULLET_TIMING_ROWS])
        for name in args.models:
            model_id = request_for(seed, models[name], args.train, args.test).model_id
            tensors, manifest = registry.load_model(model_id)
            model = import_model(tensors, manifest.architecture)
            evaluation = results[name][index]
            served = serving_module(model, evaluation["serving_dtype"]["dtype"])
            timings = {
                "cpu": time_inference(served, test.q),
                "cpu_eager_float32": time_inference(model, test.q),
            }
            evaluation["inference_timing"] = {k: asdict(v) for k, v in timings.items()}
            evaluation["inference_seconds_per_config"]["cpu"] = timings["cpu"].seconds_per_config
            evaluation["pybullet_seconds_per_config"] = pybullet


def report(name: str, args: argparse.Namespace, text: str, results: Any) -> None:
    """Print the table with its setting and machine; keep it as .md and the data as .json."""
    machine = (
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"{torch.get_num_threads()} torch threads, torch {torch.__version__}"
    )
    print(f"\nseeds {args.seeds}, {args.train} train / {args.test} test, {machine}\n\n{text}")
    OUT.mkdir(exist_ok=True)
    (OUT / f"{name}.md").write_text(text + "\n")
    payload = {"args": vars(args), "machine": machine, "results": results}
    (OUT / f"{name}.json").write_text(json.dumps(payload, indent=2))
