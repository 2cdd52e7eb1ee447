"""Fitting loops: the two DeepCollide recipes and the Fastron batch fit.

`recipe="paper"` mirrors method.md §D.2–D.3: summed L1 |w·f − y| on ±1 targets (w = β on
collisions), SGD lr 1e-3 momentum 0.9, cosine annealing to 1e-7 stepped per epoch, 50 epochs,
fixed contiguous batches visited in a shuffled order, output BatchNorm, raw features. One
deliberate deviation: the authors kept the checkpoint with the best *last validation
mini-batch* loss (a variable slip, §G.5); we compare the full validation loss.

`recipe="default"` is our clean recipe (§G.5–9): BCE-with-logits with pos_weight = β, AdamW
(weight decay 1e-4), one-cycle schedule stepped per batch, a fresh permutation every epoch,
raw features in metres unless `standardize` is set (standardised inputs multiply the Fourier
frequencies by 1/std; on seed 0's validation split they overfit sooner and scored lower), no
output BatchNorm, 30 epochs, checkpoint on the full validation loss and early stopping when it
has not improved for `EARLY_STOPPING_PATIENCE` epochs.

Both are seeded from `params.seed` (torch's global RNG is forked, so callers' streams are left
alone) and run on the given device with torch's current thread count. The features do not
learn, so they are computed once up front and the head is trained on them.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import numpy as np
import torch
from torch import nn

from deepcollide_core.errors import InvalidInput
from deepcollide_core.kinematics import SceneKinematics
from deepcollide_core.models import CollisionModel, FitResult
from deepcollide_core.models.deepcollide import DeepCollideConfig, DeepCollideNet
from deepcollide_core.models.fastron import FastronKernel, fit_fastron
from deepcollide_core.models.features import FeatureMap
from deepcollide_core.spec import DeepCollideParams, FastronParams, Recipe

Progress = Callable[[float], None]

PAPER_EPOCHS = 50
PAPER_MOMENTUM = 0.9
PAPER_ETA_MIN = 1e-7  # cosine annealing floor
DEFAULT_EPOCHS = 30
DEFAULT_WEIGHT_DECAY = 1e-4
EARLY_STOPPING_PATIENCE = 8  # epochs without a better validation loss (default recipe)
LEARNING_RATE = 1e-3  # both recipes, unless params.learning_rate says otherwise
EVAL_BATCH = 8192  # validation forward chunk; BN is in eval mode, so it only bounds memory


@dataclass(frozen=True)
class ResolvedRecipe:
    """A recipe with every `None` parameter replaced by the recipe's value."""

    name: Recipe
    epochs: int
    learning_rate: float
    batch_size: int
    output_bn: bool
    standardize: bool
    early_stopping: bool


def resolve_recipe(params: DeepCollideParams) -> ResolvedRecipe:
    paper = params.recipe == "paper"
    return ResolvedRecipe(
        name=params.recipe,
        epochs=params.epochs or (PAPER_EPOCHS if paper else DEFAULT_EPOCHS),
        learning_rate=params.learning_rate or LEARNING_RATE,
        batch_size=params.batch_size,
        output_bn=paper if params.output_bn is None else params.output_bn,
        standardize=bool(params.standardize),
        early_stopping=not paper,
    )


def paper_l1_loss(f: torch.Tensor, y: torch.Tensor, beta: float) -> torch.Tensor:
    """Σ |w·f − t| with t = ±1 (+1 = collision) and w = β on collisions (method.md §D.2)."""
    target = 2.0 * y - 1.0
    weight = torch.where(y > 0.5, beta, 1.0).to(f.dtype)
    return (weight * f - target).abs().sum()


def paper_validation_loss(f: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """The authors' checkpoint criterion: the *unweighted* L1, Σ |f − t|."""
    return (f - (2.0 * y - 1.0)).abs().sum()


def check_data(kinematics: SceneKinematics, q: np.ndarray, y: np.ndarray, what: str) -> None:
    if q.ndim != 2 or q.shape[1] != kinematics.dof or y.shape != (q.shape[0],):
        raise InvalidInput(
            f"{what}: expected q (n, {kinematics.dof}) and y (n,), got {q.shape} and {y.shape}"
        )


def _batches(
    n: int, batch_size: int, contiguous: bool, rng: np.random.Generator
) -> Iterator[slice | torch.Tensor]:
    """Index sets of one epoch; one-sample batches are skipped (BatchNorm cannot train on them)."""
    if contiguous:  # the paper: fixed chunks, only their order is shuffled
        for start in rng.permutation(np.arange(0, n, batch_size)):
            if min(n, start + batch_size) - start > 1:
                yield slice(int(start), int(start) + batch_size)
        return
    perm = torch.from_numpy(rng.permutation(n))
    for start in range(0, n, batch_size):
        if min(n, start + batch_size) - start > 1:
            yield perm[start : start + batch_size]


def _steps_per_epoch(n: int, batch_size: int) -> int:
    return n // batch_size + int(n % batch_size > 1)


def _build_deepcollide(
    params: DeepCollideParams, recipe: ResolvedRecipe, kinematics: SceneKinematics, q: torch.Tensor
) -> CollisionModel:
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
    return CollisionModel(
        "deepcollide", features, DeepCollideNet(config), params.model_dump(mode="json")
    )


def train_deepcollide(
    params: DeepCollideParams,
    kinematics: SceneKinematics,
    q_train: np.ndarray,
    y_train: np.ndarray,
    q_val: np.ndarray,
    y_val: np.ndarray,
    *,
    progress: Progress | None = None,
    device: str = "cpu",
) -> FitResult:
    """Train a DeepCollide network with the recipe `params.recipe` names.

    The validation set is the caller's; the pipeline passes the last `validation_fraction` of
    the training draw, which for the default 0.05 is the paper's "last 5 %".
    """
    start_time = time.perf_counter()
    check_data(kinematics, q_train, y_train, "training set")
    check_data(kinematics, q_val, y_val, "validation set")
    if q_train.shape[0] < 2 or q_val.shape[0] == 0:
        raise InvalidInput("need at least 2 training and 1 validation configurations")
    recipe = resolve_recipe(params)
    paper = recipe.name == "paper"
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(params.seed)
        rng = np.random.default_rng(params.seed)
        model = _build_deepcollide(params, recipe, kinematics, torch.from_numpy(q_train))
        with torch.no_grad():  # the features do not learn: compute them once
            x_train = model.features(torch.from_numpy(q_train).float())
            x_val = model.features(torch.from_numpy(q_val).float())
        net = model.head.to(device)
        x_train, x_val = x_train.to(device), x_val.to(device)
        t_train = torch.from_numpy(y_train.astype(np.float32)).to(device)
        t_val = torch.from_numpy(y_val.astype(np.float32)).to(device)

        n = x_train.shape[0]
        optimizer: torch.optim.Optimizer
        scheduler: torch.optim.lr_scheduler.LRScheduler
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
                pos_weight=torch.tensor([params.beta], device=device), reduction="sum"
            )
            loss_fn = val_loss_fn = bce

        loop = EpochLoop(
            epochs=recipe.epochs,
            batch_size=recipe.batch_size,
            contiguous=paper,
            schedule_per_batch=not paper,
            patience=EARLY_STOPPING_PATIENCE if recipe.early_stopping else None,
        )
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
            progress=progress,
        )
    history: dict[str, Any] = {
        "recipe": asdict(recipe),
        "seed": params.seed,
        "device": device,
        "threads": torch.get_num_threads(),
        **log,
        "best_epoch": checkpoint.best_epoch,
        "stopped_early": epoch < recipe.epochs,
    }
    if progress is not None:
        progress(1.0)
    model = model.cpu().eval()
    return FitResult(model, time.perf_counter() - start_time, epoch, history)


def clean_optimizer(
    net: nn.Module, learning_rate: float, epochs: int, n: int, batch_size: int
) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LRScheduler]:
    """The clean recipe's AdamW and its one-cycle schedule, stepped once per batch."""
    optimizer = torch.optim.AdamW(
        net.parameters(), lr=learning_rate, weight_decay=DEFAULT_WEIGHT_DECAY
    )
    scheduler = torch.optim.lr_scheduler.OneCycleLR(
        optimizer, max_lr=learning_rate, total_steps=epochs * _steps_per_epoch(n, batch_size)
    )
    return optimizer, scheduler


class Checkpoint(Protocol):
    """What to keep of the weights: told every epoch's validation loss, restores the best."""

    @property
    def best_epoch(self) -> int:
        """The last epoch that improved anything (early stopping counts from it)."""
        ...

    def offer(self, net: nn.Module, epoch: int, val_loss: torch.Tensor) -> None: ...

    def restore(self, net: nn.Module) -> None: ...


class BestState:
    """One network: the whole state of the epoch with the lowest validation loss."""

    def __init__(self) -> None:
        self.best_loss = math.inf
        self.best_epoch = 0
        self.state: dict[str, torch.Tensor] = {}

    def offer(self, net: nn.Module, epoch: int, val_loss: torch.Tensor) -> None:
        if float(val_loss) < self.best_loss:
            self.best_loss, self.best_epoch = float(val_loss), epoch
            self.state = {k: v.detach().clone() for k, v in net.state_dict().items()}

    def restore(self, net: nn.Module) -> None:
        net.load_state_dict(self.state)


@dataclass(frozen=True)
class EpochLoop:
    """How `train_epochs` walks the data."""

    epochs: int
    batch_size: int
    contiguous: bool  # the paper's fixed batches (only their order is shuffled)
    schedule_per_batch: bool  # step the scheduler after every batch, else after every epoch
    patience: int | None  # early stopping after this many epochs without improvement


LossFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
TrainingData = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]


def train_epochs(
    net: nn.Module,
    data: TrainingData,
    *,
    loop: EpochLoop,
    loss_fn: LossFn,
    val_loss_fn: LossFn,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    rng: np.random.Generator,
    checkpoint: Checkpoint,
    progress: Progress | None = None,
) -> tuple[int, dict[str, list[Any]]]:
    """The epoch loop every network shares: train, validate on the full set, checkpoint, stop.

    `data` is (x_train, t_train, x_val, t_val), rows = samples. `loss_fn` gives a batch's
    summed loss; `val_loss_fn` the summed validation loss per output — a scalar for one
    network, (G,) for G stacked ones — and `checkpoint` decides what to keep from it. Returns
    (epochs run, per-epoch history); the checkpoint's weights are restored into `net`.
    """
    x_train, t_train, x_val, t_val = data
    history: dict[str, list[Any]] = {
        "train_loss": [],
        "val_loss": [],
        "val_accuracy": [],
        "learning_rate": [],
    }
    n = x_train.shape[0]
    epoch = 0
    for epoch in range(1, loop.epochs + 1):
        history["learning_rate"].append(optimizer.param_groups[0]["lr"])
        net.train()
        total, seen = 0.0, 0
        for idx in _batches(n, loop.batch_size, loop.contiguous, rng):
            xb, yb = x_train[idx], t_train[idx]
            loss = loss_fn(net(xb), yb)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            if loop.schedule_per_batch:
                scheduler.step()
            total += float(loss.detach())
            seen += yb.shape[0]
        if not loop.schedule_per_batch:
            scheduler.step()
        val_loss, val_acc = _validate(net, x_val, t_val, val_loss_fn)
        history["train_loss"].append(total / seen)
        history["val_loss"].append(val_loss.tolist())
        history["val_accuracy"].append(val_acc.tolist())
        checkpoint.offer(net, epoch, val_loss)
        if progress is not None:
            progress(epoch / loop.epochs)
        if loop.patience is not None and epoch - checkpoint.best_epoch >= loop.patience:
            break
    checkpoint.restore(net)
    return epoch, history


@torch.no_grad()
def _validate(
    net: nn.Module, x: torch.Tensor, y: torch.Tensor, loss_fn: LossFn
) -> tuple[torch.Tensor, torch.Tensor]:
    """(mean loss per sample, accuracy) per output over the whole validation set, BN in eval."""
    net.eval()
    f = torch.cat([net(x[i : i + EVAL_BATCH]) for i in range(0, x.shape[0], EVAL_BATCH)])
    accuracy = ((f > 0).float() == y).float().mean(dim=0)
    return loss_fn(f, y).double() / y.shape[0], accuracy


def train_fastron(
    params: FastronParams,
    kinematics: SceneKinematics,
    q_train: np.ndarray,
    y_train: np.ndarray,
    q_val: np.ndarray,
    y_val: np.ndarray,
    *,
    progress: Progress | None = None,
) -> FitResult:
    """Fastron FK on raw COM features (float64, CPU). A one-shot batch fit: `epochs_run` is 1.

    Like the authors' baseline it trains on the training set only; the validation set is
    scored for the history, not used for selection.
    """
    start_time = time.perf_counter()
    check_data(kinematics, q_train, y_train, "training set")
    check_data(kinematics, q_val, y_val, "validation set")
    features = FeatureMap(kinematics, "fk")
    with torch.no_grad():
        x = features(torch.from_numpy(q_train).to(torch.float64)).numpy()
    fit = fit_fastron(
        x,
        y_train,
        gamma=params.gamma,
        beta=params.beta,
        max_updates=params.max_updates,
        max_support=params.max_support,
        progress=progress,
    )
    head = FastronKernel.from_fit(fit, params.gamma)
    model = CollisionModel("fastron", features, head, params.model_dump(mode="json")).eval()
    train_accuracy = float(np.mean((fit.train_decision > 0) == (y_train > 0)))
    history: dict[str, Any] = {
        "status": fit.status,
        "updates": fit.updates,
        "removals": fit.removals,
        "support_points": int(fit.alpha.shape[0]),
        "columns_computed": fit.columns_computed,
        "train_accuracy": train_accuracy,
    }
    if q_val.shape[0]:
        with torch.no_grad():
            f_val = model(torch.from_numpy(q_val).float()).numpy()
        history["val_accuracy"] = float(np.mean((f_val > 0) == (y_val > 0)))
    return FitResult(model, time.perf_counter() - start_time, 1, history)
