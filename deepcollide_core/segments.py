"""Edge checks for planners: a straight joint-space segment is free iff every point is.

A planner checks an edge q_start → q_end by sampling it so that no joint moves more than
`resolution` radians between consecutive points (both endpoints included). `interpolate`
lays those points out for all segments of a request at once, so one batched model call
answers every edge; `summarise` turns the per-point answers back into a verdict per segment
and the fraction along it of its first colliding point.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from deepcollide_core.errors import InvalidInput

__all__ = [
    "MAX_SEGMENT_POINTS",
    "SegmentAnswer",
    "SegmentPoints",
    "TooManyPoints",
    "interpolate",
    "intervals",
    "intervals_within",
    "points_needed",
    "summarise",
]

MAX_SEGMENT_POINTS = 200_000
"""Interpolated configurations one call may check (the service caps requests with it)."""


class TooManyPoints(InvalidInput):
    """The segments of one call need more interpolated configurations than its cap."""


@dataclass(frozen=True)
class SegmentAnswer:
    """Per segment: free or not, and where along it (0..1) the first colliding point lies."""

    free: np.ndarray  # (m,) bool
    first_collision: list[float | None]
    configurations: int  # points checked
    verified: int  # of them, re-checked by PyBullet
    threshold: float
    uncertified_terms: list[str] | None = None
    """At a safety level, the OR-terms answered without a certificate of their own
    (`Predictor.uncertified_terms`); None when no safety level was asked."""


@dataclass(frozen=True)
class SegmentPoints:
    """The points checked for m segments: configurations (N, dof), and per point its
    segment (N,) and its fraction along that segment (N,), segments in order."""

    q: np.ndarray
    segment: np.ndarray
    fraction: np.ndarray
    count: int  # m


def intervals(segments: np.ndarray, resolution: float) -> np.ndarray:
    """Intervals per segment: the largest joint step divided by the resolution, at least 1
    (float: a tiny resolution may ask for more than an int64 holds, refused by the caller)."""
    span = np.abs(segments[:, 1] - segments[:, 0]).max(axis=1)
    return np.maximum(1.0, np.ceil(span / resolution - 1e-9))


def _checked(segments: np.ndarray, resolution: float) -> np.ndarray:
    array = np.asarray(segments, dtype=np.float64)
    if array.ndim != 3 or array.shape[1] != 2 or array.shape[0] == 0:
        raise InvalidInput(f"segments must have shape (m, 2, dof) with m ≥ 1, got {array.shape}")
    if not math.isfinite(resolution) or resolution <= 0:
        raise InvalidInput(f"resolution must be a positive number of radians, got {resolution}")
    return array


def points_needed(segments: np.ndarray, resolution: float) -> int:
    """How many configurations `interpolate` would check (endpoints included)."""
    total = float((intervals(_checked(segments, resolution), resolution) + 1).sum())
    if not math.isfinite(total):
        raise InvalidInput(f"segments must be finite numbers and resolution {resolution} > 0")
    return int(total)


def intervals_within(segments: np.ndarray, resolution: float, max_points: int) -> np.ndarray:
    """Intervals per segment (m,) int64, checked: `InvalidInput` for a bad shape or
    resolution, `TooManyPoints` if the segments need more than `max_points` configurations."""
    array = _checked(segments, resolution)
    steps = intervals(array, resolution)
    needed = float((steps + 1).sum())
    if not math.isfinite(needed):
        raise InvalidInput(f"segments must be finite numbers and resolution {resolution} > 0")
    if needed > max_points:
        raise TooManyPoints(
            f"these {len(array)} segments need {int(needed)} configurations at resolution "
            f"{resolution} rad, more than the {max_points} one request may check: send fewer "
            "or shorter segments, or a coarser resolution"
        )
    return steps.astype(np.int64)


def interpolate(
    segments: np.ndarray, resolution: float, max_points: int = MAX_SEGMENT_POINTS
) -> SegmentPoints:
    """Points along every segment (m, 2, dof), at most `resolution` radians apart per joint;
    `TooManyPoints` if that would be more than `max_points` configurations."""
    array = _checked(segments, resolution)
    steps = intervals_within(array, resolution, max_points)
    counts = steps + 1
    segment = np.repeat(np.arange(len(array)), counts)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    index = np.arange(int(counts.sum())) - np.repeat(starts, counts)
    fraction = index / np.repeat(steps, counts)
    start, end = array[segment, 0], array[segment, 1]
    q = start + fraction[:, None] * (end - start)
    return SegmentPoints(q, segment, fraction, len(array))


def summarise(
    points: SegmentPoints, collision: np.ndarray
) -> tuple[np.ndarray, list[float | None]]:
    """(free (m,) bool, first colliding fraction per segment or None) from per-point answers."""
    hits = np.asarray(collision, dtype=bool)
    free = np.ones(points.count, dtype=bool)
    free[points.segment[hits]] = False
    first = np.full(points.count, np.inf)
    np.minimum.at(first, points.segment[hits], points.fraction[hits])
    return free, [None if math.isinf(f) else float(f) for f in first]
