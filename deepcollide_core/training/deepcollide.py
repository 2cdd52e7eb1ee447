"""The trainer of the paper's network (`models.deepcollide`), with either recipe.

The validation set is the caller's; the pipeline passes the last `validation_fraction` of the
training draw, which for the default 0.05 is the paper's "last 5 %".
"""

from __future__ import annotations

import time
from dataclasses import asdict
from typing import Any

import torch
from torch import nn

from deepcollide_core.kinematics import SceneKinematics
from deepcollide_core.models import CollisionModel, FitResult
from deepcollide_core.models.deepcollide import DeepCollideConfig, DeepCollideNet
from deepcollide_core.models.features import FeatureMap
from deepcollide_core.spec import DeepCollideParams
from deepcollide_core.training.context import FitJob
from deepcollide_core.training.loop import BestState, LossFn, train_epochs
from deepcollide_core.training.prepare import check_splits, features_of, seeded, targets
from deepcollide_core.training.recipes import (
    PAPER_ETA_MIN,
    PAPER_MOMENTUM,
    ResolvedRecipe,
    clean_optimizer,
    epoch_loop,
    paper_l1_loss,
    paper_validation_loss,
    resolve_recipe,
)

__all__ = ["train_deepcollide"]


def _build(
    params: DeepCollideParams, recipe: ResolvedRecipe, kinematics: SceneKinematics, q: torch.Tensor
) -> tuple[CollisionModel, DeepCollideNet]:
    """The untrained model and its network (the part that learns)."""
    features = FeatureMap(kinematics, params.features, standardize=recipe.standardize)
    if recipe.standardize:
        features.fit_standardization(q)
    config = DeepCollideConfig(
        in_dim=features.out_dim,
        frequencies=params.frequencies,
        sigma=params.sigma,
        hidden=params.hidden,
        positional_encoding=params.positional_encoding,
        skip=params.skip,
        output_bn=recipe.output_bn,
    )
    net = DeepCollideNet(config)
    return CollisionModel("deepcollide", features, net, params.model_dump(mode="json")), net


def train_deepcollide(params: DeepCollideParams, job: FitJob) -> FitResult:
    """Train a DeepCollide network with the recipe `params.recipe` names (`recipes`)."""
    train, validation = job.train, job.validation
    start_time = time.perf_counter()
    check_splits(job.kinematics, train, validation)
    recipe = resolve_recipe(params)
    paper = recipe.name == "paper"
    with seeded(params.seed) as rng:
        model, net = _build(params, recipe, job.kinematics, torch.from_numpy(train.q))
        x_train, x_val = features_of(model.features, train), features_of(model.features, validation)
        net.to(job.device)
        x_train, x_val = x_train.to(job.device), x_val.to(job.device)
        t_train, t_val = targets(train.y, job.device), targets(validation.y, job.device)

        n = x_train.shape[0]
        optimizer: torch.optim.Optimizer
        scheduler: torch.optim.lr_scheduler.LRScheduler
        loss_fn: LossFn
        val_loss_fn: LossFn
        if paper:
            optimizer = torch.optim.SGD(
                net.parameters(), lr=recipe.learning_rate, momentum=PAPER_MOMENTUM
            )
            scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(
                optimizer, T_max=recipe.epochs, eta_min=PAPER_ETA_MIN
            )

            def loss_fn(f: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
                return paper_l1_loss(f, y, params.beta)

            val_loss_fn = paper_validation_loss
        else:
            optimizer, scheduler = clean_optimizer(
                net, recipe.learning_rate, recipe.epochs, n, recipe.batch_size
            )
            bce = nn.BCEWithLogitsLoss(
                pos_weight=torch.tensor([params.beta], device=job.device), reduction="sum"
            )
            loss_fn = val_loss_fn = bce

        loop = epoch_loop(recipe.name, recipe.epochs, recipe.batch_size)
        checkpoint = BestState()
        epoch, log = train_epochs(
            net,
            (x_train, t_train, x_val, t_val),
            loop=loop,
            loss_fn=loss_fn,
            val_loss_fn=val_loss_fn,
            optimizer=optimizer,
            scheduler=scheduler,
            rng=rng,
            checkpoint=checkpoint,
            progress=job.progress,
        )
    history: dict[str, Any] = {
        "recipe": asdict(recipe),
        "seed": params.seed,
        "device": job.device,
        "threads": torch.get_num_threads(),
        **log,
        "best_epoch": checkpoint.best_epoch,
        "stopped_early": epoch < recipe.epochs,
    }
    if job.progress is not None:
        job.progress(1.0)
    model = model.cpu().eval()
    return FitResult(model, time.perf_counter() - start_time, epoch, history)
