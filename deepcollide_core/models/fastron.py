"""Fastron FK (method.md §E): a kernel perceptron on the concatenated FK feature vector.

Kernel: k(x, x') = (1 + (γ/2)‖x − x'‖²)⁻², the rational-quadratic kernel with exponent 2, so
k(x, x) = 1. Training follows `ucsdarclab/fastron_python`'s `updateModel`: fix the worst-margin
point towards a conditional-bias target (β for collisions, −1 for free points), remove
redundant support points once the support cap is reached or everything is classified, and
keep only the points with non-zero weight.

Unlike the original, which allocates the dense N×N Gram matrix up front (80 GB at N = 100k),
Gram columns are computed on demand in float64 and cached only for current support points,
within a byte budget; a removed support point's column is dropped at once.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import nn

from deepcollide_core.errors import InvalidInput

FastronStatus = Literal["converged", "support_limit", "max_updates"]

# Gram-column cache budget; beyond it the least recently used column is recomputed on demand.
DEFAULT_CACHE_BYTES = 512 * 2**20
# Inference works on blocks of at most this many query × support kernel values (64 MiB fp32).
INFERENCE_BLOCK_ELEMENTS = 2**24
# How many progress reports one fit makes at most.
PROGRESS_STEPS = 100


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
    progress: Callable[[float], None] | None = None,
) -> FastronFit:
    """Batch Fastron fit (method.md §E.2) on features x (N, D) and labels y (N,) in {0, 1}."""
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


class FastronKernel(nn.Module):
    """Features (n, D) → f(x) = Σ_s α_s k(x_s, x) (n,); collision iff f > 0.

    Support points and weights are float32 buffers, so the module moves to any device and is
    saved with the rest of the model; queries are processed in blocks to bound memory.
    """

    support: torch.Tensor
    alpha: torch.Tensor

    def __init__(self, num_support: int, in_dim: int, gamma: float) -> None:
        super().__init__()
        self.gamma = gamma
        self.register_buffer("support", torch.zeros(num_support, in_dim))
        self.register_buffer("alpha", torch.zeros(num_support))

    @classmethod
    def from_fit(cls, fit: FastronFit, gamma: float) -> FastronKernel:
        kernel = cls(fit.support.shape[0], fit.support.shape[1], gamma)
        kernel.support.copy_(torch.from_numpy(fit.support))
        kernel.alpha.copy_(torch.from_numpy(fit.alpha))
        return kernel

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        support = self.support.to(x.dtype)
        alpha = self.alpha.to(x.dtype)
        block = max(1, INFERENCE_BLOCK_ELEMENTS // max(1, support.shape[0]))
        out = []
        for start in range(0, x.shape[0], block):
            d2 = torch.cdist(x[start : start + block], support).square()  # (b, S)
            out.append((1.0 + 0.5 * self.gamma * d2).pow(-2) @ alpha)  # (b,)
        return torch.cat(out) if out else x.new_zeros(0)
