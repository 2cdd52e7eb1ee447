"""Configuration sampling: uniform, rejection near obstacle surfaces, and a half/half combo.

Rows are generated in fixed blocks, each with its own seed derived from (dataset seed, split,
block index). Any range of rows can therefore be labelled on any machine and comes out
identical to the same rows of a single-process run — the basis of chunked fan-out.

Rejection rule (the paper's 7.5 % penetration depth, arXiv 2305.15376; the authors' code has none):
a configuration that penetrates an obstacle deeper than `max_penetration` × that obstacle's size is
redrawn, where
size is the cube's edge or the sphere's diameter (0.2 m in the paper's scenes, so 7.5 % is
15 mm). Free configurations and shallow contacts are kept, which concentrates the samples
near obstacle surfaces compared with uniform sampling.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from deepcollide_core.dataset import Dataset
from deepcollide_core.errors import InvalidInput
from deepcollide_core.simulation import LabelWorld

__all__ = [
    "BLOCK_SIZE",
    "MAX_REJECTION_ROUNDS",
    "SPLIT_CODES",
    "Method",
    "Split",
    "block_method",
    "block_rng",
    "label_dataset",
    "label_rows",
    "rejection",
    "uniform",
    "uniform_rows",
]

BLOCK_SIZE = 1000
"""Rows per seeded block; chunk boundaries are multiples of it."""

MAX_REJECTION_ROUNDS = 200
SPLIT_CODES = {"train": 0, "test": 1, "calibration": 3}
"""Seed-sequence code of each split's stream (2 is budget.ACTIVE_STREAM)."""
Split = Literal["train", "test", "calibration"]
Method = Literal["uniform", "rejection"]


def block_rng(seed: int, split: Split, block: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, SPLIT_CODES[split], block]))


def uniform(rng: np.random.Generator, lower: np.ndarray, upper: np.ndarray, n: int) -> np.ndarray:
    """`n` configurations uniform within the joint limits."""
    return rng.uniform(lower, upper, size=(n, len(lower)))


def label_dataset(world: LabelWorld, q: np.ndarray) -> Dataset:
    """`q` with its PyBullet labels, as a Dataset."""
    labels = world.label(q)
    return Dataset(
        q, labels.collision, labels.terms, labels.term_names, labels.penetration, labels.clearances
    )


def rejection(
    world: LabelWorld,
    rng: np.random.Generator,
    lower: np.ndarray,
    upper: np.ndarray,
    n: int,
    max_penetration: float,
) -> Dataset:
    """`n` labelled configurations none of which is deeper in an obstacle than the bound."""
    kept: list[Dataset] = []
    total = 0
    for _ in range(MAX_REJECTION_ROUNDS):
        if total >= n:
            break
        q = uniform(rng, lower, upper, n - total)
        labels = world.label(q)
        keep = labels.obstacle_depth_ratio <= max_penetration
        part = Dataset(
            q,
            labels.collision,
            labels.terms,
            labels.term_names,
            labels.penetration,
            labels.clearances,
        )
        kept.append(part.rows(np.flatnonzero(keep)))
        total += int(keep.sum())
    else:
        raise InvalidInput("rejection sampling accepted too few configurations; raise the bound")
    return Dataset.concatenate(kept).rows(slice(0, n))


def block_method(sampling: str, block: int) -> Method:
    """`combo` alternates uniform (even blocks) and rejection (odd blocks)."""
    if sampling == "combo":
        return "uniform" if block % 2 == 0 else "rejection"
    if sampling in ("uniform", "rejection"):
        return sampling  # type: ignore[return-value]
    raise InvalidInput(f"unknown sampling {sampling!r}")


def label_rows(
    world: LabelWorld,
    *,
    sampling: str,
    seed: int,
    split: Split,
    start: int,
    stop: int,
    lower: np.ndarray,
    upper: np.ndarray,
    max_penetration: float,
) -> Dataset:
    """Rows [start, stop) of a split, labelled; equal to the same rows of any other run."""
    if not 0 <= start < stop:
        raise InvalidInput(f"row range [{start}, {stop}) is empty or negative")
    if sampling == "uniform":
        return label_dataset(world, uniform_rows(seed, split, start, stop, lower, upper))
    parts = []
    for block, first, size in _blocks(start, stop):
        rng = block_rng(seed, split, block)
        if block_method(sampling, block) == "uniform":
            part = label_dataset(world, uniform(rng, lower, upper, size))
        else:
            part = rejection(world, rng, lower, upper, size, max_penetration)
        parts.append(part.rows(slice(max(start - first, 0), size)))
    return Dataset.concatenate(parts)


def uniform_rows(
    seed: int, split: Split, start: int, stop: int, lower: np.ndarray, upper: np.ndarray
) -> np.ndarray:
    """Rows [start, stop) of a uniform split, unlabelled: the configurations `label_rows`
    labels there, so a caller can label only those it needs (`labeling.term_top_up`)."""
    if not 0 <= start < stop:
        raise InvalidInput(f"row range [{start}, {stop}) is empty or negative")
    return np.concatenate(
        [
            uniform(block_rng(seed, split, block), lower, upper, size)[max(start - first, 0) :]
            for block, first, size in _blocks(start, stop)
        ]
    )


def _blocks(start: int, stop: int) -> list[tuple[int, int, int]]:
    """(block index, its first row, rows drawn from it) of the seeded blocks rows [start, stop)
    touch: a block's rows are a prefix-stable sequence, so drawing `size` of them is enough."""
    return [
        (block, block * BLOCK_SIZE, min(BLOCK_SIZE, stop - block * BLOCK_SIZE))
        for block in range(start // BLOCK_SIZE, (stop - 1) // BLOCK_SIZE + 1)
    ]
