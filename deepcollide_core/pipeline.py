"""The one function a job runs: scene → labelled data → model → evaluation → registry.

The worker, the in-process job backend and the CLI all call `run_training`; the worker's
fan-out labels `labeling.plan_chunks` on many machines (`labeling.label_chunk`) and hands the
merged rows back through `labelled=`. A request naming an uploaded dataset (`dataset.from`)
trains on the user's labels instead (`uploads.splits`): no PyBullet labelling or timing.
Every step is seeded, so a request always yields the same model and its content-hash id
(`TrainingRequest.model_id`) makes publishing idempotent.
"""

from __future__ import annotations

import dataclasses
import math
import platform
from dataclasses import dataclass
from typing import Any

import numpy as np
import pybullet
import torch

import deepcollide_core
from deepcollide_core.budget import train_with_budget
from deepcollide_core.calibration import (
    CERTIFIED_DTYPE,
    CONFIDENCE,
    EDGE_RAD,
    EDGE_RESOLUTION,
    OVERALL_POSITIVES,
    bound_confidence,
    calibrate,
)
from deepcollide_core.clearance import world_factory
from deepcollide_core.dataset import Dataset
from deepcollide_core.decision import collides
from deepcollide_core.evaluation import confusion, model_probabilities, time_inference
from deepcollide_core.fastpath import choose_dtype, serving_module
from deepcollide_core.kinematics import SceneKinematics
from deepcollide_core.labeling import Labeler, Rows, TermTopUp, label_options, term_top_up
from deepcollide_core.manifest import (
    MANIFEST_SCHEMA_VERSION,
    Evaluation,
    JointLimits,
    Manifest,
    Sizes,
)
from deepcollide_core.models import CollisionModel, export_model
from deepcollide_core.models.links import (
    SETTLING_VERSION,
    clearance_of_probability,
    with_term_margins,
)
from deepcollide_core.predictor import resolve_device
from deepcollide_core.progress import STAGE_SPANS, ProgressCallback, Stage
from deepcollide_core.registry import Registry
from deepcollide_core.sampling import Split
from deepcollide_core.scene import Scene
from deepcollide_core.segments import intervals
from deepcollide_core.simulation import CollisionWorld
from deepcollide_core.spec import TrainingRequest, resolve_scene
from deepcollide_core.termmargins import (
    FittedMargins,
    calibration_parts,
    fit_term_margins,
    proven_colliding_rows,
)
from deepcollide_core.training import fit_model
from deepcollide_core.training.context import FitContext
from deepcollide_core.uploads import splits

CLEARANCE_LOGIT_KINDS = frozenset({"deepcollide-links", "spheres"})
"""Kinds whose logit is −clearance / LOGIT_METRES (models/links.py)."""

__all__ = [
    "CLEARANCE_LOGIT_KINDS",
    "CalibrationParts",
    "PYBULLET_TIMING_ROWS",
    "Scored",
    "evaluate",
    "label_request",
    "planner_points",
    "run_training",
]

Scored = tuple[np.ndarray, np.ndarray, np.ndarray]
"""(probabilities (n,), labels (n,), per-term labels (n, T)) of one split."""

PYBULLET_TIMING_ROWS = 2000
"""Test configurations re-labelled to time PyBullet when the labels came from chunk jobs."""


def _report(progress: ProgressCallback | None, stage: Stage, fraction: float) -> None:
    if progress is not None:
        lo, hi = STAGE_SPANS.get(stage, (fraction, fraction))
        progress(stage, lo + (hi - lo) * min(max(fraction, 0.0), 1.0))


def label_request(
    request: TrainingRequest, scene: Scene, progress: ProgressCallback | None = None
) -> dict[str, Dataset]:
    """Every non-empty split, labelled here (big batches by a pool of one process per CPU)."""
    dataset = request.dataset
    sizes: dict[Split, int] = {
        "train": dataset.train,
        "test": dataset.test,
        "calibration": dataset.calibration,
    }
    total = sum(sizes.values())
    done = 0

    def labelled_rows(rows: int) -> None:
        nonlocal done
        done += rows
        _report(progress, "labeling", done / total)

    with Labeler(scene, label_options(request), open_world=world_factory(request)) as labeler:
        return {
            split: labeler.rows(Rows.of(dataset, split, 0, size), labelled_rows)
            for split, size in sizes.items()
            if size
        }


def _versions() -> dict[str, str]:
    return {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "pybullet": str(pybullet.getAPIVersion()),
        "deepcollide": deepcollide_core.__version__,
    }


def _finite_or_none(value: float) -> float | None:
    """JSON has no NaN: a rate with an empty denominator (no collisions in the test set) is null."""
    return value if math.isfinite(value) else None


@dataclass(frozen=True)
class CalibrationParts:
    """The calibration stream as certification uses it (`termmargins.calibration_parts`): the
    term margins fitted on `fit` and its own top-up rows, the operating points certified on
    `certify` and its own, the verify band (default answers, which no margin changes) on the
    whole `split`; `distribution` says what the rows were drawn from. The levels' thresholds
    are also bounded on `planner` (calibration.planner_bounds)."""

    split: Dataset
    certify: Dataset
    certify_top_up: TermTopUp | None
    fit: Dataset | None
    fit_top_up: TermTopUp | None
    distribution: str
    planner: Dataset | None = None
    """Points along planner edges from the split's free rows (`planner_points`)."""


def _scored(module: torch.nn.Module, data: Dataset | None) -> Scored | None:
    """(probabilities, labels, per-term labels) of a split, or None for an empty one."""
    if data is None or not len(data):
        return None
    return model_probabilities(module, data.q, device="cpu"), data.y, data.terms


def _certification(parts: CalibrationParts | None, terms: int) -> dict[str, Any]:
    """The manifest's account of what the operating points are certified on."""

    def rows(data: Dataset | None, top_up: TermTopUp | None) -> dict[str, int] | None:
        if data is None:
            return None
        drawn, labelled = (top_up.drawn, top_up.labelled) if top_up else (0, 0)
        return {"rows": len(data), "top_up_rows": drawn, "top_up_labels": labelled}

    return {
        "distribution": parts.distribution if parts else None,
        "pass": "served (fastpath.serving_module, with the term margins), on the CPU",
        "settling": SETTLING_VERSION,
        "dtype": CERTIFIED_DTYPE,
        "confidence": CONFIDENCE,
        "bound_confidence": bound_confidence(terms),
        "bounds": terms + 1,
        "certify": rows(parts.certify, parts.certify_top_up) if parts else None,
        "fit": rows(parts.fit, parts.fit_top_up) if parts else None,
        "planner_edges": None
        if parts is None or parts.planner is None
        else {
            "distribution": f"one point an edge, uniform over its checked points: edges from "
            f"the split's free rows toward targets {EDGE_RAD} rad away (largest joint move, "
            f"clipped to the limits), checked every {EDGE_RESOLUTION} rad",
            "rows": len(parts.planner),
            "labelled": len(parts.planner),
        },
    }


def evaluate(
    model: CollisionModel,
    test: Dataset | None,
    validation: Dataset,
    pybullet_seconds: float | None,
    train_seconds: float,
    calibration: CalibrationParts | None = None,
    fitted: FittedMargins | None = None,
) -> dict[str, Any]:
    """The `evaluation` block of `GET /models/{id}/metrics` (README, HTTP contract), plus operating
    points and timings.

    Thresholds are certified on the certify part of `calibration` and its top-up rows
    (calibration.py; without one nothing is certified and each point says how many labels
    would certify it), the rows the model does not prove colliding, the verify band on the
    whole split; `fitted`: the term margins, fitted on the other part; `test` and
    `validation` are only scored. Every figure is scored by the pass that serves, in
    `CERTIFIED_DTYPE`: the operating points as the safety levels answer (with the term
    margins), the rest as the model answers by default.
    """
    plain = serving_module(model, CERTIFIED_DTYPE)
    at_safety = plain
    if with_term_margins(model) is not model:
        at_safety = serving_module(model, CERTIFIED_DTYPE, margins=True)
    val_probabilities = model_probabilities(plain, validation.q, device="cpu")
    val_matrix = confusion(validation.y, collides(val_probabilities))
    names = validation.term_names
    evaluation: dict[str, Any] = {
        "validation_accuracy": _finite_or_none(val_matrix.accuracy),
        "validation_size": len(validation),
        "train_seconds": train_seconds,
        "pybullet_seconds_per_config": pybullet_seconds,
        "calibration_size": len(calibration.split) if calibration else 0,
        "certification": _certification(calibration, len(names)),
    }
    certify = calibration.certify if calibration else None
    scored_certify = _scored(at_safety, certify) or (
        np.zeros(0, dtype=np.float32),
        np.zeros(0, dtype=np.uint8),
        np.zeros((0, len(names)), dtype=np.uint8),
    )
    top_up = calibration.certify_top_up if calibration else None
    extra = None
    if top_up is not None:
        extra = (
            model_probabilities(at_safety, top_up.rows.q, device="cpu"),
            top_up.joins,
            top_up.overall,
        )
    if calibration is not None and (top_up or calibration.fit_top_up):
        top_ups = (top_up, calibration.fit_top_up)
        evaluation["term_top_up_rows"] = sum(t.drawn for t in top_ups if t is not None)
        evaluation["term_top_up_labels"] = sum(t.labelled for t in top_ups if t is not None)
    proven = (
        proven_colliding_rows(model, certify.q) if certify else np.zeros(0, dtype=bool),
        proven_colliding_rows(model, test.q) if test else None,
    )
    differs = at_safety is not plain
    band, band_test = None, None
    if calibration is not None and (differs or calibration.certify is not calibration.split):
        band = model_probabilities(plain, calibration.split.q, device="cpu"), calibration.split.y
    scored_test = _scored(plain, test)
    test_at_safety = _scored(at_safety, test) if differs else scored_test
    if differs and scored_test is not None:
        band_test = scored_test[0]
    val_at_safety = model_probabilities(at_safety, validation.q) if differs else val_probabilities
    planner = None
    if calibration is not None and calibration.planner is not None:
        points = calibration.planner
        planner = (
            model_probabilities(at_safety, points.q, device="cpu"),
            points.y,
            points.terms,
            proven_colliding_rows(model, points.q),
        )
    evaluation.update(
        calibrate(
            scored_certify,
            names,
            test_at_safety,
            extra,
            proven,
            band=band,
            band_test=band_test,
            validation=(val_at_safety, validation.y),
            fit=fitted.positives if fitted else None,
            planner=planner,
            share=len(calibration.certify) / len(calibration.split) if calibration else 1.0,
        )
    )
    if model.kind in CLEARANCE_LOGIT_KINDS:  # their thresholds are clearance margins: say which
        for point in evaluation["operating_points"]:
            if point["threshold"] is not None:
                point["clearance_margin_m"] = clearance_of_probability(point["threshold"])
    if test is None or scored_test is None:
        return evaluation
    probabilities = scored_test[0]
    matrix = confusion(test.y, collides(probabilities))
    serving = choose_dtype(model, test.q, test.y)
    served = serving_module(model, serving["dtype"])
    timings: dict[str, Any] = {
        "cpu": time_inference(served, test.q, device="cpu"),
        "cpu_eager_float32": time_inference(model, test.q, device="cpu"),
    }
    if torch.cuda.is_available():
        timings["cuda"] = time_inference(served, test.q, device="cuda")
    rate = test.collision_rate
    evaluation.update(
        {
            "accuracy": _finite_or_none(matrix.accuracy),
            "tpr": _finite_or_none(matrix.tpr),
            "tnr": _finite_or_none(matrix.tnr),
            "balanced_accuracy": _finite_or_none(matrix.balanced_accuracy),
            "confusion": matrix.to_dict(),
            "test_collision_rate": rate,
            "majority_accuracy": max(rate, 1 - rate),
            "test_size": len(test),
            "inference_seconds_per_config": {
                "cpu": timings["cpu"].seconds_per_config,
                "cuda": timings["cuda"].seconds_per_config if "cuda" in timings else None,
            },
            "inference_timing": {k: dataclasses.asdict(v) for k, v in timings.items()},
            "serving_dtype": serving,
        }
    )
    return evaluation


def run_training(
    request: TrainingRequest,
    registry: Registry,
    *,
    job_id: str | None = None,
    progress: ProgressCallback | None = None,
    labelled: dict[str, Dataset] | None = None,
    device: str = "cpu",
) -> str:
    """Train (on `device`: cpu, cuda or auto) and publish the model of `request`; return its
    id (at once if already published). The manifest records the device it trained on."""
    model_id = request.model_id
    device = resolve_device(device)
    scene = resolve_scene(request.scene)
    scene_id = registry.put_scene(scene)
    if registry.has_model(model_id):
        _report(progress, "done", 1.0)
        return model_id
    kinematics = SceneKinematics.from_scene(scene)
    source = request.dataset.source
    if source is not None:
        labelled = splits(registry.get_dataset(source), request)
    budget_record: dict[str, Any] = {}
    pybullet_seconds: float | None = None  # uploaded labels: no obstacles, no world to time
    if request.dataset.budget is not None:
        budgeted = train_with_budget(
            request,
            scene,
            kinematics,
            _budget_progress(progress),
            labelled=labelled,
            cache_dir=registry.geometry_dir,
            device=device,
        )
        train, validation, test, fit = (
            budgeted.train,
            budgeted.validation,
            budgeted.test,
            budgeted.fit,
        )
        pybullet_seconds = _time_pybullet(request, scene, test)
        calibration = (labelled or {}).get("calibration") or _label_calibration(request, scene)
        budget_record = {
            "budget_rounds": budgeted.rounds,
            "budget_stop": budgeted.stop_reason,
            "budget_chosen_round": budgeted.chosen_round,
        }
    else:
        if labelled is None:
            labelled = label_request(request, scene, progress)
        if source is None:
            pybullet_seconds = _time_pybullet(request, scene, labelled.get("test"))
        train, validation = labelled["train"].split(request.dataset.validation_fraction)
        _report(progress, "training", 0.0)
        fit = fit_model(
            request.model,
            kinematics,
            train,
            validation,
            progress=lambda fraction: _report(progress, "training", fraction),
            device=device,
            context=FitContext(scene, registry.geometry_dir),
        )
        test = labelled.get("test")
        calibration = labelled.get("calibration")
    _report(progress, "evaluating", 0.0)
    parts = None
    if calibration is not None and len(calibration):
        parts = _calibration_parts(request, scene, fit.model, calibration)
    fitted = fit_term_margins(fit.model, parts.fit, parts.fit_top_up) if parts else None
    evaluation = evaluate(
        fit.model, test, validation, pybullet_seconds, fit.train_seconds, parts, fitted
    )
    evaluation["train_size"] = len(train)
    if fitted is not None:
        evaluation["term_margins_m"] = fitted.margins
    _report(progress, "publishing", 0.97)
    tensors, architecture = export_model(fit.model)
    manifest = Manifest(
        schema_version=MANIFEST_SCHEMA_VERSION,
        model_id=model_id,
        kind=request.model.kind,
        params=request.model.params.model_dump(),
        scene_id=scene_id,
        request=request,
        job_id=job_id,
        dof=kinematics.dof,
        joint_limits=JointLimits(lower=kinematics.lower.tolist(), upper=kinematics.upper.tolist()),
        term_names=train.term_names,
        architecture=architecture,
        sizes=Sizes(train=len(train), validation=len(validation), test=len(test or [])),
        training={
            "epochs_run": fit.epochs_run,
            "history": fit.history,
            "device": device,
            **budget_record,
        },
        evaluation=Evaluation.model_validate(evaluation),
        versions=_versions(),
    )
    registry.publish_model(model_id, tensors, manifest)
    _report(progress, "done", 1.0)
    return model_id


def _calibration_parts(
    request: TrainingRequest, scene: Scene, model: CollisionModel, calibration: Dataset
) -> CalibrationParts:
    """The split cut into its fit and certify parts (`termmargins.calibration_parts`), each
    topped up from its own chunks of the calibration stream (`labeling.term_top_up` parts)."""
    fit, certify = calibration_parts(model, calibration)
    parts = [certify] if fit is None else [fit, certify]
    top_ups = [
        _top_up(request, scene, model, rows, (index, len(parts)))
        for index, rows in enumerate(parts)
    ]
    uploaded = request.dataset.source is not None
    return CalibrationParts(
        split=calibration,
        certify=certify,
        certify_top_up=top_ups[-1],
        fit=fit,
        fit_top_up=top_ups[0] if fit is not None else None,
        distribution="the uploaded dataset's own rows" if uploaded else "uniform",
        planner=None if uploaded else planner_points(request, scene, calibration),
    )


def planner_points(request: TrainingRequest, scene: Scene, calibration: Dataset) -> Dataset:
    """One labelled point along a planner edge from each free row of `calibration` (the split
    here; calibration.planner_bounds): toward a random target `EDGE_RAD` away (largest joint move,
    clipped to the limits), at a checked point drawn uniformly, endpoints included, at
    `EDGE_RESOLUTION`. Seeded by the request; one PyBullet label a free split row. The
    thresholds are chosen on the split's positives, the margins on the fit half's, so given
    the labels these points are independent of both."""
    start = calibration.q[calibration.y == 0].astype(np.float64)
    rng = np.random.default_rng([request.dataset.seed, len(calibration), 0xED6E])
    with Labeler(scene, label_options(request)) as labeler:  # contacts: what certifies
        direction = rng.normal(size=start.shape)
        direction *= EDGE_RAD / np.abs(direction).max(axis=1, keepdims=True)
        end = np.clip(start + direction, labeler.lower, labeler.upper)
        steps = intervals(np.stack([start, end], axis=1), EDGE_RESOLUTION)
        fraction = rng.integers(0, steps.astype(np.int64) + 1) / steps
        return labeler.configurations(start + fraction[:, None] * (end - start))


def _top_up(
    request: TrainingRequest,
    scene: Scene,
    model: CollisionModel,
    rows: Dataset,
    part: tuple[int, int],
) -> TermTopUp | None:
    """The top-up rows of one part of the calibration stream for its rare terms and its
    overall certification (`labeling.term_top_up`), counting, as calibration.py certifies,
    only the configurations the model does not prove colliding."""
    unproven = ~proven_colliding_rows(model, rows.q)
    return term_top_up(
        request,
        scene,
        rows.terms & unproven[:, None],
        lambda q: ~proven_colliding_rows(model, q),
        OVERALL_POSITIVES,
        part,
    )


def _budget_progress(progress: ProgressCallback | None) -> ProgressCallback | None:
    """A budgeted run alternates labeling and training: its share of the job (labeling and
    training spans together) is reported under the stage it is in."""
    if progress is None:
        return None
    end = STAGE_SPANS["training"][1]
    return lambda stage, fraction: progress(stage, end * fraction)


def _label_calibration(request: TrainingRequest, scene: Scene) -> Dataset | None:
    """The calibration split of a budgeted request (its rounds label only train and test)."""
    size = request.dataset.calibration
    if not size:
        return None
    options, factory = label_options(request), world_factory(request)
    with Labeler(scene, options, open_world=factory) as labeler:
        return labeler.rows(Rows.of(request.dataset, "calibration", 0, size))


def _time_pybullet(request: TrainingRequest, scene: Scene, test: Dataset | None) -> float:
    if test is None or not len(test):
        return 0.0
    rows = test.q[:PYBULLET_TIMING_ROWS]
    with CollisionWorld(scene, label_options(request)) as world:
        return world.seconds_per_configuration(rows)
