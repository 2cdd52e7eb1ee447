"""Training under a data budget: label in growing rounds, retrain, stop when the budget is met.

A label costs PyBullet ~0.2–0.5 ms at 21 DoF, so a caller may rather ask for "as good as
90 %" or "whatever 10 minutes buy" than for a sample count (`DatasetSpec.budget`). Round 0
labels `train` rows; each later round grows the training set by `growth`× and retrains from
scratch. All rounds are scored on one fixed validation split, the last `validation_fraction`
of round 0, so their accuracies are comparable; the stopping rules read only it, and the
round that scores best on it is kept. The test split, labelled before the clock starts, is
scored per round for reporting only.

Seeded rows of the train split (`labeling.Rows`, continuing where the last round stopped) are
the same rows an unbudgeted request labels. With `active`, part of each later round goes
where the current model is unsure instead (`active_configurations`). Labels come from a
`labeling.Labeler`, whose process pool labels the big batches in parallel.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from deepcollide_core.clearance import world_factory
from deepcollide_core.dataset import Dataset
from deepcollide_core.decision import DEFAULT_THRESHOLD, collides
from deepcollide_core.errors import InvalidInput
from deepcollide_core.evaluation import model_probabilities
from deepcollide_core.kinematics import SceneKinematics
from deepcollide_core.labeling import Labeler, Rows, label_options
from deepcollide_core.models import CollisionModel, FitResult
from deepcollide_core.progress import ProgressCallback, Stage
from deepcollide_core.sampling import uniform
from deepcollide_core.scene import Scene
from deepcollide_core.spec import BudgetSpec, TrainingRequest
from deepcollide_core.training import fit_model
from deepcollide_core.training.context import FitContext

__all__ = [
    "ACTIVE_STREAM",
    "CANDIDATES_PER_ROW",
    "BudgetResult",
    "StopReason",
    "active_configurations",
    "train_with_budget",
]

CANDIDATES_PER_ROW = 8
"""Uniform candidates scored per uncertain configuration kept by an active round."""
ACTIVE_STREAM = 2
"""Seed-sequence code of the active candidates, apart from sampling.SPLIT_CODES (0, 1, 3)."""

StopReason = Literal["target_accuracy", "max_train", "plateau", "seconds"]


def _accuracy(model: CollisionModel, data: Dataset) -> float:
    predicted = collides(model_probabilities(model, data.q, device="cpu"))
    return float(np.mean(predicted == data.y.astype(bool)))


def active_configurations(
    model: CollisionModel,
    train: Dataset,
    n: int,
    lower: np.ndarray,
    upper: np.ndarray,
    rng: np.random.Generator,
    perturbation: float,
) -> np.ndarray:
    """`n` unlabelled configurations (n, dof) where `model` is unsure.

    Half (rounded up) are the uniform candidates, `CANDIDATES_PER_ROW` per row kept, with the
    smallest |p − 0.5|; the rest are Gaussian perturbations (std `perturbation` radians,
    clipped to the limits) of training rows the model gets wrong — around the uncertain
    candidates when it gets none wrong. Mistakes come from the training rows, not the
    validation rows, so the stopping signal stays an unbiased uniform sample.
    """
    n_uncertain = (n + 1) // 2
    candidates = uniform(rng, lower, upper, CANDIDATES_PER_ROW * n_uncertain)
    margin = np.abs(model_probabilities(model, candidates, device="cpu") - DEFAULT_THRESHOLD)
    uncertain = candidates[np.argsort(margin, kind="stable")[:n_uncertain]]
    predicted = collides(model_probabilities(model, train.q, device="cpu"))
    wrong = train.q[predicted != train.y.astype(bool)]
    anchors = wrong if len(wrong) else uncertain
    picked = anchors[rng.integers(0, len(anchors), size=n - n_uncertain)]
    perturbed = np.clip(picked + rng.normal(0.0, perturbation, picked.shape), lower, upper)
    return np.concatenate([uncertain, perturbed])


@dataclass
class BudgetResult:
    """What a budgeted run kept: the best round's data and model, and every round's record."""

    train: Dataset
    validation: Dataset
    test: Dataset | None
    fit: FitResult
    rounds: list[dict[str, Any]]
    """Per round: round, labels (train + validation rows labelled so far), active (rows
    chosen by the model so far), train, seconds (this round), wall_s (since the start),
    epochs_run, validation_accuracy and, with a test split, test_accuracy."""
    stop_reason: StopReason
    chosen_round: int


def _stop_reason(
    budget: BudgetSpec, rounds: list[dict[str, Any]], next_labels: int, elapsed: float
) -> StopReason | None:
    """Why no further round runs, or None: checked after each round's fit."""
    last = rounds[-1]
    accuracy = last["validation_accuracy"]
    if budget.target_accuracy is not None and accuracy >= budget.target_accuracy:
        return "target_accuracy"
    if last["labels"] >= budget.max_train:
        return "max_train"
    if budget.plateau is not None and len(rounds) > 1:
        before = max(r["validation_accuracy"] for r in rounds[:-1])
        if accuracy - before < budget.plateau:
            return "plateau"
    if budget.seconds is not None:
        predicted = last["seconds"] * next_labels / last["labels"]
        if elapsed + predicted > budget.seconds:
            return "seconds"
    return None


def _next_labels(budget: BudgetSpec, labels: int) -> int:
    return min(budget.max_train, max(labels + 1, math.ceil(labels * budget.growth)))


class _Rounds:
    """A budgeted run in progress: the data labelled so far, each round's record, the best fit.

    Building one trains round 0 on `first`; `next_round` grows the data and trains again.
    """

    def __init__(
        self,
        request: TrainingRequest,
        kinematics: SceneKinematics,
        labeler: Labeler,
        first: Dataset,
        test: Dataset | None,
        report: Callable[[Stage, int], None],
        started: float,
        context: FitContext,
        device: str = "cpu",
    ) -> None:
        self.request, self.kinematics, self.labeler = request, kinematics, labeler
        self.context, self.device = context, device
        self.test, self.report = test, report
        self.dataset = request.dataset
        self.train, self.validation = first.split(self.dataset.validation_fraction)
        self.labels = self.seeded_stop = self.dataset.train
        self.active = 0
        self.started = started  # before round 0 was labelled: its labels count
        self.records: list[dict[str, Any]] = []
        self.fit = self._train(self.started)
        self.best = (0, self.fit)

    def elapsed(self) -> float:
        return time.perf_counter() - self.started

    def _train(self, began: float) -> FitResult:
        """Train on everything labelled so far and record the round."""
        self.report("training", self.labels)
        fit = fit_model(
            self.request.model,
            self.kinematics,
            self.train,
            self.validation,
            device=self.device,
            context=self.context,
        )
        record: dict[str, Any] = {
            "round": len(self.records),
            "labels": self.labels,
            "active": self.active,
            "train": len(self.train),
            "seconds": time.perf_counter() - began,
            "wall_s": self.elapsed(),
            "epochs_run": fit.epochs_run,
            "validation_accuracy": _accuracy(fit.model, self.validation),
        }
        if self.test is not None:
            record["test_accuracy"] = _accuracy(fit.model, self.test)
        self.records.append(record)
        return fit

    def next_round(self, budget: BudgetSpec) -> None:
        """Label up to `_next_labels` rows in all (seeded rows and, when active, chosen
        ones), retrain, and keep the fit if it is the best on validation so far."""
        began = time.perf_counter()
        self.report("labeling", self.labels)
        labels = _next_labels(budget, self.labels)
        new = labels - self.labels
        chosen = round(budget.active_fraction * new) if budget.active else 0
        parts = [self.train]
        if new > chosen:
            stop = self.seeded_stop + new - chosen
            parts.append(self.labeler.rows(Rows.of(self.dataset, "train", self.seeded_stop, stop)))
            self.seeded_stop = stop
        if chosen:
            seeds = np.random.SeedSequence([self.dataset.seed, ACTIVE_STREAM, len(self.records)])
            q = active_configurations(
                self.fit.model,
                self.train,
                chosen,
                self.labeler.lower,
                self.labeler.upper,
                np.random.default_rng(seeds),
                budget.perturbation,
            )
            parts.append(self.labeler.configurations(q))
        self.train = Dataset.concatenate(parts)
        self.labels, self.active = labels, self.active + chosen
        self.fit = self._train(began)
        best_accuracy = self.records[self.best[0]]["validation_accuracy"]
        if self.records[-1]["validation_accuracy"] >= best_accuracy:  # ties: more data wins
            self.best = (len(self.records) - 1, self.fit)


def train_with_budget(
    request: TrainingRequest,
    scene: Scene,
    kinematics: SceneKinematics,
    progress: ProgressCallback | None = None,
    *,
    labelled: dict[str, Dataset] | None = None,
    workers: int | None = None,
    cache_dir: Path | None = None,
    device: str = "cpu",
) -> BudgetResult:
    """Label and train in rounds until `request.dataset.budget` is met (module docstring).

    `progress` hears the stage ("labeling" or "training") and the fraction of the budgeted
    run done (the larger share of its label and time budgets spent).

    `labelled` may hold the test split and/or round 0 (rows [0, train) of the train split,
    e.g. from fan-out chunk jobs); what is missing is labelled here. Round 0 always runs;
    the clock starts after the test split is labelled. Every round trains on `device`.
    """
    dataset = request.dataset
    budget = dataset.budget
    if budget is None:
        raise InvalidInput("train_with_budget needs a request with dataset.budget")
    given = labelled or {}
    first = given.get("train")
    if first is not None and len(first) != dataset.train:
        raise InvalidInput(f"round 0 has {len(first)} rows, expected {dataset.train}")
    factory = world_factory(request)
    with Labeler(scene, label_options(request), workers, open_world=factory) as labeler:
        test = given.get("test")
        if test is None and dataset.test:
            test = labeler.rows(Rows.of(dataset, "test", 0, dataset.test))
        started = time.perf_counter()
        done = 0.0

        def report(stage: Stage, labels: int) -> None:
            nonlocal done  # the larger share of the label and time budgets, never decreasing
            spent = labels / budget.max_train
            if budget.seconds is not None:
                spent = max(spent, (time.perf_counter() - started) / budget.seconds)
            done = max(done, min(spent, 1.0))
            if progress is not None:
                progress(stage, done)

        report("labeling", 0)
        if first is None:
            first = labeler.rows(Rows.of(dataset, "train", 0, dataset.train))
        context = FitContext(scene, cache_dir)
        rounds = _Rounds(
            request, kinematics, labeler, first, test, report, started, context, device
        )
        while (
            reason := _stop_reason(
                budget, rounds.records, _next_labels(budget, rounds.labels), rounds.elapsed()
            )
        ) is None:
            rounds.next_round(budget)
    best, fit = rounds.best
    return BudgetResult(
        train=rounds.train.rows(slice(0, rounds.records[best]["train"])),
        validation=rounds.validation,
        test=test,
        fit=fit,
        rounds=rounds.records,
        stop_reason=reason,
        chosen_round=best,
    )
