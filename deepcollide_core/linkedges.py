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
from typing import Any

import numpy as np

from deepcollide_core.linkskernel import KernelNets, KernelTables, _chunk, _jit, _workspace

__all__ = ["REFINE_ROWS", "EdgeWalk", "walk_edges"]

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


@_jit
def _answer(
    t: KernelTables,
    nets: KernelNets,
    w: Any,
    segment: np.ndarray,
    n: int,
    picked: np.ndarray,
    count: int,
    batch: np.ndarray,
    lowest: np.ndarray,
    stop: float,
    relevant: float,
    max_distance: float,
    proven_offset: float,
) -> int:
    """Clearances of points picked[:count] of an edge of n intervals into lowest[:count]
    (`linkskernel._chunk`: the first settled at or below `stop`, or −1)."""
    start, end = segment[0], segment[1]
    for r in range(count):  # as segments.interpolate, then the float32 the model reads
        fraction = picked[r] / n
        for j in range(start.shape[0]):
            batch[r, j] = np.float32(start[j] + fraction * (end[j] - start[j]))
    return _chunk(
        t, nets, w, batch[:count], lowest[:count], stop, relevant, max_distance, proven_offset
    )


@_jit
def _walk(
    model: Any,
    segments: np.ndarray,
    steps: np.ndarray,
    cut: float,
    band_low: float,
    band_high: float,
    earliest: bool,
    max_distance: float,
    proven_offset: float,
) -> tuple[np.ndarray, int, np.ndarray]:
    """Every edge of a call: (hit per edge, points checked, uncertain (edge, index) pairs).

    A point is uncertain when its clearance lies in [band_low, band_high] (verified mode;
    an empty band otherwise), else colliding when its clearance is ≤ `cut`."""
    t, nets = model[0]
    w = _workspace(t, nets)
    # Stop a chunk early only where that decides a point: colliding, and below the band.
    stop = min(cut, np.nextafter(band_low, -np.inf))
    relevant = max(cut, band_high)  # above it a point is free and outside the band
    longest = int(steps.max()) + 1
    order = np.empty(longest, dtype=np.int64)
    visited = np.zeros(longest, dtype=np.bool_)
    batch = np.empty((longest, segments.shape[2]))
    lowest = np.empty(longest)
    picked = np.empty(longest, dtype=np.int64)
    hits = np.full(segments.shape[0], -1, dtype=np.int64)
    uncertain = np.empty((int(steps.sum() + steps.shape[0]), 2), dtype=np.int64)
    unsure = 0
    checked = 0
    for e in range(segments.shape[0]):
        n = steps[e]
        _rake(n, order)
        visited[: n + 1] = False
        position, size = 0, 1
        while position <= n and hits[e] < 0:  # the rake, in chunks of 1, 1, 2, 4, …
            count = min(size, n + 1 - position)
            picked[:count] = order[position : position + count]
            position += count
            size = size * 2 if position > 1 else 1
            first = _answer(
                t,
                nets,
                w,
                segments[e],
                n,
                picked,
                count,
                batch,
                lowest,
                stop,
                relevant,
                max_distance,
                proven_offset,
            )
            if first >= 0:  # settled colliding; the points before it were left unfinished
                checked += first + 1
                visited[picked[first]] = True
                hits[e] = picked[first]
                break
            checked += count
            for r in range(count):
                k, value = picked[r], lowest[r]
                visited[k] = True
                if band_low <= value <= band_high:
                    uncertain[unsure, 0], uncertain[unsure, 1] = e, k
                    unsure += 1
                elif value <= cut and (hits[e] < 0 or k < hits[e]):
                    hits[e] = k
        if not earliest or hits[e] <= 0:
            continue
        position, limit = 0, hits[e]
        while position < limit:  # the points before the hit in order, each chunk computed whole
            count = 0
            while count < REFINE_ROWS and position < limit:
                if not visited[position]:
                    picked[count] = position
                    count += 1
                position += 1
            if count == 0:
                break
            _answer(
                t,
                nets,
                w,
                segments[e],
                n,
                picked,
                count,
                batch,
                lowest,
                -np.inf,
                relevant,
                max_distance,
                proven_offset,
            )
            checked += count
            for r in range(count):
                k, value = picked[r], lowest[r]
                if band_low <= value <= band_high:
                    uncertain[unsure, 0], uncertain[unsure, 1] = e, k
                    unsure += 1
                elif value <= cut:
                    hits[e] = k
                    break
            if hits[e] < limit:
                break
    return hits, checked, uncertain[:unsure].copy()


def walk_edges(
    model: Any,
    segments: np.ndarray,
    steps: np.ndarray,
    cut: float,
    band: tuple[float, float] | None,
    earliest: bool,
    max_distance: float,
    proven_offset: float,
) -> EdgeWalk:
    """Walk edges (m, 2, dof) of `steps` (m,) intervals each under `model`
    (`linkskernel.compiled`): a point collides when its
    clearance is ≤ `cut` metres, except inside `band` (clearances, verified mode), whose points
    are returned for an exact check instead."""
    low, high = band if band is not None else (math.inf, -math.inf)
    hits, checked, uncertain = _walk(
        model,
        np.ascontiguousarray(segments, dtype=np.float64),
        np.ascontiguousarray(steps, dtype=np.int64),
        float(cut),
        float(low),
        float(high),
        bool(earliest),
        float(max_distance),
        float(proven_offset),
    )
    return EdgeWalk(hits, int(checked), uncertain)
