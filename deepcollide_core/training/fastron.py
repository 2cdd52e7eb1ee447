"""Fastron FK training (arXiv 1910.06451): the batch fit of the kernel perceptron and its trainer.

Training follows `ucsdarclab/fastron_python`'s `updateModel`: fix the worst-margin point
towards a conditional-bias target (β for collisions, −1 for free points), remove redundant
support points once the support cap is reached or everything is classified, and keep only
the points with non-zero weight (the kernel is `models.fastron`'s).

Unlike the original, which allocates the dense N×N Gram matrix up front (80 GB at N = 100k),
Gram columns are computed on demand in float64 and cached only for current support points,
within a byte budget; a removed support point's column is dropped at once.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch

from deepcollide_core.errors import InvalidInput
from deepcollide_core.models import CollisionModel, FitResult
from deepcollide_core.models.fastron import FastronKernel
from deepcollide_core.models.features import FeatureMap
from deepcollide_core.spec import FastronParams
from deepcollide_core.training.context import FitJob
from deepcollide_core.training.loop import Progress
from deepcollide_core.training.prepare import check_data

__all__ = [
    "DEFAULT_CACHE_BYTES",
    "PROGRESS_STEPS",
    "FastronFit",
    "FastronStatus",
    "GramColumns",
    "fit_fastron",
    "rq_kernel",
    "train_fastron",
]

FastronStatus = Literal["converged", "support_limit", "max_updates"]

DEFAULT_CACHE_BYTES = 512 * 2**20
"""Gram-column cache budget; beyond it the least recently used column is recomputed on demand."""
PROGRESS_STEPS = 100
"""How many progress reports one fit makes at most."""


def rq_kernel(
    a: np.ndarray, b: np.ndarray, gamma: float, a_sqnorm: np.ndarray | None = None
) -> np.ndarray:
    """k(a_i, b_j) for a (m, D) and b (n, D) → (m, n), float64.

    ‖a − b‖² is expanded as ‖a‖² + ‖b‖² − 2a·b so a column costs one matrix-vector product
    (about 7× faster than differencing at N = 10k, D = 63); `a_sqnorm` lets callers reuse ‖a‖².
    """
    a_sq = (a * a).sum(axis=1) if a_sqnorm is None else a_sqnorm
    d2 = np.maximum(a_sq[:, None] + (b * b).sum(axis=1)[None, :] - 2.0 * (a @ b.T), 0.0)
    return np.asarray((1.0 + 0.5 * gamma * d2) ** -2)


class GramColumns:
    """Columns G[:, i] of the training Gram matrix, computed when asked, cached while wanted."""

    def __init__(self, x: np.ndarray, gamma: float, cache_bytes: int = DEFAULT_CACHE_BYTES) -> None:
        self.x = x
        self.gamma = gamma
        self.sqnorm = (x * x).sum(axis=1)
        self.max_columns = max(1, cache_bytes // (8 * x.shape[0]))
        self.cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self.computed = 0  # columns computed in total (cache misses)

    def column(self, i: int) -> np.ndarray:
        """G[:, i] (N,), float64."""
        col = self.cache.get(i)
        if col is not None:
            self.cache.move_to_end(i)
            return col
        col = rq_kernel(self.x, self.x[i : i + 1], self.gamma, self.sqnorm)[:, 0]
        col[i] = 1.0  # exact, as the removal step's F_j − α_j assumes
        self.computed += 1
        self.cache[i] = col
        if len(self.cache) > self.max_columns:
            self.cache.popitem(last=False)
        return col

    def drop(self, i: int) -> None:
        self.cache.pop(i, None)


@dataclass
class FastronFit:
    """A trained Fastron: the sparse support set and what the loop did."""

    support: np.ndarray  # (S, D) float64 feature vectors
    alpha: np.ndarray  # (S,) float64 weights
    status: FastronStatus
    updates: int  # loop iterations run
    removals: int  # redundant support points removed
    columns_computed: int  # Gram columns evaluated (cache misses)
    max_cached_columns: int  # peak number of Gram columns held at once
    train_decision: np.ndarray  # (N,) final F = G·α on the training points


def fit_fastron(
    x: np.ndarray,
    y: np.ndarray,
    *,
    gamma: float,
    beta: float,
    max_updates: int,
    max_support: int,
    cache_bytes: int = DEFAULT_CACHE_BYTES,
    progress: Progress | None = None,
) -> FastronFit:
    """Batch Fastron fit (arXiv 1709.02316, as fastron_python's `updateModel`) on features x (N, D)
    and labels y (N,) in {0, 1}."""
    x = np.ascontiguousarray(x, dtype=np.float64)
    if x.ndim != 2 or y.shape != (x.shape[0],) or x.shape[0] == 0:
        raise InvalidInput(f"expected x (N, D) and y (N,), got {x.shape} and {y.shape}")
    n = x.shape[0]
    sign = np.where(np.asarray(y) > 0, 1.0, -1.0)
    alpha = np.zeros(n)
    decision = np.zeros(n)  # F = G·α
    is_support = np.zeros(n, dtype=bool)
    gram = GramColumns(x, gamma, cache_bytes)
    num_support = removals = peak_cached = 0
    status: FastronStatus = "max_updates"
    report_every = max(1, max_updates // PROGRESS_STEPS)
    updates = 0
    for updates in range(1, max_updates + 1):
        if progress is not None and updates % report_every == 0:
            progress(updates / max_updates)
        worst = int(np.argmin(sign * decision))
        if sign[worst] * decision[worst] <= 0 and (is_support[worst] or num_support < max_support):
            delta = (beta if sign[worst] > 0 else -1.0) - decision[worst]
            if not is_support[worst]:
                is_support[worst] = True
                num_support += 1
            alpha[worst] += delta
            decision += delta * gram.column(worst)
            peak_cached = max(peak_cached, len(gram.cache))
            continue
        # Everything is classified, or the cap blocks a new point: drop a redundant one, i.e.
        # a support point that its neighbours alone already classify correctly.
        own_margin = np.where(is_support, sign * (decision - alpha), -np.inf)
        j = int(np.argmax(own_margin))
        if own_margin[j] > 0:
            decision -= alpha[j] * gram.column(j)
            alpha[j] = 0.0
            is_support[j] = False
            num_support -= 1
            removals += 1
            gram.drop(j)
            continue
        status = "support_limit" if num_support >= max_support else "converged"
        break
    if progress is not None:
        progress(1.0)
    keep = is_support & (alpha != 0.0)
    return FastronFit(
        support=x[keep].copy(),
        alpha=alpha[keep].copy(),
        status=status,
        updates=updates,
        removals=removals,
        columns_computed=gram.computed,
        max_cached_columns=peak_cached,
        train_decision=decision,
    )


def train_fastron(params: FastronParams, job: FitJob) -> FitResult:
    """Fastron FK on raw COM features. A one-shot batch fit: `epochs_run` is 1.

    It fits in float64 on the CPU whatever `device` says (the kernel's Gram columns are numpy).
    Like the authors' baseline it trains on the training set only; the validation set is
    scored for the history, not used for selection.
    """
    train, validation = job.train, job.validation
    start_time = time.perf_counter()
    check_data(job.kinematics, train, "training set")
    check_data(job.kinematics, validation, "validation set")
    features = FeatureMap(job.kinematics, "fk")
    with torch.no_grad():
        x = features(torch.from_numpy(train.q).to(torch.float64)).numpy()
    fit = fit_fastron(
        x,
        train.y,
        gamma=params.gamma,
        beta=params.beta,
        max_updates=params.max_updates,
        max_support=params.max_support,
        progress=job.progress,
    )
    head = FastronKernel.from_support(fit.support, fit.alpha, params.gamma)
    model = CollisionModel("fastron", features, head, params.model_dump(mode="json")).eval()
    train_accuracy = float(np.mean((fit.train_decision > 0) == (train.y > 0)))
    history: dict[str, Any] = {
        "status": fit.status,
        "updates": fit.updates,
        "removals": fit.removals,
        "support_points": int(fit.alpha.shape[0]),
        "columns_computed": fit.columns_computed,
        "train_accuracy": train_accuracy,
    }
    if len(validation):
        with torch.no_grad():
            f_val = model(torch.from_numpy(validation.q).float()).numpy()
        history["val_accuracy"] = float(np.mean((f_val > 0) == (validation.y > 0)))
    return FitResult(model, time.perf_counter() - start_time, 1, history)
