"""Labelled rows of a scene: seeded sampling plus PyBullet labels, here or in a process pool.

`Rows` names seeded rows [start, stop) of a split (`sampling.label_rows` draws them block by
block, so any range labelled anywhere equals the same rows of any other run); `Labeler` labels
them, or given configurations, with one PyBullet world of the scene. The pipeline, the fan-out
chunk jobs (`plan_chunks`, `label_chunk`), the budgeted rounds and the CLI all label through it.

The test and calibration splits are always sampled uniformly (`split_sampling`): accuracy and
the certified operating points are about the distribution a planner queries, whatever the
training distribution was.

An OR-term the calibration split holds few positives of (a pair of arms that rarely meet) gets
more calibration rows (`term_top_up`), so that its TPR can be certified too.

Big batches (at least `PARALLEL_MIN_ROWS` rows, on a machine with more than one CPU) go to a
pool of spawned processes, one PyBullet world each. Spawned workers import this module, so it
imports nothing that pulls in torch: a worker starts in well under a second.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from typing import Any

import numpy as np
from pydantic import Field

from deepcollide_core.dataset import Dataset
from deepcollide_core.errors import InvalidInput
from deepcollide_core.sampling import BLOCK_SIZE, Split, label_dataset, label_rows, uniform_rows
from deepcollide_core.scene import Scene
from deepcollide_core.simulation import CollisionWorld, LabelOptions, LabelWorld
from deepcollide_core.spec import TERM_TOP_UP_FACTOR, DatasetSpec, TrainingRequest, resolve_scene
from deepcollide_core.types import Closing, StrictModel

__all__ = [
    "PARALLEL_MIN_ROWS",
    "TERM_TOP_UP_FACTOR",
    "ChunkSpec",
    "Labeler",
    "Rows",
    "RowsDone",
    "TermTopUp",
    "WorldFactory",
    "label_chunk",
    "label_options",
    "plan_chunks",
    "split_sampling",
    "term_top_up",
]

PARALLEL_MIN_ROWS = 2 * BLOCK_SIZE
"""Smaller batches are labelled in this process: a pool round trip would cost more."""

RowsDone = Callable[[int], None]
"""Told how many rows were just labelled, once per block."""
WorldFactory = Callable[[Scene, LabelOptions], LabelWorld]
"""Builds the world that labels rows: `CollisionWorld` (contacts), or a richer labeler such as
`clearance.ClearanceWorld` (pair distances). A module-level callable: pool processes get it
pickled by reference and import its module themselves."""


def split_sampling(dataset: DatasetSpec, split: Split) -> str:
    """How a split is drawn: the request's sampling for training, uniform for the test and
    calibration splits (the distribution a planner queries)."""
    return dataset.sampling if split == "train" else "uniform"


def label_options(request: TrainingRequest) -> LabelOptions:
    """Which contacts count as collisions for the model of `request`."""
    return LabelOptions(request.dataset.self_collision, request.dataset.floor)


@dataclass(frozen=True)
class Rows:
    """Seeded rows [start, stop) of a split, and how they are drawn (`sampling.label_rows`)."""

    sampling: str
    seed: int
    split: Split
    start: int
    stop: int
    max_penetration: float

    @classmethod
    def of(cls, dataset: DatasetSpec, split: Split, start: int, stop: int) -> Rows:
        """Rows [start, stop) of a request's split."""
        return cls(
            split_sampling(dataset, split),
            dataset.seed,
            split,
            start,
            stop,
            dataset.max_penetration,
        )

    def configurations(self, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
        """The rows' configurations, unlabelled (a uniform split's only: a rejection row
        exists only once labelled)."""
        if self.sampling != "uniform":
            raise InvalidInput(f"{self.split} rows drawn by {self.sampling!r} need their labels")
        return uniform_rows(self.seed, self.split, self.start, self.stop, lower, upper)

    def blocks(self) -> list[Rows]:
        """The same rows cut at the seeded block boundaries, in order."""
        first = self.start // BLOCK_SIZE * BLOCK_SIZE
        return [
            Rows(
                self.sampling,
                self.seed,
                self.split,
                max(self.start, block),
                min(self.stop, block + BLOCK_SIZE),
                self.max_penetration,
            )
            for block in range(first, self.stop, BLOCK_SIZE)
        ]

    def label(self, world: LabelWorld) -> Dataset:
        return label_rows(
            world,
            sampling=self.sampling,
            seed=self.seed,
            split=self.split,
            start=self.start,
            stop=self.stop,
            lower=world.lower,
            upper=world.upper,
            max_penetration=self.max_penetration,
        )


_WORKER_WORLD: LabelWorld | None = None
"""The PyBullet world of a pool process, built once by `_open_worker_world`; the process
exiting disconnects it."""


def _open_worker_world(open_world: WorldFactory, scene: Scene, options: LabelOptions) -> None:
    global _WORKER_WORLD
    _WORKER_WORLD = open_world(scene, options)


def _worker_world() -> LabelWorld:
    if _WORKER_WORLD is None:
        raise RuntimeError("labeling worker started without its world")
    return _WORKER_WORLD


def _worker_label_rows(rows: Rows) -> Dataset:
    return rows.label(_worker_world())


def _worker_label_dataset(q: np.ndarray) -> Dataset:
    return label_dataset(_worker_world(), q)


class Labeler(Closing):
    """PyBullet labels of one scene, spread over `workers` processes for big batches.

    A context manager: the pool starts with the first big batch and stops on exit.
    `workers` defaults to `os.cpu_count()`; 1 labels everything in this process.
    `open_world` chooses what a label holds (`WorldFactory`).
    """

    def __init__(
        self,
        scene: Scene,
        options: LabelOptions,
        workers: int | None = None,
        open_world: WorldFactory = CollisionWorld,
    ) -> None:
        self.scene, self.options, self.open_world = scene, options, open_world
        self.workers = workers if workers is not None else os.cpu_count() or 1
        self.world = open_world(scene, options)
        self.lower, self.upper = self.world.lower, self.world.upper
        self._pool: ProcessPoolExecutor | None = None

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None
        self.world.close()

    def _in_pool(self, rows: int) -> bool:
        return self.workers > 1 and rows >= PARALLEL_MIN_ROWS

    def _pool_map(self, fn: Callable[[Any], Dataset], items: list[Any]) -> Iterator[Dataset]:
        if self._pool is None:
            self._pool = ProcessPoolExecutor(
                max_workers=self.workers,
                mp_context=get_context("spawn"),
                initializer=_open_worker_world,
                initargs=(self.open_world, self.scene, self.options),
            )
        return self._pool.map(fn, items)

    def rows(self, rows: Rows, done: RowsDone | None = None) -> Dataset:
        """The labelled rows, in order; `done` hears of each block as it is labelled."""
        blocks = rows.blocks()
        labelled = (
            self._pool_map(_worker_label_rows, blocks)
            if self._in_pool(rows.stop - rows.start)
            else (block.label(self.world) for block in blocks)
        )
        parts = []
        for part in labelled:
            parts.append(part)
            if done is not None:
                done(len(part))
        return Dataset.concatenate(parts)

    def configurations(self, q: np.ndarray) -> Dataset:
        """Labels of the given configurations (n, dof), in order."""
        if self._in_pool(len(q)):
            pieces = np.array_split(q, math.ceil(len(q) / BLOCK_SIZE))
            return Dataset.concatenate(list(self._pool_map(_worker_label_dataset, pieces)))
        return label_dataset(self.world, q)


class ChunkSpec(StrictModel):
    """Rows [start, stop) of one split: the unit of work of a fan-out labeling job."""

    split: Split
    start: int = Field(ge=0)
    stop: int = Field(gt=0)


def plan_chunks(request: TrainingRequest, chunk_size: int) -> list[ChunkSpec]:
    """Cut both splits into chunks of about `chunk_size` rows (a multiple of the block size)."""
    step = max(BLOCK_SIZE, chunk_size // BLOCK_SIZE * BLOCK_SIZE)
    sizes: dict[Split, int] = {
        "train": request.dataset.train,
        "test": request.dataset.test,
        "calibration": request.dataset.calibration,
    }
    return [
        ChunkSpec(split=split, start=start, stop=min(start + step, total))
        for split, total in sizes.items()
        for start in range(0, total, step)
    ]


def label_chunk(
    request: TrainingRequest, chunk: ChunkSpec, open_world: WorldFactory = CollisionWorld
) -> Dataset:
    """Label one chunk in this process; identical to the same rows of an unchunked run."""
    scene = resolve_scene(request.scene)
    with Labeler(scene, label_options(request), workers=1, open_world=open_world) as labeler:
        return labeler.rows(Rows.of(request.dataset, chunk.split, chunk.start, chunk.stop))


@dataclass(frozen=True)
class TermTopUp:
    """Calibration-stream rows labelled after the calibration split (`term_top_up`): `rows`
    are the ones kept, `joins[i, t]` whether row i is a positive of term t that joins t's
    certification, `overall[i]` whether it joins the overall one, `drawn` how many rows of
    the stream were drawn, `labelled` how many of them PyBullet labelled (those that count)."""

    rows: Dataset
    joins: np.ndarray
    overall: np.ndarray
    drawn: int
    labelled: int


def term_top_up(
    request: TrainingRequest,
    scene: Scene,
    terms: np.ndarray,
    counts_for: Callable[[np.ndarray], np.ndarray] | None = None,
    overall_positives: int = 0,
    part: tuple[int, int] = (0, 1),
) -> TermTopUp | None:
    """More calibration rows for the OR-terms with fewer than `dataset.term_positives` of the
    positives `terms` (the per-term labels of the rows that count for certification) holds,
    and for the overall certification while it has fewer than `overall_positives` (a positive
    is a row with any term); none if every one has enough or has none (a term never seen
    colliding is left too rare to certify). `counts_for(q)`: which configurations count (the
    model's unproven ones, calibration.py); all if None.

    Fresh uniform rows of the calibration stream, after the split's own, are drawn one
    split-sized chunk at a time while one is short, and those that count are labelled
    (contacts only: certification needs the labels; on the paper's scenes two in three uniform
    rows are proved colliding, so this labels a third of them),
    up to `TERM_TOP_UP_FACTOR` × the split; `term_positives` 0 turns it off. `part` (j, k):
    the chunks are dealt out in turn to k parts of the stream and this is part j, which labels
    only its own chunks, at most its 1/k share of the cap, and looks only at its own rows
    (`terms`, the split's rows of part j): the parts' rows, and what each labels, are
    independent (termmargins.py fits on one part and certifies on another). A short one's
    counting positives in a chunk all join its certification. Which chunks count for it depends
    only on how many of its positives came before, never on the rows themselves, so its
    positives stay independent draws of the configurations where it collides: what its TPR is
    about."""
    dataset = request.dataset
    size, wanted = dataset.calibration, dataset.term_positives
    if dataset.source is not None or not size or not wanted or not len(terms):
        return None
    counting = np.asarray(terms, dtype=bool)
    counts = np.concatenate([counting.sum(axis=0), [counting.any(axis=1).sum()]]).astype(np.int64)
    wants = np.append(np.full(counting.shape[1], wanted), overall_positives)
    chunk = max(size, PARALLEL_MIN_ROWS)
    index, parts = part
    limit = size + TERM_TOP_UP_FACTOR * size
    drawn = labelled = 0
    kept: list[Dataset] = []
    joins: list[np.ndarray] = []
    with Labeler(scene, label_options(request)) as labeler:
        for start in range(size + index * chunk, limit, parts * chunk):
            short = (counts > 0) & (counts < wants)
            if not short.any():
                break
            drawn_rows = Rows.of(dataset, "calibration", start, min(start + chunk, limit))
            q = drawn_rows.configurations(labeler.lower, labeler.upper)
            drawn += len(q)
            if counts_for is not None:
                q = q[counts_for(q)]
            if not len(q):
                continue
            rows = labeler.configurations(q)
            labelled += len(rows)
            positive: np.ndarray = rows.terms == 1
            joined = np.concatenate([positive, positive.any(axis=1, keepdims=True)], axis=1)
            joined &= short
            counts += joined.sum(axis=0)
            keep = np.asarray(joined.any(axis=1))
            kept.append(rows.rows(keep))
            joins.append(joined[keep])
    if not kept:
        return None
    joined = np.concatenate(joins)
    return TermTopUp(Dataset.concatenate(kept), joined[:, :-1], joined[:, -1], drawn, labelled)
