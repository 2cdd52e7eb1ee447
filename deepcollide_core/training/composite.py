"""The composite model's trainer: plan every term's mode, then train its stacked networks.

Rare terms are handled honestly instead of fitting noise:
- "never": the two arms provably cannot touch — their bases are further apart than the sum of
  their reaches (`arm_reach`) — and the training data agree; p = 0, no weights.
- "prior": fewer than `MIN_TERM_POSITIVES` positive training labels; p is the positive rate
  with a Laplace correction, (k + 1) / (n + 2), and the config records k and n.
- "net": a DeepCollide network trained with the clean recipe (`recipes`); the networks of one
  `TermGroup` are trained together, each term keeping the epoch of its own best validation
  loss (`StackedBest`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from deepcollide_core.dataset import Dataset
from deepcollide_core.errors import InvalidInput
from deepcollide_core.kinematics import RobotChain, SceneKinematics
from deepcollide_core.models import CollisionModel, FitResult
from deepcollide_core.models.composite import (
    CompositeConfig,
    CompositeHead,
    TermGroup,
    TermSpec,
    links_per_arm,
    term_arms,
)
from deepcollide_core.models.features import FeatureMap
from deepcollide_core.spec import CompositeParams
from deepcollide_core.training.context import FitJob
from deepcollide_core.training.loop import EpochLoop, Progress, train_epochs
from deepcollide_core.training.prepare import check_splits, features_of, seeded, targets
from deepcollide_core.training.recipes import clean_optimizer, epoch_loop

__all__ = [
    "MIN_TERM_POSITIVES",
    "REACH_MARGIN",
    "StackedBest",
    "arm_reach",
    "arms_can_meet",
    "laplace_prior",
    "plan_terms",
    "train_composite",
]

MIN_TERM_POSITIVES = 20
"""A term with fewer positive training labels gets a constant prior instead of a network."""

REACH_MARGIN = 0.3
"""Metres added to an arm's chain length for the geometry around its link frames. The Kuka
iiwa's links are ≤ 0.1 m in radius and its flange ends ~0.05 m past the last frame, so 0.3 m
is conservative (tests/core/training/test_composite.py checks it against PyBullet's link AABBs)."""


def arm_reach(chain: RobotChain) -> float:
    """An upper bound on how far any point of the arm gets from its base, in metres.

    Along the chain every link frame is its parent's plus the joint origin offset (rotations
    keep lengths), so the longest path of offset lengths bounds every frame origin; prismatic
    joints add their largest travel. Link COMs are not enough (a link's geometry extends
    past them), so `REACH_MARGIN` covers the geometry around each frame.
    """
    lengths: list[float] = []
    for joint in chain.joints:
        step = math.hypot(*joint.origin_xyz)
        if joint.type == "prismatic":
            step += max(abs(joint.lower), abs(joint.upper))
        lengths.append(step + (lengths[joint.parent] if joint.parent >= 0 else 0.0))
    return max(lengths, default=0.0) + REACH_MARGIN


def arms_can_meet(kinematics: SceneKinematics, i: int, j: int) -> bool:
    """False only when arms i and j provably cannot touch, whatever their joints."""
    a, b = kinematics.chains[i], kinematics.chains[j]
    gap = math.dist(a.base_position, b.base_position)
    return gap <= arm_reach(a) + arm_reach(b)


def laplace_prior(positives: int, samples: int) -> float:
    """The positive rate with one pseudo-count per class: never exactly 0 or 1."""
    return (positives + 1) / (samples + 2)


def plan_terms(
    kinematics: SceneKinematics, term_names: Sequence[str], terms: np.ndarray
) -> list[TermSpec]:
    """Decide each term's mode from the geometry and the training labels (n, T)."""
    specs = []
    samples = int(terms.shape[0])
    for t, name in enumerate(term_names):
        arms = term_arms(name)
        if max(arms) >= kinematics.num_robots:
            raise InvalidInput(f"term {name!r} names an arm the scene does not have")
        positives = int(terms[:, t].sum())
        # A contact PyBullet saw overrules the reach bound: a contradicted proof is no proof.
        if len(arms) == 2 and positives == 0 and not arms_can_meet(kinematics, *arms):
            specs.append(TermSpec(name, "never", positives, samples))
        elif positives < MIN_TERM_POSITIVES:
            specs.append(
                TermSpec(name, "prior", positives, samples, laplace_prior(positives, samples))
            )
        else:
            specs.append(TermSpec(name, "net", positives, samples))
    return specs


class StackedBest:
    """Checkpoint of stacked networks: each term keeps the epoch of its own best val loss."""

    def __init__(self, groups: int) -> None:
        self.best_loss = torch.full((groups,), math.inf, dtype=torch.float64)
        self.best_epochs = [0] * groups
        self.state: dict[str, torch.Tensor] = {}

    @property
    def best_epoch(self) -> int:
        return max(self.best_epochs)

    def offer(self, net: nn.Module, epoch: int, val_loss: torch.Tensor) -> None:
        val_loss = val_loss.detach().cpu()
        better = val_loss < self.best_loss
        if not bool(better.any()):
            return
        self.best_loss = torch.where(better, val_loss, self.best_loss)
        for g in better.nonzero().flatten().tolist():
            self.best_epochs[g] = epoch
        for name, value in net.state_dict().items():
            if name not in self.state:
                self.state[name] = value.detach().clone()
            else:
                mask = better.to(value.device)
                self.state[name][mask] = value.detach()[mask]

    def restore(self, net: nn.Module) -> None:
        net.load_state_dict(self.state)


def _check_terms(data: Dataset, term_names: Sequence[str], what: str) -> np.ndarray:
    """The per-term labels (n, T) of `data`, after checking they are the training set's terms
    and that their OR is the label."""
    if not data.term_names:
        raise InvalidInput(f"a composite model needs the per-term labels of the {what}")
    if data.term_names != list(term_names):
        raise InvalidInput(f"{what}: terms {data.term_names}, expected {list(term_names)}")
    union = data.terms.max(axis=1)
    if not np.array_equal(union.astype(bool), data.y.astype(bool)):
        raise InvalidInput(f"{what}: the labels are not the OR of the term labels")
    return data.terms


def _rates(logits: torch.Tensor, y: torch.Tensor) -> tuple[list[float], list[float | None]]:
    """Per-column accuracy and TPR (None without positives) of logits (n, G) against y."""
    predicted = logits > 0
    truth = y > 0.5
    accuracy = (predicted == truth).float().mean(dim=0).tolist()
    positives = truth.sum(dim=0)
    caught = (predicted & truth).sum(dim=0)
    tpr = [float(c) / int(p) if int(p) else None for c, p in zip(caught, positives, strict=True)]
    return accuracy, tpr


def _train_group(
    group: TermGroup,
    data: tuple[torch.Tensor, np.ndarray, torch.Tensor, np.ndarray],
    params: CompositeParams,
    loop: EpochLoop,
    rng: np.random.Generator,
    progress: Progress,
    device: str,
) -> tuple[int, dict[str, list[Any]], list[dict[str, Any]]]:
    """Train one group's stacked networks: COM features and its term labels (n, G) in.

    Returns (epochs run, per-epoch history, each term's best epoch and validation metrics);
    the group ends on the CPU in eval mode with each term's best weights.
    """
    x_train, terms_train, x_val, terms_val = data
    with torch.no_grad():
        g_train, g_val = group.inputs(x_train), group.inputs(x_val)
        if group.standardize:
            group.fit_standardization(g_train)
    group.to(device)
    t_train, t_val = targets(terms_train, device), targets(terms_val, device)
    pos_weight = torch.tensor(params.beta, device=device)

    def loss_fn(f: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return F.binary_cross_entropy_with_logits(f, y, pos_weight=pos_weight, reduction="sum")

    def val_loss_fn(f: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        bce = F.binary_cross_entropy_with_logits(f, y, pos_weight=pos_weight, reduction="none")
        return bce.sum(dim=0)  # one loss per term: each keeps its own checkpoint

    optimizer, scheduler = clean_optimizer(
        group, params.learning_rate, params.epochs, g_train.shape[0], params.batch_size
    )
    checkpoint = StackedBest(group.size)
    epochs, log = train_epochs(
        group,
        (g_train.to(device), t_train, g_val.to(device), t_val),
        loop=loop,
        loss_fn=loss_fn,
        val_loss_fn=val_loss_fn,
        optimizer=optimizer,
        scheduler=scheduler,
        rng=rng,
        checkpoint=checkpoint,
        progress=progress,
    )
    group.cpu().eval()
    with torch.no_grad():
        accuracy, tpr = _rates(group(g_val), t_val.cpu())
    rates = [
        {
            "best_epoch": checkpoint.best_epochs[g],
            "val_loss": float(checkpoint.best_loss[g]),
            "val_accuracy": accuracy[g],
            "val_tpr": tpr[g],
        }
        for g in range(group.size)
    ]
    return epochs, log, rates


def train_composite(params: CompositeParams, job: FitJob) -> FitResult:
    """Plan every term's mode from the per-term labels, then train each group of networks."""
    train, validation = job.train, job.validation
    start_time = time.perf_counter()
    check_splits(job.kinematics, train, validation)
    term_names = train.term_names
    terms_train = _check_terms(train, term_names, "training set")
    terms_val = _check_terms(validation, term_names, "validation set")
    config = CompositeConfig(
        arm_links=links_per_arm(job.kinematics),
        terms=plan_terms(job.kinematics, term_names, terms_train),
        frequencies=params.frequencies,
        sigma=params.sigma,
        hidden=params.hidden,
        standardize=params.standardize,
        pair_features=params.pair_features,
    )
    loop = epoch_loop("default", params.epochs, params.batch_size)  # the clean recipe
    history: dict[str, Any] = {
        "seed": params.seed,
        "device": job.device,
        "threads": torch.get_num_threads(),
        "min_term_positives": MIN_TERM_POSITIVES,
        "reach_margin": REACH_MARGIN,
        "terms": {t.name: {"mode": t.mode, "positives": t.positives} for t in config.terms},
        "groups": [],
    }
    epochs_run = 0
    with seeded(params.seed) as rng:
        features = FeatureMap(job.kinematics, "fk")
        head = CompositeHead(config)
        x_train, x_val = features_of(features, train), features_of(features, validation)
        groups = head.term_groups
        for k, (group, members) in enumerate(zip(groups, head.group_terms, strict=True)):

            def report(fraction: float, k: int = k) -> None:
                if job.progress is not None:
                    job.progress((k + fraction) / len(groups))

            epochs, log, rates = _train_group(
                group,
                (x_train, terms_train[:, members], x_val, terms_val[:, members]),
                params,
                loop,
                rng,
                report,
                job.device,
            )
            for t, term_rates in zip(members, rates, strict=True):
                history["terms"][config.terms[t].name].update(term_rates)
            history["groups"].append(
                {"terms": [config.terms[t].name for t in members], "epochs_run": epochs, **log}
            )
            epochs_run = max(epochs_run, epochs)
    model = CollisionModel(
        "deepcollide-composite", features, head, params.model_dump(mode="json")
    ).eval()
    with torch.no_grad():
        f_val = model(torch.from_numpy(validation.q).float())
    history["val_accuracy"] = float(((f_val > 0).numpy() == (validation.y > 0)).mean())
    if job.progress is not None:
        job.progress(1.0)
    return FitResult(model, time.perf_counter() - start_time, epochs_run, history)
