"""Edge checkers: is a configuration free, and where does a straight joint-space edge first hit.

An OMPL planner asks two questions (adapters.py): is this state valid, is this motion valid.
Every checker here answers both over the same points: an edge q_start → q_end is sampled at
most `resolution` rad apart per joint, endpoints included (`segments.interpolate`, the
`/predict/segments` contract), so the model and its exact peers judge the same configurations.

- `ModelEdges`: one `Predictor.check_segments` call per edge, at a threshold, a certified safety
  level or verified; the remote variant (remote.py) makes the same call over HTTP.
- `ExactEdges`: an exact checker labels the points one at a time, in order, and stops at the
  first collision, as a planner's exact checker does (PyBullet here, Coal in coalworld.py).

Each counts what it answered (`configurations`, and of them `verified`: labelled by PyBullet),
so a benchmark can say what an edge cost.
"""

from __future__ import annotations

import sys
from abc import ABC, abstractmethod

import numpy as np

from deepcollide_core.errors import InvalidInput
from deepcollide_core.linkedges import edge_intervals
from deepcollide_core.predictor import Predictor
from deepcollide_core.segments import interpolate, intervals, points_needed
from deepcollide_core.simulation import CollisionWorld, Labels

__all__ = [
    "DEFAULT_RESOLUTION",
    "EdgeChecker",
    "ExactEdges",
    "ModelEdges",
    "PyBulletEdges",
    "dense_points",
    "recheck",
]

DEFAULT_RESOLUTION = 0.05
"""Largest joint step (rad) between checked points: `/predict/segments`' default."""


class EdgeChecker(ABC):
    """Answers for one scene's configurations inside its joint limits [`lower`, `upper`].

    A planner's query endpoints may be `trusted` (`plan` trusts the start and goal that
    `endpoint_is_free` admits): a trusted state is free, and a motion does not ask about it.
    """

    def __init__(self, lower: np.ndarray, upper: np.ndarray, resolution: float) -> None:
        if not resolution > 0:
            raise ValueError(f"resolution must be a positive number of radians, got {resolution}")
        self.lower = np.asarray(lower, dtype=np.float64)
        self.upper = np.asarray(upper, dtype=np.float64)
        self.resolution = resolution
        self.configurations = 0
        self.verified = 0
        self.trusted: set[bytes] = set()
        """The trusted states, by their float64 bytes (OMPL copies states exactly)."""

    @property
    def dof(self) -> int:
        return len(self.lower)

    @abstractmethod
    def first_collision(
        self, start: np.ndarray, end: np.ndarray, earliest: bool = True
    ) -> float | None:
        """The fraction (0..1) along start → end of its first colliding point, or None when
        every point is free; with `earliest=False`, of any colliding point (a checker may stop
        at the first it meets: all a "free?" question needs)."""

    def is_free(self, q: np.ndarray) -> bool:
        """Whether configuration `q` (dof,) is free: a zero-length edge."""
        return self.first_collision(q, q) is None

    def endpoint_is_free(self, q: np.ndarray) -> bool:
        """Whether a query's start or goal `q` is free (a checker may ask more of it than of
        the states a planner explores)."""
        return self.is_free(q)

    def is_trusted(self, q: np.ndarray) -> bool:
        return bool(self.trusted) and _key(q) in self.trusted

    def trust(self, *states: np.ndarray) -> None:
        """Trust exactly `states` (none: trust nothing)."""
        self.trusted = {_key(q) for q in states}

    def motion_collision(
        self, start: np.ndarray, end: np.ndarray, earliest: bool = True
    ) -> float | None:
        """`first_collision` of a planner's motion: the points after `start`, which the
        planner has checked already (a state of its tree), as OMPL's own discrete motion
        validator assumes, and without `end` when it is trusted; the fraction is along
        start → end. The points are the whole edge's: its points a..b are the edge from the
        a-th to the b-th, of b − a intervals."""
        edge = np.array([(start, end)], dtype=np.float64)
        counted = edge_intervals(edge, self.resolution, sys.maxsize)  # compiled, one call
        steps = float(intervals(edge, self.resolution)[0] if counted is None else counted[0])
        last = steps - 1 if self.is_trusted(end) else steps
        if last < 1:
            return None
        step = (end - start) / steps
        hit = self.first_collision(start + step, start + last * step, earliest)
        if hit is None:
            return None
        return (1 + hit * (last - 1)) / steps

    def last_free_fraction(self, start: np.ndarray, end: np.ndarray, hit: float) -> float:
        """The checked point just before the first colliding one at fraction `hit` (0 when the
        start itself collides): OMPL's "last valid state" of a motion."""
        steps = points_needed(np.stack([start, end])[None], self.resolution) - 1
        return max(round(hit * steps) - 1, 0) / steps


def _key(q: np.ndarray) -> bytes:
    return np.asarray(q, dtype=np.float64).tobytes()


class ModelEdges(EdgeChecker):
    """A stored model at one operating point; each edge one `check_segments` call, each state
    one `predict_proba` row decided as the edge's points are.

    `safety` (a certified target TPR) is resolved here, so a level the model cannot certify is
    refused before planning starts rather than at the planner's first question. With
    `exact_endpoints`, a query's start or goal that the model calls colliding is asked of
    PyBullet (the scene's label rule): one near an obstacle is not refused for the model's
    margin; every state and motion the planner explores stays the model's answer.
    """

    def __init__(
        self,
        predictor: Predictor,
        resolution: float = DEFAULT_RESOLUTION,
        *,
        threshold: float | None = None,
        safety: float | None = None,
        verify: bool = False,
        exact_endpoints: bool = False,
    ) -> None:
        super().__init__(predictor.lower, predictor.upper, resolution)
        predictor.threshold_for(safety, threshold)
        if exact_endpoints and predictor.scene is None:
            raise InvalidInput(
                f"model {predictor.model_id} has no scene for PyBullet to check endpoints against"
            )
        self.predictor = predictor
        self.threshold = threshold
        self.safety = safety
        self.verify = verify
        self.exact_endpoints = exact_endpoints

    def first_collision(
        self, start: np.ndarray, end: np.ndarray, earliest: bool = True
    ) -> float | None:
        answer = self.predictor.check_segments(
            np.array([(start, end)]),
            self.resolution,
            threshold=self.threshold,
            safety=self.safety,
            verify=self.verify,
            earliest=earliest,
        )
        self.configurations += answer.configurations
        self.verified += answer.verified
        return answer.first_collision[0]

    def is_free(self, q: np.ndarray) -> bool:
        rows = np.asarray(q, dtype=np.float64)[None]
        margined = self.safety is not None
        probability = self.predictor.predict_proba(rows, margined=margined)
        cut = self.predictor.threshold_for(self.safety, self.threshold)
        answer = self.predictor.decide(rows.astype(np.float32), probability, cut, self.verify)
        self.configurations += 1
        self.verified += int(answer.verified.sum())
        return not bool(answer.collision[0])

    def endpoint_is_free(self, q: np.ndarray) -> bool:
        if self.is_free(q):
            return True
        if not self.exact_endpoints:
            return False
        self.configurations += 1
        self.verified += 1
        return not self.predictor.exact_labels(np.asarray(q, dtype=np.float32)[None])[0]


class ExactEdges(EdgeChecker):
    """An exact checker with early exit: an edge's points labelled in order, until one collides."""

    @abstractmethod
    def first_hit(self, q: np.ndarray) -> int | None:
        """The index of the first colliding row of `q` (n, dof), checked in order and stopping
        there; None when every row is free."""

    def first_collision(
        self, start: np.ndarray, end: np.ndarray, earliest: bool = True
    ) -> float | None:
        points = interpolate(np.stack([start, end])[None], self.resolution, sys.maxsize)
        hit = self.first_hit(points.q)
        return None if hit is None else float(points.fraction[hit])

    def is_free(self, q: np.ndarray) -> bool:
        return self.first_hit(np.asarray(q, dtype=np.float64)[None]) is None


class PyBulletEdges(ExactEdges):
    """PyBullet's labels (the scene's label rule), one configuration per call."""

    def __init__(self, world: CollisionWorld, resolution: float = DEFAULT_RESOLUTION) -> None:
        super().__init__(world.lower, world.upper, resolution)
        self.world = world

    def first_hit(self, q: np.ndarray) -> int | None:
        for index, row in enumerate(q):
            self.configurations += 1
            self.verified += 1
            if self.world.label(row[None]).collision[0]:
                return index
        return None


def dense_points(path: np.ndarray, resolution: float) -> np.ndarray:
    """Every point along `path` (k, dof) at most `resolution` rad apart per joint, each vertex
    once: per edge, the points a segment check answers at that resolution."""
    path = np.asarray(path, dtype=np.float64)
    if path.ndim != 2 or len(path) == 0:
        raise ValueError(f"a path is (k, dof) with k >= 1, got {path.shape}")
    if len(path) == 1:
        return path
    points = interpolate(np.stack([path[:-1], path[1:]], axis=1), resolution, sys.maxsize)
    keep = (points.fraction > 0) | (points.segment == 0)  # a start is the previous edge's end
    return points.q[keep]


def recheck(path: np.ndarray, world: CollisionWorld, resolution: float = 0.01) -> Labels:
    """PyBullet's labels of `path`'s dense points: is a planned path truly collision-free."""
    return world.label(dense_points(path, resolution))
