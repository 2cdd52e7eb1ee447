"""Edge checks of `deepcollide-links` inside the compiled pass: interpolate, rake, exit early.

A planner's unit of work is an edge: is the straight joint-space segment q_start → q_end free
at a given resolution? Answering every point of it in one batch pays for every point even
when the first spread-out point already collides. Here one compiled call walks every edge of
a request through the CPU pass (linkskernel.py):

- points are visited spread out first — the end (a planner's new state), the middle, the
  middles of the halves, quarters, … and the start (known valid) last (VAMP's "rake"), in
  chunks that double in size, so a colliding edge is usually found within its first points;
- a chunk stops at the first point whose coverings settle it at or below the request's cut
  (the clearance a probability threshold means, `clearance_of_probability`); the ambiguous
  pairs of a chunk's other points share one pass of each network.

With `earliest`, the points before a collision are then checked in order, so the first
collision reported is the smallest colliding fraction, as answering every point reports.
Every decision is that of answering every point with the same pass
(tests/core/models/test_links.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from deepcollide_core.linkskernel import CompiledModel, KernelNets, KernelTables, _chunk, _jit

__all__ = ["REFINE_ROWS", "EdgeWalk", "edge_intervals", "walk_edges"]

REFINE_ROWS = 8
"""Points per chunk when the points before a collision are checked in order (`earliest`)."""


@dataclass(frozen=True)
class EdgeWalk:
    """What the compiled walk found, per edge of a call."""

    hit: np.ndarray  # (m,) int64: index of the (first, with `earliest`) point called colliding
    # outside the uncertain band, −1 if none
    checked: int  # points the model answered
    uncertain: np.ndarray  # (U, 2) int64: (edge, point index) in the band, in visiting order


@_jit
def _intervals(segments: np.ndarray, resolution: float, max_points: int) -> np.ndarray:
    """`segments.intervals` of edges (m, 2, dof), compiled: per edge the largest joint step
    over `resolution`, rounded up, at least 1; empty where the edges would need more than
    `max_points` points or `resolution` is not a positive number."""
    steps = np.empty(segments.shape[0], dtype=np.int64)
    if not 0.0 < resolution < np.inf:
        return steps[:0]
    needed = 0.0
    for e in range(segments.shape[0]):
        span = 0.0
        for j in range(segments.shape[2]):
            span = max(span, abs(segments[e, 1, j] - segments[e, 0, j]))
        count = max(1.0, np.ceil(span / resolution - 1e-9))  # (math.ceil: an int64 in numba)
        needed += count + 1.0
        if not needed <= max_points:  # (NaN and inf fail too)
            return steps[:0]
        steps[e] = int(count)
    return steps


def edge_intervals(segments: np.ndarray, resolution: float, max_points: int) -> np.ndarray | None:
    """Intervals per edge (m,) int64 of finite edges (m, 2, dof), as `segments.intervals`
    counts them, in one compiled call instead of numpy's ten small-array operations; None
    where `segments.intervals_within` would refuse them."""
    steps = _intervals(segments, float(resolution), int(max_points))
    return steps if len(steps) == len(segments) else None


@_jit
def _rake(steps: int, order: np.ndarray) -> None:
    """Point indices 0..steps into `order`, spread out first: the end (a planner's new,
    unchecked state — OMPL's discrete validator checks it first too), then the middle, then
    the middles of the halves, quarters, … breadth first, and the start (known valid) last."""
    order[0] = steps
    count = 1
    intervals = np.empty((2 * steps + 1, 2), dtype=np.int64)  # each middle adds two
    intervals[0, 0], intervals[0, 1] = 0, steps
    head, tail = 0, 1
    while head < tail:
        low, high = intervals[head, 0], intervals[head, 1]
        head += 1
        if high - low < 2:
            continue
        middle = (low + high) // 2
        order[count] = middle
        count += 1
        intervals[tail, 0], intervals[tail, 1] = low, middle
        intervals[tail + 1, 0], intervals[tail + 1, 1] = middle, high
        tail += 2
    order[count] = 0


class _Cuts(NamedTuple):
    """A call's clearance thresholds (metres) and the pass's constants."""

    cut: float  # a point at or below it collides, outside the band
    band_low: float  # the uncertain band [band_low, band_high] (verified mode; else empty)
    band_high: float
    stop: float  # a chunk may stop at a point settled at or below it: colliding, below the band
    relevant: float  # above it a point is free and outside the band
    max_distance: float
    proven_offset: float


class _Walk(NamedTuple):
    """The walk's buffers, sized for the longest edge of a call."""

    order: np.ndarray  # (N,) rake order of the current edge
    visited: np.ndarray  # (N,) bool
    picked: np.ndarray  # (N,) point indices of the current chunk
    batch: np.ndarray  # (N, dof) their configurations
    lowest: np.ndarray  # (N,) their clearances
    uncertain: np.ndarray  # (U, 2) (edge, point index) in the band
    counts: np.ndarray  # (2,) uncertain points recorded, points checked


@_jit
def _visit(
    t: KernelTables,
    nets: KernelNets,
    w: Any,
    walk: _Walk,
    cuts: _Cuts,
    segments: np.ndarray,
    e: int,
    n: int,
    count: int,
    refining: bool,
    hit: int,
) -> int:
    """Answer points walk.picked[:count] of edge e (n intervals) and return its hit: the rake
    keeps the lowest colliding index seen; refining (points in order, each chunk computed
    whole) stops at the first. Band points are recorded as uncertain."""
    start, end = segments[e, 0], segments[e, 1]
    picked, lowest = walk.picked, walk.lowest
    for r in range(count):  # as segments.interpolate, then the float32 the model reads
        fraction = picked[r] / n
        for j in range(start.shape[0]):
            walk.batch[r, j] = np.float32(start[j] + fraction * (end[j] - start[j]))
    stop = -np.inf if refining else cuts.stop
    first = _chunk(
        t,
        nets,
        w,
        walk.batch[:count],
        lowest[:count],
        stop,
        cuts.relevant,
        cuts.max_distance,
        cuts.proven_offset,
    )
    if first >= 0:  # settled colliding; the points before it were left unfinished
        walk.counts[1] += first + 1
        walk.visited[picked[first]] = True
        return picked[first]
    walk.counts[1] += count
    for r in range(count):
        k, value = picked[r], lowest[r]
        walk.visited[k] = True
        if cuts.band_low <= value <= cuts.band_high:
            walk.uncertain[walk.counts[0], 0], walk.uncertain[walk.counts[0], 1] = e, k
            walk.counts[0] += 1
        elif value <= cuts.cut and (hit < 0 or k < hit):
            hit = k
            if refining:
                break
    return hit


@_jit
def _walk(
    model: Any,
    segments: np.ndarray,
    steps: np.ndarray,
    cut: float,
    band_low: float,
    band_high: float,
    max_distance: float,
    proven_offset: float,
    earliest: bool,
) -> tuple[np.ndarray, int, np.ndarray]:
    """Every edge of a call: (hit per edge, points checked, uncertain (edge, index) pairs)."""
    t, nets, w = model[0]
    # The cuts arrive as floats: a tuple argument is typed field by field on every call.
    stop = min(cut, np.nextafter(band_low, -np.inf))
    cuts = _Cuts(cut, band_low, band_high, stop, max(cut, band_high), max_distance, proven_offset)
    longest = int(steps.max()) + 1
    walk = _Walk(
        np.empty(longest, dtype=np.int64),
        np.zeros(longest, dtype=np.bool_),
        np.empty(longest, dtype=np.int64),
        np.empty((longest, segments.shape[2])),
        np.empty(longest),
        np.empty((int(steps.sum() + steps.shape[0]), 2), dtype=np.int64),
        np.zeros(2, dtype=np.int64),
    )
    hits = np.full(segments.shape[0], -1, dtype=np.int64)
    for e in range(segments.shape[0]):
        n = steps[e]
        _rake(n, walk.order)
        walk.visited[: n + 1] = False
        position, size = 0, 1
        while position <= n and hits[e] < 0:  # the rake, in chunks of 1, 1, 2, 4, …
            count = min(size, n + 1 - position)
            walk.picked[:count] = walk.order[position : position + count]
            position += count
            size = size * 2 if position > 1 else 1
            hits[e] = _visit(t, nets, w, walk, cuts, segments, e, n, count, False, hits[e])
        if not earliest or hits[e] <= 0:
            continue
        position, limit = 0, hits[e]
        while position < limit and hits[e] == limit:  # the points before the hit, in order
            count = 0
            while count < REFINE_ROWS and position < limit:
                if not walk.visited[position]:
                    walk.picked[count] = position
                    count += 1
                position += 1
            if count:
                hits[e] = _visit(t, nets, w, walk, cuts, segments, e, n, count, True, hits[e])
    unsure = walk.counts[0]
    return hits, walk.counts[1], walk.uncertain[:unsure].copy()


def walk_edges(
    model: CompiledModel,
    segments: np.ndarray,
    steps: np.ndarray,
    cut: float,
    band: tuple[float, float] | None,
    earliest: bool,
    max_distance: float,
    proven_offset: float,
) -> EdgeWalk:
    """Walk edges (m, 2, dof) of `steps` (m,) intervals each under `model`: a point collides
    when its clearance is ≤ `cut` metres, except inside `band` (clearances, verified mode),
    whose points are returned for an exact check instead."""
    low, high = band if band is not None else (math.inf, -math.inf)
    hits, checked, uncertain = _walk(
        model.holder(),
        np.ascontiguousarray(segments, dtype=np.float64),
        np.ascontiguousarray(steps, dtype=np.int64),
        float(cut),
        float(low),
        float(high),
        float(max_distance),
        float(proven_offset),
        bool(earliest),
    )
    return EdgeWalk(hits, int(checked), uncertain)
