"""Precision: the learned checker against the geometric one, on the paper's 21-DoF scenes.

Seeds 0–2 (the authors' environments: 3 Kuka arms, 25 obstacles), 5 000 uniform test
configurations, every threshold certified on the calibration split (20 000 fresh uniform
rows; a links model's term margins fitted on one half, its levels certified on the other),
never on the test split. Rows, mean ± std over the seeds:

- `deepcollide-links` at the paper's 30 000 uniform training labels;
- `deepcollide-links` on its default dataset (what `POST /scenes` trains without a `dataset`
  block: 200 000 uniform labels; its job's wall time is in docs/PERFORMANCE.md);
- `spheres`: the conservative sphere covering (10 spheres a link, fitted once per URDF), the
  strongest geometric alternative; at margin 0 it misses no collision.

Columns: accuracy / TPR / TNR at P = 0.5, TNR at the operating point certified for TPR 99.5 %
(the served safety level, certified on the configurations the model does not prove
colliding; with its TPR on the test split, on the test split's unproven positives and on
`TERM_TEST_ROWS` more fresh test-stream rows), TNR at the threshold certified for TPR 99.5 %
over all the calibration split's positives (`over_all_positives`), the
smallest per-term TPR there (each arm against the obstacles, each pair of arms) on the test
split and on those rows (the split holds too few positives of the rare arm-pair terms to tell
99 % from 94 %), µs per configuration at batch 5 000 (served path, FK included, re-measured
for all models back to back after training), train seconds with the label count, PyBullet µs
per configuration on the same test rows in the same run.

`--obstacles 10 25 60` adds the scaling study (seed 0): a 30k-label links model per obstacle
count, the spheres checker and PyBullet, µs per configuration at batch 5 000 and 20, plotted
to docs/figures/obstacle-scaling.png.

    python benchmarks/precision.py                       # ~15 min on 2 cores
    python benchmarks/precision.py --models "deepcollide-links, default dataset"  # one row
    python benchmarks/precision.py --obstacles 10 25 60  # + ~3 min (17.7 min in all, 67d8656)
    python benchmarks/precision.py --urdf franka_panda/panda.urdf   # three Pandas instead
    python benchmarks/precision.py --seeds 0 --arrangement cell     # 4 pieces of furniture
    python benchmarks/precision.py --seeds 0 --arrangement cell-points   # their 4 096 points
    python benchmarks/precision.py --reuse               # the models already trained: re-measure
    python benchmarks/precision.py --hidden 128 --models "deepcollide-links, 30k labels" \
        "deepcollide-links, 30k labels, hidden 128"     # narrower pair networks
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch
from paper_setting import OUT, mean_std, report
from report import machine

from deepcollide_core.calibration import operating_point as certify
from deepcollide_core.calibration import rates, term_scores
from deepcollide_core.dataset import Dataset
from deepcollide_core.decision import collides
from deepcollide_core.evaluation import time_inference
from deepcollide_core.fastpath import serving_module
from deepcollide_core.labeling import Labeler, Rows, label_options
from deepcollide_core.models import import_model
from deepcollide_core.models.links import with_term_margins
from deepcollide_core.pipeline import PYBULLET_TIMING_ROWS, label_request, run_training
from deepcollide_core.predictor import Predictor
from deepcollide_core.registry import Registry
from deepcollide_core.scene import CELL_ARRANGEMENTS, DEFAULT_URDF
from deepcollide_core.simulation import CollisionWorld
from deepcollide_core.spec import TrainingRequest
from deepcollide_core.termmargins import calibration_parts

FIGURES = Path(__file__).resolve().parents[1] / "docs" / "figures"
SAFETY = 0.995
CELL_FURNITURE = 4
SAFETY_PATH = "at a safety level"
TERM_TEST_ROWS = 100_000
"""Fresh uniform test-stream rows, after the test split's own, that every OR-term's TPR is also
measured on (the rare arm-pair terms have a few hundred positives there)."""


def requests(
    seed: int,
    obstacles: int = 25,
    hidden: tuple[int, ...] = (),
    urdf: str = DEFAULT_URDF,
    arrangement: str = "default",
) -> dict[str, TrainingRequest]:
    """The rows of the table for one scene; `hidden`: also the links rows with pair networks
    of these widths (the default is 256); `urdf`: the arms (the paper's Kuka by default);
    `arrangement`: the generator's (a work cell holds `CELL_FURNITURE` pieces)."""
    if arrangement in CELL_ARRANGEMENTS:
        obstacles = CELL_FURNITURE
    generate = {"robots": 3, "obstacles": obstacles, "seed": seed, "urdf": urdf}
    scene = {"generate": {**generate, "arrangement": arrangement}}
    paper = {"train": 30_000, "test": 5_000, "seed": seed}
    rows = {
        "deepcollide-links, 30k labels": TrainingRequest.model_validate(
            {"scene": scene, "dataset": paper, "model": {"kind": "deepcollide-links"}}
        ),
        "deepcollide-links, default dataset": TrainingRequest.model_validate({"scene": scene}),
        "spheres (margin 0)": TrainingRequest.model_validate(
            {"scene": scene, "dataset": {**paper, "train": 1_000}, "model": {"kind": "spheres"}}
        ),
    }
    for width in hidden:
        links = {"kind": "deepcollide-links", "params": {"hidden": width}}
        rows[f"deepcollide-links, 30k labels, hidden {width}"] = TrainingRequest.model_validate(
            {"scene": scene, "dataset": paper, "model": links}
        )
        rows[f"deepcollide-links, default dataset, hidden {width}"] = (
            TrainingRequest.model_validate({"scene": scene, "model": links})
        )
    return rows


def operating_point(evaluation: dict[str, Any]) -> dict[str, Any]:
    return next(p for p in evaluation["operating_points"] if p["target_tpr"] == SAFETY)


def term_test_positives(registry: Registry, model_id: str) -> Dataset:
    """The colliding rows among `TERM_TEST_ROWS` fresh test-stream rows of a model's scene
    (contact labels: the same for every model of one scene and seed)."""
    manifest = registry.get_manifest(model_id)
    dataset = manifest.request.dataset
    scene = registry.get_scene(manifest.scene_id)
    with Labeler(scene, label_options(manifest.request)) as labeler:
        rows = labeler.rows(Rows.of(dataset, "test", dataset.test, dataset.test + TERM_TEST_ROWS))
    return rows.rows(rows.y == 1)


def more_rows_tprs(
    registry: Registry, model_id: str, positives: Dataset
) -> tuple[float | None, dict[str, Any]]:
    """The TPR at the certified 99.5 % threshold on `positives`, overall and per OR-term
    (with the term's positives), as a safety request answers (term margins included)."""
    threshold = operating_point(registry.get_manifest(model_id).evaluation.model_dump())[
        "threshold"
    ]
    if threshold is None:
        return None, {}
    prob = Predictor.load(registry, model_id).predict_proba(positives.q, margined=True)
    caught = prob >= threshold
    terms = {
        name: {"positives": int(column.sum()), "tpr": float(caught[column == 1].mean())}
        for name, column in zip(positives.term_names, positives.terms.T, strict=True)
        if column.any()
    }
    return float(caught.mean()), terms


def over_all_positives(registry: Registry, model_id: str) -> dict[str, float | None]:
    """Test TPR and TNR at the threshold certified for TPR 99.5 % over every colliding row,
    proved or not (what the served safety level certified before it left proved collisions
    out, calibration.py), on the calibration split's certify part (the rows that fitted no
    term margin), scored by the served safety pass: the issue's operating point, which a
    client does not get by sending that threshold (a raw threshold answers without the
    margins). Rare terms are not topped up here."""
    manifest = registry.get_manifest(model_id)
    dataset = manifest.request.dataset
    with Labeler(registry.get_scene(manifest.scene_id), label_options(manifest.request)) as lab:
        split = lab.rows(Rows.of(dataset, "calibration", 0, dataset.calibration))
        test = lab.rows(Rows.of(dataset, "test", 0, dataset.test))
    predictor = Predictor.load(registry, model_id)
    _, calibration = calibration_parts(predictor.model, split)
    scores = predictor.predict_proba(calibration.q, margined=True)
    names = calibration.term_names
    point = certify(scores, calibration.y, calibration.terms, names, SAFETY)
    threshold = point["threshold"]
    if threshold is None:
        return {"tnr_over_all": None, "tpr_over_all": None, "min_term_tpr_over_all": None}
    test_scores = predictor.predict_proba(test.q, margined=True)
    at = rates(test_scores, test.y, threshold)
    per_term = term_scores(test_scores, test.terms)
    terms = [collides(own, threshold).mean() for own in per_term if len(own)]
    return {
        "tnr_over_all": at["tnr"],
        "tpr_over_all": at["tpr"],
        "min_term_tpr_over_all": float(min(terms)) if terms else None,
    }


def figures(
    evaluation: dict[str, Any], labels: int, more_tpr: float | None, more_terms: dict[str, Any]
) -> dict[str, float | None]:
    point = operating_point(evaluation)
    test = point.get("test") or {}
    terms = [t["tpr"] for t in (test.get("terms") or {}).values() if t["tpr"] is not None]
    return {
        "accuracy": evaluation["accuracy"],
        "tpr": evaluation["tpr"],
        "tnr": evaluation["tnr"],
        "tnr_at_safety": test.get("tnr"),
        "tpr_at_safety": test.get("tpr"),
        "unproven_tpr_at_safety": test.get("unproven_tpr"),
        "tpr_at_safety_more_rows": more_tpr,
        "min_term_tpr_at_safety": min(terms) if terms else None,
        "min_term_tpr_more_rows": min((t["tpr"] for t in more_terms.values()), default=None),
        "fewest_term_positives_more_rows": min(
            (t["positives"] for t in more_terms.values()), default=None
        ),
        "term_top_up_rows": evaluation.get("term_top_up_rows"),
        "term_top_up_labels": evaluation.get("term_top_up_labels"),
        "us_served": evaluation["inference_seconds_per_config"]["cpu"] * 1e6,
        "train_seconds": evaluation["train_seconds"],
        "labels": labels,
        "pybullet_us": evaluation["pybullet_seconds_per_config"] * 1e6,
    }


def seconds_per_config(module: torch.nn.Module, q: np.ndarray, batch: int) -> float:
    """Median over repeats of one call on `batch` rows, per configuration (after warm-up)."""
    return time_inference(module, q, batch_size=batch, warmup=3, repeats=7).seconds_per_config


def retime(
    registry: Registry, trained: dict[str, list[str]], batches: tuple[int, ...] = (5_000,)
) -> dict[str, list[dict[int, float]]]:
    """Every model's served µs/config per batch size, measured back to back now on its test
    rows, as it answers by default and at a safety level (key "<name> `SAFETY_PATH`": a links
    model less its term margins), and PyBullet's on the same rows (key "pybullet")."""
    timings: dict[str, list[dict[int, float]]] = {"pybullet": []}
    first = next(iter(trained.values()))
    for index, model_id in enumerate(first):
        manifest = registry.get_manifest(model_id)
        scene = registry.get_scene(manifest.scene_id)
        request = manifest.request
        test = label_request(
            request.model_copy(
                update={
                    "dataset": request.dataset.model_copy(update={"train": 10, "calibration": 0})
                }
            ),
            scene,
        )["test"]
        with CollisionWorld(scene) as world:
            timings["pybullet"].append(
                {
                    b: world.seconds_per_configuration(test.q[:PYBULLET_TIMING_ROWS]) * 1e6
                    for b in batches
                }
            )
        for name, ids in trained.items():
            tensors, stored = registry.load_model(ids[index])
            dtype = (
                stored.evaluation.serving_dtype.dtype
                if stored.evaluation.serving_dtype
                else "float32"
            )
            model = import_model(tensors, stored.architecture)
            plain = {
                b: seconds_per_config(serving_module(model, dtype), test.q, b) * 1e6
                for b in batches
            }
            at_safety = plain
            if with_term_margins(model) is not model:
                served = serving_module(model, dtype, margins=True)
                at_safety = {b: seconds_per_config(served, test.q, b) * 1e6 for b in batches}
            timings.setdefault(name, []).append(plain)
            timings.setdefault(f"{name} {SAFETY_PATH}", []).append(at_safety)
    return timings


def table(rows: dict[str, list[dict[str, float | None]]]) -> str:
    header = (
        "| model | labels | accuracy % | TPR % | TNR % "
        "| TNR % at certified TPR 99.5 % (test TPR / on unproven test positives "
        "/ on +100k test rows) "
        "| TNR % at TPR 99.5 % certified over all positives (test TPR, min per-term test TPR) "
        "| min per-term TPR % there (test split / +100k test rows, fewest positives) "
        "| µs/config, batch 5 000 (at a safety level) | train s | PyBullet µs/config |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|"
    )
    lines = [header]
    for name, seeds in rows.items():

        def col(key: str, scale: float = 100.0, digits: int = 2, seeds: list[Any] = seeds) -> str:
            values = [float(s[key]) for s in seeds if s[key] is not None]
            return mean_std(values, scale, digits) if values else "–"

        labels = statistics.mean(float(s["labels"] or 0) for s in seeds)
        lines.append(
            f"| {name} | {labels:,.0f} | {col('accuracy')} | {col('tpr', digits=1)} "
            f"| {col('tnr', digits=1)} | {col('tnr_at_safety', digits=1)} "
            f"({col('tpr_at_safety', digits=2)} / {col('unproven_tpr_at_safety', digits=2)} "
            f"/ {col('tpr_at_safety_more_rows', digits=2)}) "
            f"| {col('tnr_over_all', digits=1)} ({col('tpr_over_all', digits=2)}, "
            f"{col('min_term_tpr_over_all', digits=1)}) "
            f"| {col('min_term_tpr_at_safety', digits=1)} "
            f"/ {col('min_term_tpr_more_rows', digits=1)} "
            f"({col('fewest_term_positives_more_rows', 1.0, 0)}) "
            f"| {col('us_served', 1.0, 1)} ({col('us_at_safety', 1.0, 1)}) "
            f"| {col('train_seconds', 1.0, 0)} "
            f"| {col('pybullet_us', 1.0, 0)} |"
        )
    return "\n".join(lines)


def scaling(registry: Registry, counts: list[int]) -> tuple[str, dict[str, Any]]:
    """Seed 0 at each obstacle count: links (30k), spheres, PyBullet, batch 5 000 and 20; the
    table and its data (for report.py)."""
    trained: dict[str, list[str]] = {"deepcollide-links": [], "spheres": []}
    accuracy: dict[str, list[float]] = {"deepcollide-links": [], "spheres": []}
    for count in counts:
        rows = requests(0, count)
        for name, key in (
            ("deepcollide-links", "deepcollide-links, 30k labels"),
            ("spheres", "spheres (margin 0)"),
        ):
            model_id = run_training(rows[key], registry)
            trained[name].append(model_id)
            accuracy[name].append(float(registry.get_manifest(model_id).evaluation.accuracy or 0.0))
            print(f"  {count} obstacles, {name}: accuracy {accuracy[name][-1]:.4f}", flush=True)
    timings = retime(registry, trained, batches=(5_000, 20))
    figure, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for axis, batch in zip(axes, (5_000, 20), strict=True):
        for name, series in timings.items():
            if not name.endswith(SAFETY_PATH):
                axis.plot(counts, [t[batch] for t in series], marker="o", label=name)
        axis.set_xlabel("obstacles (3 Kuka arms, seed 0)")
        axis.set_ylabel("µs per configuration")
        axis.set_title(f"batch {batch:,}")
        axis.set_yscale("log")
        axis.set_xticks(counts)
    axes[1].legend(loc="upper left", bbox_to_anchor=(1.02, 1.0))
    figure.tight_layout()
    FIGURES.mkdir(parents=True, exist_ok=True)
    figure.savefig(FIGURES / "obstacle-scaling.png", dpi=120)
    lines = [
        "| obstacles | links accuracy % | spheres accuracy % | links µs (5k / 20) "
        "| spheres µs (5k / 20) | PyBullet µs |",
        "|---|---|---|---|---|---|",
    ]
    for i, count in enumerate(counts):
        links, spheres, bullet = (
            timings[k][i] for k in ("deepcollide-links", "spheres", "pybullet")
        )
        lines.append(
            f"| {count} | {accuracy['deepcollide-links'][i] * 100:.2f} "
            f"| {accuracy['spheres'][i] * 100:.2f} "
            f"| {links[5_000]:.1f} / {links[20]:.1f} | {spheres[5_000]:.1f} / {spheres[20]:.1f} "
            f"| {bullet[5_000]:.0f} |"
        )
    data: dict[str, Any] = {"obstacles": counts, "seed": 0, "labels": 30_000, "accuracy": accuracy}
    data["us_per_config"] = {k: v for k, v in timings.items() if not k.endswith(SAFETY_PATH)}
    return "\n".join(lines), data


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--obstacles", type=int, nargs="*", default=[])
    parser.add_argument(
        "--models", nargs="+", default=list(requests(0)), help="the rows to run (default: all)"
    )
    parser.add_argument(
        "--hidden",
        type=int,
        nargs="*",
        default=[],
        help="also offer links rows with pair networks this wide (name them in --models)",
    )
    parser.add_argument(
        "--urdf",
        default=DEFAULT_URDF,
        help="the arms of the generated scenes (pybullet_data path); another robot's table "
        "goes to precision-<its folder>.md/.json",
    )
    parser.add_argument(
        "--reuse",
        action="store_true",
        help="take a model of exactly the same request from the registry instead of training "
        "it again (to re-measure an earlier run's models on an idle machine)",
    )
    parser.add_argument(
        "--arrangement",
        default="default",
        choices=["default", *CELL_ARRANGEMENTS],
        help="the generator's arrangement: a work cell's table goes to precision-<it>.md/.json",
    )
    args = parser.parse_args(argv)
    registry = Registry(OUT / "registry")
    listed = registry.list_models() if args.reuse else []
    earlier = {m.request.model_dump_json(): m.model_id for m in listed}
    trained: dict[str, list[str]] = {}
    for seed in args.seeds:
        offered = requests(
            seed, hidden=tuple(args.hidden), urdf=args.urdf, arrangement=args.arrangement
        )
        for name, request in offered.items():
            if name not in args.models:
                continue
            began = time.perf_counter()
            model_id = earlier.get(request.model_dump_json()) or run_training(request, registry)
            trained.setdefault(name, []).append(model_id)
            accuracy = registry.get_manifest(model_id).evaluation.accuracy or 0.0
            seconds = time.perf_counter() - began
            print(f"seed {seed}, {name}: accuracy {accuracy:.4f} ({seconds:.0f} s)", flush=True)
    timings = retime(registry, trained)
    rows: dict[str, list[dict[str, float | None]]] = {}
    first = next(iter(trained.values()))
    more_rows = [term_test_positives(registry, model_id) for model_id in first]
    for name, ids in trained.items():
        for index, model_id in enumerate(ids):
            manifest = registry.get_manifest(model_id)
            more_tpr, more_terms = more_rows_tprs(registry, model_id, more_rows[index])
            print(f"{name}, seed {args.seeds[index]}: TPR on more rows {more_tpr}, {more_terms}")
            row = figures(
                manifest.evaluation.model_dump(),
                manifest.sizes.train + manifest.sizes.validation,
                more_tpr,
                more_terms,
            )
            row.update(over_all_positives(registry, model_id))
            row["us_served"] = timings[name][index][5_000]
            row["us_at_safety"] = timings[f"{name} {SAFETY_PATH}"][index][5_000]
            row["pybullet_us"] = timings["pybullet"][index][5_000]
            rows.setdefault(name, []).append(row)
    text = table(rows)
    results: dict[str, Any] = {"rows": rows, "scaling": None, "machine": machine()}
    results["command"] = " ".join(["python benchmarks/precision.py", *(argv or sys.argv[1:])])
    if args.obstacles:
        scaled, results["scaling"] = scaling(registry, args.obstacles)
        text += "\n\n" + scaled
    args.train, args.test = "30 000 / default", 5_000
    robot = "" if args.urdf == DEFAULT_URDF else f"-{Path(args.urdf).parent.name}"
    cell = "" if args.arrangement == "default" else f"-{args.arrangement}"
    report(f"precision{robot}{cell}", args, text, results)  # precision.json: what report.py renders
    return 0


if __name__ == "__main__":
    sys.exit(main())
