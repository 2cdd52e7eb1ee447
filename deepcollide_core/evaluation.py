"""Scoring a collision model against ground truth, and timing its inference.

Label 1 = collision is the positive class: TPR is the share of collisions caught (what a
conservative proxy checker must keep high), TNR the share of free configurations passed.
A rate whose denominator is zero (no collisions in the set, say) is NaN, not a made-up number.

Timing is per configuration as the paper reports it (README, Results): the model takes joint angles,
so FK is inside the timed forward; timing runs under `torch.inference_mode` after warm-up, reports
the median of several
repeats, synchronises CUDA around each run and records batch size, device, dtype and threads.
The host→device copy of the batch is not timed.
"""

from __future__ import annotations

import itertools
import math
import statistics
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from deepcollide_core.errors import InvalidInput

__all__ = [
    "PREDICT_BATCH",
    "Confusion",
    "InferenceTiming",
    "confusion",
    "model_probabilities",
    "predict_rows",
    "time_inference",
    "tnr_at_tpr",
]

PREDICT_BATCH = 65_536  # configurations per forward pass in `model_probabilities`


@dataclass(frozen=True)
class Confusion:
    """Confusion matrix counts, collision = positive."""

    tp: int
    tn: int
    fp: int
    fn: int

    @property
    def total(self) -> int:
        return self.tp + self.tn + self.fp + self.fn

    @property
    def accuracy(self) -> float:
        return _ratio(self.tp + self.tn, self.total)

    @property
    def tpr(self) -> float:
        return _ratio(self.tp, self.tp + self.fn)

    @property
    def tnr(self) -> float:
        return _ratio(self.tn, self.tn + self.fp)

    @property
    def balanced_accuracy(self) -> float:
        return 0.5 * (self.tpr + self.tnr)

    def to_dict(self) -> dict[str, int]:
        """The DESIGN metrics block's `confusion` object."""
        return {"tp": self.tp, "tn": self.tn, "fp": self.fp, "fn": self.fn}


def _ratio(num: int, den: int) -> float:
    return num / den if den else math.nan


def confusion(y_true: np.ndarray, y_pred: np.ndarray) -> Confusion:
    """Counts for labels and predictions in {0, 1} (or bool), same shape (n,)."""
    t = np.asarray(y_true).astype(bool)
    p = np.asarray(y_pred).astype(bool)
    if t.shape != p.shape or t.ndim != 1:
        raise InvalidInput(f"y_true {t.shape} and y_pred {p.shape} must be equal 1-D shapes")
    return Confusion(
        tp=int(np.sum(t & p)),
        tn=int(np.sum(~t & ~p)),
        fp=int(np.sum(~t & p)),
        fn=int(np.sum(t & ~p)),
    )


def tnr_at_tpr(prob: np.ndarray, y: np.ndarray, target_tpr: float) -> tuple[float, float]:
    """(threshold, TNR) for the highest threshold whose TPR reaches `target_tpr`.

    The decision is collision iff prob ≥ threshold; it is the k-th largest collision score
    with k = ⌈target·P⌉, so at least that share of the P collisions is caught.
    """
    prob = np.asarray(prob, dtype=np.float64)
    positive = np.asarray(y).astype(bool)
    if prob.shape != positive.shape or prob.ndim != 1:
        raise InvalidInput(f"prob {prob.shape} and y {positive.shape} must be equal 1-D shapes")
    if not 0.0 < target_tpr <= 1.0:
        raise InvalidInput(f"target_tpr must be in (0, 1], got {target_tpr}")
    scores = np.sort(prob[positive])[::-1]
    if scores.size == 0:
        raise InvalidInput("no collisions among the labels: TPR is undefined")
    # The tolerance keeps e.g. 0.07 · 100 = 7.000000000000001 from asking for 8 positives.
    k = max(1, math.ceil(target_tpr * scores.size - 1e-9))
    threshold = float(scores[k - 1])
    negatives = prob[~positive]
    tnr = float(np.mean(negatives < threshold)) if negatives.size else math.nan
    return threshold, tnr


@dataclass(frozen=True)
class InferenceTiming:
    """Median wall-clock time per configuration of one batched forward pass (FK included)."""

    seconds_per_config: float
    batch_size: int
    device: str
    dtype: str
    threads: int


def _device_of(model: nn.Module) -> torch.device:
    tensor = next(itertools.chain(model.parameters(), model.buffers()), None)
    return tensor.device if tensor is not None else torch.device("cpu")


@contextmanager
def _on_device(model: nn.Module, device: torch.device) -> Iterator[None]:
    """Run a block with the model on `device` in eval mode, then put it back as it was (a
    model already there in eval mode, a predictor's, is left untouched)."""
    home = _device_of(model)
    was_training = model.training
    same = home.type == device.type and device.index in (None, home.index)
    if same and not was_training:
        yield
        return
    model.to(device).eval()
    try:
        yield
    finally:
        model.to(home).train(was_training)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_inference(
    model: nn.Module,
    q: np.ndarray,
    *,
    device: str = "cpu",
    batch_size: int = 5000,
    warmup: int = 2,
    repeats: int = 5,
) -> InferenceTiming:
    """Time `model` on the first `batch_size` rows of q (n, dof) radians, on `device`.

    The model is moved to `device` for the measurement and back afterwards.
    """
    if batch_size < 1 or repeats < 1 or warmup < 0 or len(q) == 0:
        raise InvalidInput("need batch_size ≥ 1, repeats ≥ 1, warmup ≥ 0 and some configurations")
    target = torch.device(device)
    batch = torch.as_tensor(np.asarray(q[:batch_size]), dtype=torch.float32).to(target)
    with _on_device(model, target), torch.inference_mode():
        for _ in range(warmup):
            model(batch)
        times = []
        for _ in range(repeats):
            _sync(target)
            start = time.perf_counter()
            model(batch)
            _sync(target)
            times.append(time.perf_counter() - start)
    n = batch.shape[0]
    return InferenceTiming(
        seconds_per_config=statistics.median(times) / n,
        batch_size=n,
        device=str(target),
        dtype=str(batch.dtype).removeprefix("torch."),
        threads=torch.get_num_threads(),
    )


def model_probabilities(
    model: nn.Module, q: np.ndarray, device: str = "cpu", batch_size: int | None = PREDICT_BATCH
) -> np.ndarray:
    """P(collision) = sigmoid(logit) as float32 (n,), for q (n, dof) radians.

    Runs in eval mode on `device` (the model is moved there and back), `batch_size` rows per
    forward pass (None: all in one); see `CollisionModel` for when the sigmoid is a
    calibrated probability and when it is only a monotone score.
    """
    return predict_rows(model, lambda x: torch.sigmoid(model(x)), q, device, batch_size)


def predict_rows(
    model: nn.Module,
    output: Callable[[torch.Tensor], torch.Tensor],
    q: np.ndarray,
    device: str = "cpu",
    batch_size: int | None = PREDICT_BATCH,
) -> np.ndarray:
    """`output` (a function of `model`) of q (n, dof) as float32 (n, ...), as
    `model_probabilities` runs the model: eval mode, on `device`, `batch_size` rows per pass."""
    target = torch.device(device)
    step = max(len(q), 1) if batch_size is None else batch_size
    out = []
    with _on_device(model, target), torch.inference_mode():
        for start in range(0, len(q), step):
            chunk = torch.as_tensor(np.asarray(q[start : start + step]), dtype=torch.float32)
            out.append(output(chunk.to(target)).float().cpu().numpy())
    return np.concatenate(out) if out else np.zeros(0, dtype=np.float32)
