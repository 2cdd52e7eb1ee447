"""Fitting `deepcollide-links`: one training run per pair network, on labelled pair distances.

The labels are the candidate pairs' signed distances (`Dataset.clearances`, from
`clearance.label_clearances`), so every configuration gives several samples — a few boxes,
spheres and link pairs near each arm. Each network learns two outputs from them: the pair's
collision logit (BCE) and its clearance (smooth L1 on the distance clipped to
[`MIN_CLEARANCE`, `MAX_DISTANCE`], in units of `CLEARANCE_UNIT`, weighted by
`clearance_weight`). The clearance decides (models/links.py); the logit is an auxiliary task
that sharpens the boundary. Networks are trained with the clean recipe (AdamW, one-cycle,
reshuffled batches, checkpoint on the validation loss, early stopping), in bfloat16 autocast
where the CPU has native bfloat16 (AMX) or on a GPU.

Choices measured on the paper's seed-0 scene at 30k configurations (validation pairs,
docs/RESULTS.md): deciding by the regressed clearance rather than by the logit, and the
configuration's clearance as the minimum over its pairs rather than a noisy-OR, each cut the
errors; canonical box frames halved the box network's validation loss; wider networks (512)
and more Fourier octaves did not help.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from deepcollide_core.clearance import MAX_DISTANCE
from deepcollide_core.dataset import Clearances, Dataset
from deepcollide_core.errors import InvalidInput
from deepcollide_core.linkpairs import PairLayout
from deepcollide_core.models import CollisionModel, FitResult
from deepcollide_core.models.features import FeatureMap
from deepcollide_core.models.links import (
    CLEARANCE_UNIT,
    NET_NAMES,
    LinksConfig,
    LinksHead,
    NetName,
    PairInputs,
)
from deepcollide_core.scene import Scene
from deepcollide_core.spec import LinksParams
from deepcollide_core.spheres import FIT_PRESETS, SphereModel, scene_fits
from deepcollide_core.training.context import FitJob
from deepcollide_core.training.loop import (
    BestState,
    EpochLoop,
    EpochRows,
    Progress,
    train_epochs,
)
from deepcollide_core.training.prepare import check_splits, seeded
from deepcollide_core.training.recipes import EARLY_STOPPING_PATIENCE, clean_optimizer

__all__ = [
    "FOCUS_DISTANCE",
    "focus",
    "AUTO_EPOCHS",
    "AUTO_EPOCH_PAIRS",
    "MIN_AUTO_EPOCHS",
    "MIN_CLEARANCE",
    "auto_epochs",
    "autocast_dtype",
    "train_links",
]

MIN_CLEARANCE = -0.05
"""Penetrations deeper than 5 cm are all "deep": the target is clipped there."""
FOCUS_DISTANCE = 0.02
"""Pairs closer to contact than this (either side, metres) are visited every epoch."""
AUTO_EPOCHS = 20
AUTO_EPOCH_PAIRS = 300_000
MIN_AUTO_EPOCHS = 8


def auto_epochs(pairs: int) -> int:
    """Epochs when `LinksParams.epochs` is None: `AUTO_EPOCHS` up to `AUTO_EPOCH_PAIRS`
    training pairs, then fewer (never below `MIN_AUTO_EPOCHS`) — more data needs fewer passes,
    but the optimiser steps, not the passes, set how sharp the boundary gets."""
    if pairs <= AUTO_EPOCH_PAIRS:
        return AUTO_EPOCHS
    return max(MIN_AUTO_EPOCHS, round(AUTO_EPOCHS * AUTO_EPOCH_PAIRS / pairs))


def autocast_dtype(device: str) -> torch.dtype | None:
    """bfloat16 where it is native (a GPU, or a CPU with AMX/AVX-512 BF16), else None (fp32)."""
    if device.startswith("cuda"):
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else None
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="ignore") as handle:
            flags = handle.read()
    except OSError:
        return None
    return torch.bfloat16 if ("amx_bf16" in flags or "avx512_bf16" in flags) else None


class _Packed(nn.Module):
    """A PairNet over one packed input tensor [geometry | extra] (what the epoch loop feeds)."""

    def __init__(self, net: nn.Module, geometry: int) -> None:
        super().__init__()
        self.net = net
        self.geometry = geometry

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x[:, : self.geometry], x[:, self.geometry :]).float()


def _targets(distance: np.ndarray, where: torch.Tensor, device: str) -> torch.Tensor:
    """(m, 3): collision 0/1, the clipped clearance in units, and a sample weight (1; the
    epoch subsample raises the weight of the pairs it thins out)."""
    d = torch.from_numpy(distance)[where.cpu()]
    clear = d.clamp(MIN_CLEARANCE, MAX_DISTANCE) / CLEARANCE_UNIT
    return torch.stack([(d < 0).float(), clear, torch.ones_like(d)], dim=1).to(device)


def focus(targets: torch.Tensor, far_fraction: float) -> EpochRows | None:
    """Epochs that visit every pair within `FOCUS_DISTANCE` of contact (where the errors are)
    and a fresh `far_fraction` of the others, weighted up by 1 / far_fraction so the loss
    keeps its balance; None (every pair, every epoch) at far_fraction 1. Sets the weights."""
    if far_fraction >= 1.0:
        return None
    clearance = targets[:, 1].cpu().numpy() * CLEARANCE_UNIT
    near = np.flatnonzero(np.abs(clearance) < FOCUS_DISTANCE)
    far = np.flatnonzero(np.abs(clearance) >= FOCUS_DISTANCE)
    targets[torch.from_numpy(far).to(targets.device), 2] = 1.0 / far_fraction
    count = round(far_fraction * len(far))

    def rows(rng: np.random.Generator) -> np.ndarray:
        return np.concatenate([near, rng.choice(far, size=count, replace=False)])

    return rows


def _split_inputs(
    head: LinksHead, features: FeatureMap, data: Dataset
) -> tuple[dict[NetName, tuple[PairInputs, torch.Tensor]], int]:
    """Per network: its inputs for every labelled pair of the split and their targets; and how
    many of the pairs the mid-phase settles (those never reach a network when serving, but
    training on them too teaches the networks the geometry around the boundary: trained on
    the ambiguous pairs alone, the seed-0 30k model lost 0.7 points)."""
    clearances = data.clearances
    assert clearances is not None
    with torch.no_grad():
        # FK in float64, then float32 inputs: mm-level boundaries need the precision.
        rot, pos = head.frames(features(torch.from_numpy(data.q)).float())
        row = torch.from_numpy(clearances.row)
        a = torch.from_numpy(clearances.a.astype(np.int64))
        b = torch.from_numpy(clearances.b.astype(np.int64))
        lb, ub = head.pair_bounds(rot, pos, row, a, b)
        built = head.inputs(rot, pos, row, a, b)
    settled = int(((lb > 0) | (ub < 0)).sum())
    return {
        name: (inputs, _targets(clearances.distance, where, "cpu"))
        for name, (where, inputs) in built.items()
    }, settled


def _check_clearances(data: Dataset, layout: PairLayout, what: str) -> Clearances:
    if data.clearances is None:
        raise InvalidInput(
            f"{what}: a deepcollide-links model needs pair clearances "
            "(label the data with clearance=True)"
        )
    clearances = data.clearances
    if clearances.rows != len(data):
        raise InvalidInput(f"{what}: clearances cover {clearances.rows} rows, not {len(data)}")
    if len(clearances) and (
        clearances.a.max() >= layout.num_links
        or clearances.b.max() >= layout.num_links
        or clearances.b.min() < -layout.num_obstacles
    ):
        raise InvalidInput(f"{what}: clearance pairs name links or obstacles the scene lacks")
    return clearances


def train_links(params: LinksParams, job: FitJob) -> FitResult:
    """Train the box, sphere and link–link networks of a scene on its labelled pairs."""
    train, validation = job.train, job.validation
    started = time.perf_counter()
    if job.context is None:
        raise InvalidInput("a deepcollide-links model needs the scene (its obstacles)")
    scene = job.context.scene
    check_splits(job.kinematics, train, validation)
    layout = PairLayout(scene, job.kinematics)
    _check_clearances(train, layout, "training set")
    _check_clearances(validation, layout, "validation set")
    features = FeatureMap(job.kinematics, "frames")
    fits = _coverings(params, scene, job.context.cache_dir)
    base = LinksConfig(
        scene=scene.model_dump(mode="json"),
        link_types=[shape.to_dict() for shape in layout.types],
        trained=dict.fromkeys(NET_NAMES, False),
        octaves=params.octaves,
        sphere_octaves=params.sphere_octaves,
        hidden=params.hidden,
        depth=params.depth,
        spheres={urdf: fit.to_dict() for urdf, fit in fits.items()},
    )
    history: dict[str, Any] = {"seed": params.seed, "device": job.device, "nets": {}}
    dtype = autocast_dtype(job.device) if params.bfloat16 else None
    history["autocast"] = None if dtype is None else str(dtype).removeprefix("torch.")
    with seeded(params.seed) as rng:
        head = LinksHead(base, job.kinematics)
        train_inputs, settled = _split_inputs(head, features, train)
        val_inputs, _ = _split_inputs(head, features, validation)
        history["midphase_settled_pairs"] = settled
        trained: dict[str, bool] = {}
        epochs_run = 0
        for k, name in enumerate(NET_NAMES):
            tr_in, tr_t = train_inputs[name]
            va_in, va_t = val_inputs[name]
            trained[name] = len(tr_in.row) >= 2 and len(va_in.row) >= 1
            record: dict[str, Any] = {"train_pairs": len(tr_in.row), "val_pairs": len(va_in.row)}
            if trained[name]:

                def report(fraction: float, k: int = k) -> None:
                    if job.progress is not None:
                        job.progress((k + fraction) / len(NET_NAMES))

                epochs, log = _fit_net(
                    head.nets[name],
                    tr_in,
                    tr_t,
                    va_in,
                    va_t,
                    params,
                    rng,
                    dtype,
                    job.device,
                    report,
                )
                epochs_run = max(epochs_run, epochs)
                record.update({"epochs_run": epochs, **log})
            history["nets"][name] = record
    config = LinksConfig(**{**base.to_dict(), "trained": trained})
    head.config = config  # the same networks; only which of them answer changes
    model = CollisionModel("deepcollide-links", features, head, params.model_dump(mode="json"))
    model = model.cpu().eval()
    if job.progress is not None:
        job.progress(1.0)
    return FitResult(model, time.perf_counter() - started, epochs_run, history)


def _coverings(params: LinksParams, scene: Scene, cache: Path | None) -> dict[str, SphereModel]:
    """The mid-phase's sphere coverings of every URDF of the scene (none for "none")."""
    if params.spheres == "none":
        return {}
    return scene_fits(scene, cache, FIT_PRESETS[params.spheres])


def _fit_net(
    net: nn.Module,
    train_in: PairInputs,
    train_t: torch.Tensor,
    val_in: PairInputs,
    val_t: torch.Tensor,
    params: LinksParams,
    rng: np.random.Generator,
    dtype: torch.dtype | None,
    device: str,
    progress: Progress,
) -> tuple[int, dict[str, list[Any]]]:
    """The epoch loop for one network; its best-validation weights end up in `net` (CPU)."""
    geometry = train_in.geometry.shape[1]
    packed = _Packed(net, geometry).to(device)
    x_train = torch.cat([train_in.geometry, train_in.extra], dim=1).to(device)
    x_val = torch.cat([val_in.geometry, val_in.extra], dim=1).to(device)
    weight, beta = params.clearance_weight, params.clearance_beta

    def loss_fn(out: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        bce = F.binary_cross_entropy_with_logits(out[:, 0], target[:, 0], reduction="none")
        smooth = F.smooth_l1_loss(out[:, 1], target[:, 1], beta=beta, reduction="none")
        return ((bce + weight * smooth) * target[:, 2]).sum()

    train_t = train_t.to(device)
    rows = focus(train_t, params.far_fraction)
    visited = x_train.shape[0] if rows is None else len(rows(np.random.default_rng(0)))
    epochs = params.epochs or auto_epochs(visited)
    optimizer, scheduler = clean_optimizer(
        packed, params.learning_rate, epochs, visited, params.batch_size
    )
    loop = EpochLoop(
        epochs=epochs,
        batch_size=params.batch_size,
        contiguous=False,
        schedule_per_batch=True,
        patience=EARLY_STOPPING_PATIENCE,
        autocast=dtype,
        rows=rows,
    )
    checkpoint = BestState()
    ran, log = train_epochs(
        packed,
        (x_train, train_t, x_val, val_t.to(device)),
        loop=loop,
        loss_fn=loss_fn,
        val_loss_fn=loss_fn,
        optimizer=optimizer,
        scheduler=scheduler,
        rng=rng,
        checkpoint=checkpoint,
        progress=progress,
    )
    packed.cpu()
    log["best_epoch"] = [checkpoint.best_epoch]
    return ran, log
