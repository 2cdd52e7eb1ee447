"""The serving path of a DeepCollide network: BatchNorm folded, skip split, dtype chosen.

Training keeps the paper's modules (BatchNorm with running statistics, a concatenation for
the skip connection). At inference all of that is affine, so each Linear → BatchNorm pair
becomes one Linear, the output BatchNorm folds into the last Linear, and the skip input's
weight is split in two so no concatenated copy is ever made. FK and the Fourier encoding stay
in float32 (positions and phases need the precision); the matrix products run in the chosen
dtype — bfloat16 on CPUs with AMX and on GPUs, when it keeps test accuracy within
`BF16_ACCURACY_TOLERANCE` of float32 (checked after training, recorded in the manifest).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch
from torch import nn

from deepcollide_core.fastlinks import FastLinks
from deepcollide_core.models import CollisionModel
from deepcollide_core.models.composite import (
    BN_EPS,
    CompositeHead,
    StackedBatchNorm,
    StackedLinear,
    TermGroup,
    or_logit,
)
from deepcollide_core.models.deepcollide import DeepCollideNet, FourierEncoding
from deepcollide_core.models.links import LinksHead, with_term_margins

__all__ = [
    "BF16_ACCURACY_TOLERANCE",
    "BF16_MIN_GAIN",
    "TIMING_BATCH",
    "WARMUP_BUCKETS",
    "FastComposite",
    "FastDeepCollide",
    "FastTermGroup",
    "choose_dtype",
    "has_fast_path",
    "pick_dtype",
    "serving_module",
    "warm_up",
]

BF16_ACCURACY_TOLERANCE = 0.001
"""bfloat16 serves only if its test accuracy is at most 0.1 points below float32's."""

BF16_MIN_GAIN = 0.1
"""bfloat16 serves only if it measured at least this much faster: a smaller gain is within
the timing noise of a 2-core machine. A links model's networks see too few rows at the
timing batch to run in bfloat16 at all, so ties picked bfloat16 by chance for 4 of the 8 links
models of one `benchmarks/precision.py` run on an AVX2 CPU, which has no bfloat16 units: there
larger batches, whose networks do run in bfloat16, are slower (docs/PERFORMANCE.md)."""

TIMING_BATCH = 5000
WARMUP_BUCKETS = (1, 64, 1024, 16384)
"""Batch sizes run once after loading, so the first real request hits warm kernels."""


def _norm_affine(norm: nn.Module | None) -> tuple[torch.Tensor, ...] | None:
    """(γ/√(var + ε), running mean, β) in float64 of an eval-mode BatchNorm, the scale computed
    as that norm's own forward does; None for anything else."""
    if isinstance(norm, nn.BatchNorm1d):
        assert norm.running_mean is not None and norm.running_var is not None
        scale = norm.weight.detach().double() / torch.sqrt(norm.running_var.double() + norm.eps)
    elif isinstance(norm, StackedBatchNorm):
        scale = norm.weight.detach().double() * torch.rsqrt(norm.running_var.double() + BN_EPS)
    else:
        return None
    assert norm.running_mean is not None
    return scale, norm.running_mean.double(), norm.bias.detach().double()


def _fold(
    weight: torch.Tensor, bias: torch.Tensor, norm: nn.Module | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """W (…, in, out), b (…, out) of `norm(x @ W + b)` as one affine map (eval statistics)."""
    affine = _norm_affine(norm)
    if affine is None:
        return weight, bias
    scale, mean, shift = affine
    return weight * scale, (bias - mean) * scale + shift


def _affine_layers(block: nn.Sequential) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """(W (…, in, out) contiguous, b (…, out)) in float64 of every Linear or StackedLinear in a
    block, each folded with the BatchNorm after it."""
    modules = list(block)
    layers = []
    for i, module in enumerate(modules):
        if isinstance(module, nn.Linear):
            weight = module.weight.detach().double().T  # stored (out, in)
        elif isinstance(module, StackedLinear):
            weight = module.weight.detach().double()  # stored (G, in, out)
        else:
            continue
        following = modules[i + 1] if i + 1 < len(modules) else None
        folded, bias = _fold(weight, module.bias.detach().double(), following)
        layers.append((folded.contiguous(), bias))
    return layers


def _frozen(tensor: torch.Tensor, dtype: torch.dtype) -> nn.Parameter:
    """A non-trainable copy in `dtype`: what the products read."""
    return nn.Parameter(tensor.to(dtype), False)


class FastDeepCollide(nn.Module):
    """q (n, dof) → logits (n,), numerically the trained network up to the dtype's rounding."""

    def __init__(self, model: CollisionModel, dtype: torch.dtype = torch.float32) -> None:
        super().__init__()
        net = model.head
        if not isinstance(net, DeepCollideNet):
            raise TypeError("the fast path applies to DeepCollide networks only")
        self.features = model.features
        self.encoding = net.encoding if isinstance(net.encoding, FourierEncoding) else None
        self.skip = net.config.skip
        self.dtype = dtype
        block1 = _affine_layers(net.block1)
        block2 = _affine_layers(net.block2)
        out_w, out_b = _fold(*block2[-1], net.output_norm)
        first_w, first_b = block2[0]
        split = net.config.encoded_dim if self.skip else 0  # block 2 reads [e, h] or h alone
        self.block1 = nn.ParameterList(_frozen(t, dtype) for w, b in block1 for t in (w, b))
        self.skip_e = _frozen(first_w[:split], dtype)
        self.skip_h = _frozen(first_w[split:], dtype)
        self.skip_b = _frozen(first_b, dtype)
        self.block2 = nn.ParameterList(_frozen(t, dtype) for w, b in block2[1:-1] for t in (w, b))
        self.out_w = _frozen(out_w, dtype)
        self.out_b = _frozen(out_b, dtype)

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        x = self.features(q.float())  # (n, D) float32: FK (+ standardisation)
        e = (self.encoding(x) if self.encoding is not None else x).to(self.dtype)  # (n, enc)
        h = e
        for i in range(0, len(self.block1), 2):
            h = torch.relu_(torch.addmm(self.block1[i + 1], h, self.block1[i]))
        if self.skip:
            h = torch.addmm(self.skip_b, e, self.skip_e).addmm_(h, self.skip_h).relu_()
        else:
            h = torch.addmm(self.skip_b, h, self.skip_h).relu_()
        for i in range(0, len(self.block2), 2):
            h = torch.relu_(torch.addmm(self.block2[i + 1], h, self.block2[i]))
        return torch.addmm(self.out_b, h, self.out_w).squeeze(1).float()


class FastTermGroup(nn.Module):
    """A TermGroup for inference: BatchNorm folded, skip weight split, products in `dtype`."""

    def __init__(self, group: TermGroup, dtype: torch.dtype) -> None:
        super().__init__()
        self.group = group  # its `inputs` gathers the term columns; its standardisation stays
        self.dtype = dtype
        encoded = group.config.encoded_dim
        block1, block2 = _affine_layers(group.block1), _affine_layers(group.block2)
        first_w, first_b = block2[0]
        params = [*block1, (first_w[:, :encoded], first_b), (first_w[:, encoded:], first_b)]
        params += block2[1:]
        self.weights = nn.ParameterList(_frozen(w, dtype) for w, _ in params)
        self.biases = nn.ParameterList(_frozen(b, dtype) for _, b in params)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Raw inputs (n, G, in_dim) → logits (n, G)."""
        group, w, b = self.group, self.weights, self.biases
        if group.standardize:
            x = (x - group.mean) / group.std
        n = x.shape[0]
        x = x.transpose(0, 1)
        e = group.encoding(x.reshape(group.size * n, -1)).reshape(group.size, n, -1)
        e = e.to(self.dtype)
        h = e
        for i in range(3):
            h = torch.baddbmm(b[i], h, w[i]).relu_()
        h = torch.baddbmm(b[3], e, w[3]).baddbmm_(h, w[4]).relu_()
        h = torch.baddbmm(b[5], h, w[5]).relu_()
        return torch.baddbmm(b[6], h, w[6]).squeeze(2).T.float()


class FastComposite(nn.Module):
    """q (n, dof) → OR logit (n,) with every term group on the fast path."""

    def __init__(self, model: CollisionModel, dtype: torch.dtype) -> None:
        super().__init__()
        head = model.head
        assert isinstance(head, CompositeHead)
        self.features = model.features
        self.head = head
        self.groups = nn.ModuleList(FastTermGroup(g, dtype) for g in head.term_groups)

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        features = self.features(q.float())
        n = features.shape[0]
        parts = [
            fast(group.inputs(features))
            for fast, group in zip(self.groups, self.head.term_groups, strict=True)
        ]
        parts.append(self.head.constant_logits.expand(n, -1))
        return or_logit(torch.cat(parts, dim=1)[:, self.head.order])


def has_fast_path(model: CollisionModel) -> bool:
    return isinstance(model.head, DeepCollideNet | CompositeHead | LinksHead)


def serving_module(
    model: CollisionModel, dtype_name: str = "float32", margins: bool = False
) -> nn.Module:
    """What a predictor runs: the fast path for the learned kinds, the model itself otherwise;
    with `margins`, as its safety levels answer (`with_term_margins`)."""
    dtype = getattr(torch, dtype_name)
    if margins and with_term_margins(model) is not model:
        return FastLinks(model, dtype, margins=True).eval()
    if isinstance(model.head, DeepCollideNet):
        return FastDeepCollide(model, dtype).eval()
    if isinstance(model.head, CompositeHead):
        return FastComposite(model, dtype).eval()
    if isinstance(model.head, LinksHead):
        return FastLinks(model, dtype).eval()
    return model.eval()


def _seconds_per_config(module: nn.Module, q: torch.Tensor, repeats: int = 5) -> float:
    with torch.inference_mode():
        module(q)
        samples = []
        for _ in range(repeats):
            began = time.perf_counter()
            module(q)
            samples.append(time.perf_counter() - began)
    return float(np.median(samples)) / len(q)


def choose_dtype(model: CollisionModel, q: np.ndarray, y: np.ndarray) -> dict[str, Any]:
    """Measure float32 and bfloat16 fast paths on the test split and pick the serving dtype.

    bfloat16 wins only when it is faster here *and* its accuracy stays within tolerance; the
    figures are stored so the choice can be audited.
    """
    if not has_fast_path(model) or len(q) == 0:
        return {"dtype": "float32", "reason": "no fast path for this model kind"}
    tensor = torch.from_numpy(np.ascontiguousarray(q, dtype=np.float32))
    report: dict[str, Any] = {"batch_size": min(len(q), TIMING_BATCH)}
    for name in ("float32", "bfloat16"):
        module = serving_module(model, name)
        with torch.inference_mode():
            logits = module(tensor).numpy()
        report[name] = {
            "accuracy": float(((logits > 0) == (y == 1)).mean()),
            "seconds_per_config": _seconds_per_config(module, tensor[:TIMING_BATCH]),
        }
    report["dtype"] = pick_dtype(report["float32"], report["bfloat16"])
    report["threads"] = torch.get_num_threads()
    return report


def pick_dtype(fp32: dict[str, float], bf16: dict[str, float]) -> str:
    """bfloat16 when its accuracy is within `BF16_ACCURACY_TOLERANCE` and it is at least
    `BF16_MIN_GAIN` faster, float32 otherwise (`accuracy`, `seconds_per_config` of each)."""
    accurate = bf16["accuracy"] >= fp32["accuracy"] - BF16_ACCURACY_TOLERANCE
    faster = bf16["seconds_per_config"] <= fp32["seconds_per_config"] * (1 - BF16_MIN_GAIN)
    return "bfloat16" if accurate and faster else "float32"


def warm_up(module: nn.Module, dof: int, device: str) -> None:
    """Run each bucket size once so allocations and kernel selection happen before traffic."""
    with torch.inference_mode():
        for size in WARMUP_BUCKETS:
            module(torch.zeros(size, dof, device=device))
