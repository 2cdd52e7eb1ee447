"""Edge checks of `deepcollide-links` inside the compiled pass: interpolate, rake, exit early.

A planner's unit of work is an edge: is the straight joint-space segment q_start → q_end free
at a given resolution? The batch path (interpolate every point, answer every point, then
summarise) pays for every point and every network row even when the edge's first spread-out
point already collides. Here one compiled call walks every edge of a request:

- points are visited coarse to fine — the middle first, then the quarters, eighths, … and the
  start last (VAMP's "rake"): a colliding edge is usually found within its first few points;
- a point stops at the first pair whose clearance reaches the request's cut (the clearance a
  probability threshold means, `clearance_of_probability`): pairs the coverings settle first,
  then the networks of the ambiguous pairs, most likely colliding (lowest inner bound) first;
- the pair networks run inside the compiled code, one pair at a time in float32 — at a
  planner's handful of pairs a BLAS call's fixed cost outweighs its arithmetic.

With `earliest`, the points before a collision are checked in order afterwards, so the first
collision reported is the smallest colliding fraction, as the batch path reports. Every
decision is the batch path's (`FastLinks.compiled_clearance` at the same threshold): the
same tables, the same per-pair input rows (linkskernel.py) and the same weights
(tests/core/test_linkedges.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from deepcollide_core.linkskernel import (
    KernelTables,
    _bounds,
    _box_gap,
    _box_input,
    _frames_one,
    _input_width,
    _jit,
    _link_input,
    _sphere_input,
)

__all__ = ["EdgeWalk", "KernelNet", "KernelNets", "clearances", "walk_edges"]


class KernelNet(NamedTuple):
    """One pair network's serving weights for compiled code (float32, `fastlinks._FastNet`):
    x (in,) → relu(x·first + type_rows[a] (+ type_rows_b[b])) → hidden layers → clearance (m)."""

    first: np.ndarray  # (in, h): the geometry and size columns of the first layer
    type_rows: np.ndarray  # (T, h): first-layer bias per link type (a's type for link pairs)
    type_rows_b: np.ndarray  # (T, h): the second link type's rows (link pairs; zeros else)
    hidden: np.ndarray  # (D, h, h)
    hidden_bias: np.ndarray  # (D, h)
    out: np.ndarray  # (h,): the clearance output column, metres
    out_bias: float
    trained: bool  # an untrained network answers 0 m


class KernelNets(NamedTuple):
    box: KernelNet
    sphere: KernelNet
    link: KernelNet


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
def _net_value(
    net: KernelNet, x: np.ndarray, type_a: int, type_b: int, h1: np.ndarray, h2: np.ndarray
) -> float:
    """One pair network's clearance (metres) for input row x, link types a (and b ≥ 0)."""
    if not net.trained:
        return 0.0
    width = net.first.shape[1]
    for j in range(width):
        h1[j] = net.type_rows[type_a, j]
    if type_b >= 0:
        for j in range(width):
            h1[j] += net.type_rows_b[type_b, j]
    for i in range(x.shape[0]):
        xi = x[i]
        for j in range(width):
            h1[j] += xi * net.first[i, j]
    for j in range(width):
        h1[j] = max(h1[j], 0.0)
    a, b = h1, h2
    for d in range(net.hidden.shape[0]):
        for j in range(width):
            b[j] = net.hidden_bias[d, j]
        for i in range(width):
            ai = a[i]
            if ai != 0.0:
                for j in range(width):
                    b[j] += ai * net.hidden[d, i, j]
        for j in range(width):
            b[j] = max(b[j], 0.0)
        a, b = b, a
    total = np.float32(net.out_bias)
    for j in range(width):
        total += a[j] * net.out[j]
    return float(total)


@_jit
def _lowest(
    t: KernelTables,
    nets: KernelNets,
    q: np.ndarray,
    stop: float,
    relevant: float,
    max_distance: float,
    proven_offset: float,
    frames: np.ndarray,
    moving: np.ndarray,
    joint: np.ndarray,
    centres: np.ndarray,
    scratch: np.ndarray,
    found_kind: np.ndarray,
    found_pair: np.ndarray,
    found_ub: np.ndarray,
    row: np.ndarray,
    x: np.ndarray,
    h1: np.ndarray,
    h2: np.ndarray,
) -> float:
    """The clearance of configuration q (dof,) as the batch pass computes it (the minimum over
    its pairs, at most `max_distance`), or, as soon as one pair's value is ≤ `stop`, that
    value. Pairs whose outer coverings are provably farther than `relevant` are skipped: the
    answer is then exact wherever it is ≤ `relevant`, and above it otherwise — all a decision
    at cuts ≤ `relevant` needs. The other arguments are scratch, allocated once per call."""
    lowest = max_distance
    if lowest <= stop:
        return lowest
    _frames_one(
        q,
        t.parent,
        t.column,
        t.kind,
        t.parts,
        t.base,
        t.moving_global,
        t.base_global,
        frames,
        moving,
        joint,
    )
    for g in range(frames.shape[0]):  # centres (G + O, 3): the links', then the obstacles'
        f, local = frames[g], t.link_centre[g]
        for a in range(3):
            centres[g, a] = f[a, 0] * local[0] + f[a, 1] * local[1] + f[a, 2] * local[2] + f[a, 3]
    coverings = (t.outer_centres, t.outer_radii, t.inner_centres, t.inner_radii)
    obstacles = (t.obstacle_position, t.obstacle_rotation, t.obstacle_half, t.obstacle_radius)
    types = t.link_type
    links = frames.shape[0]
    proven = False
    count = 0
    for r in range(t.flat_pairs.shape[0]):  # every kind in one flat loop: the broadphase
        first, second = t.flat_pairs[r, 2], t.flat_pairs[r, 3]
        gap2 = (
            (centres[first, 0] - centres[second, 0]) ** 2
            + (centres[first, 1] - centres[second, 1]) ** 2
            + (centres[first, 2] - centres[second, 2]) ** 2
        )
        if gap2 >= t.flat_reach2[r]:
            continue
        kind, p = t.flat_pairs[r, 0], t.flat_pairs[r, 1]
        margin = t.box_margin if kind == 0 else t.ball_margin if kind == 1 else t.link_margin
        g, other = first, second if kind == 2 else second - links
        ub = np.inf
        if t.has_bounds:
            # The outer coverings lie within `outer_reach` of the link's centre, so the
            # centre's distance bounds the pair's lb from below: a far pair needs no more.
            if kind == 0:
                near = _box_gap(
                    centres[g], t.obstacle_rotation[other], centres[second], t.obstacle_half[other]
                )
            else:
                near = math.sqrt(gap2) - (t.obstacle_radius[other] if kind == 1 else 0.0)
            near -= t.outer_reach[g] + (t.outer_reach[other] if kind == 2 else 0.0)
            if near - margin[p] > relevant:
                continue
            type_b = types[other] if kind == 2 else 0
            frame_b = frames[other] if kind == 2 else frames[g]
            lb, ub = _bounds(
                frames[g], types[g], frame_b, type_b, other, kind, coverings, obstacles, scratch
            )
            value = np.inf
            if lb > 0.0:
                value = lb - margin[p]
            elif ub < 0.0:
                value = ub - proven_offset - margin[p]
                proven = True
            if value < np.inf:
                if value <= stop:
                    return value
                lowest = min(lowest, value)
                continue
        found_kind[count], found_pair[count], found_ub[count] = kind, p, ub
        count += 1
    if proven:  # a configuration proved colliding asks no network: its pairs answer their ub
        for r in range(count):
            kind, p = found_kind[r], found_pair[r]
            margin = t.box_margin if kind == 0 else t.ball_margin if kind == 1 else t.link_margin
            lowest = min(lowest, found_ub[r] - margin[p])
        return lowest
    for r in np.argsort(found_ub[:count]):
        kind, p = found_kind[r], found_pair[r]
        type_b = -1
        if kind == 0:
            net, margin = nets.box, t.box_margin
            g, o = t.box_pairs[p, 0], t.box_pairs[p, 1]
            type_a = types[g]
            width = _input_width(t.keypoints.shape[1], t.frequencies.shape[0], 0)
            _box_input(
                frames[g],
                t.keypoints[type_a],
                t.obstacle_rotation[o],
                t.obstacle_position[o],
                t.obstacle_half[o],
                t.obstacle_cube[o],
                t.frequencies,
                row,
            )
        elif kind == 1:
            net, margin = nets.sphere, t.ball_margin
            g, o = t.ball_pairs[p, 0], t.ball_pairs[p, 1]
            type_a = types[g]
            width = _input_width(t.keypoints.shape[1], t.sphere_frequencies.shape[0], 1)
            _sphere_input(
                frames[g], t.obstacle_position[o], t.obstacle_radius[o], t.sphere_frequencies, row
            )
        else:
            net, margin = nets.link, t.link_margin
            a, b = t.link_pairs[p, 0], t.link_pairs[p, 1]
            if types[a] > types[b]:
                a, b = b, a
            type_a, type_b = types[a], types[b]
            width = _input_width(t.keypoints.shape[1], t.frequencies.shape[0], 2)
            _link_input(
                frames[a],
                frames[b],
                t.keypoints[type_a],
                t.keypoints[type_b],
                t.frequencies,
                row,
            )
        for i in range(width):
            x[i] = row[i]
        value = _net_value(net, x[:width], type_a, type_b, h1, h2) - margin[p]
        if value <= stop:
            return value
        lowest = min(lowest, value)
    return lowest


@_jit
def _scratch(
    t: KernelTables, nets: KernelNets
) -> tuple[
    np.ndarray,
    np.ndarray,
    np.ndarray,
    np.ndarray,
    np.ndarray,
    np.ndarray,
    np.ndarray,
    np.ndarray,
    np.ndarray,
    np.ndarray,
    np.ndarray,
    np.ndarray,
]:
    """`_lowest`'s scratch arrays, allocated once per call."""
    links = t.link_type.shape[0]
    pairs = t.box_pairs.shape[0] + t.ball_pairs.shape[0] + t.link_pairs.shape[0]
    widest = max(
        _input_width(t.keypoints.shape[1], t.frequencies.shape[0], 0),
        _input_width(t.keypoints.shape[1], t.sphere_frequencies.shape[0], 1),
        _input_width(t.keypoints.shape[1], t.frequencies.shape[0], 2),
    )
    hidden = max(nets.box.first.shape[1], nets.sphere.first.shape[1], nets.link.first.shape[1])
    return (
        np.zeros((links, 4, 4)),
        np.zeros((t.parent.shape[0], 4, 4)),
        np.empty((4, 4)),
        np.concatenate((np.zeros((links, 3)), t.obstacle_position)),
        np.empty((2, max(t.outer_centres.shape[1], t.inner_centres.shape[1]), 3)),
        np.empty(pairs, dtype=np.int64),
        np.empty(pairs, dtype=np.int64),
        np.empty(pairs),
        np.empty(widest),
        np.empty(widest, dtype=np.float32),
        np.empty(hidden, dtype=np.float32),
        np.empty(hidden, dtype=np.float32),
    )


@_jit
def _clearances(
    t: KernelTables, nets: KernelNets, q: np.ndarray, max_distance: float, proven_offset: float
) -> np.ndarray:
    scratch = _scratch(t, nets)
    out = np.empty(q.shape[0])
    for i in range(q.shape[0]):
        out[i] = _lowest(t, nets, q[i], -np.inf, np.inf, max_distance, proven_offset, *scratch)
    return out


def clearances(
    tables: KernelTables,
    nets: KernelNets,
    q: np.ndarray,
    max_distance: float,
    proven_offset: float,
) -> np.ndarray:
    """Each configuration's clearance (n,) as the edge walk computes it (no early exit): the
    per-configuration pass that must equal the batch pass (tests/core/models/test_links.py)."""
    q64 = np.ascontiguousarray(np.asarray(q, dtype=np.float32), dtype=np.float64)
    return _clearances(tables, nets, q64, float(max_distance), float(proven_offset))


@_jit
def _walk(
    t: KernelTables,
    nets: KernelNets,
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
    scratch = _scratch(t, nets)
    dof = segments.shape[2]
    q = np.empty(dof)
    # Exit a point early only where that decides it: colliding, and below the band.
    stop = min(cut, np.nextafter(band_low, -np.inf))
    relevant = max(cut, band_high)  # above it a point is free and outside the band
    longest = int(steps.max()) + 1
    order = np.empty(longest, dtype=np.int64)
    visited = np.zeros(longest, dtype=np.bool_)
    hits = np.full(segments.shape[0], -1, dtype=np.int64)
    uncertain = np.empty((int(steps.sum() + steps.shape[0]), 2), dtype=np.int64)
    unsure = 0
    checked = 0
    for e in range(segments.shape[0]):
        n = steps[e]
        _rake(n, order)
        visited[: n + 1] = False
        start, end = segments[e, 0], segments[e, 1]
        for refine in range(2):
            # First pass: the rake over the whole edge; second (`earliest`, after a hit): the
            # points before the hit, in order, until one collides.
            if refine == 1 and (not earliest or hits[e] <= 0):
                break
            count = n + 1 if refine == 0 else hits[e]
            for position in range(count):
                k = order[position] if refine == 0 else position
                if visited[k]:
                    continue
                visited[k] = True
                fraction = k / n
                for j in range(dof):  # as segments.interpolate, then the float32 the model reads
                    q[j] = np.float32(start[j] + fraction * (end[j] - start[j]))
                value = _lowest(t, nets, q, stop, relevant, max_distance, proven_offset, *scratch)
                checked += 1
                if band_low <= value <= band_high:
                    uncertain[unsure, 0], uncertain[unsure, 1] = e, k
                    unsure += 1
                elif value <= cut:
                    hits[e] = k
                    break
    return hits, checked, uncertain[:unsure].copy()


def walk_edges(
    tables: KernelTables,
    nets: KernelNets,
    segments: np.ndarray,
    steps: np.ndarray,
    cut: float,
    band: tuple[float, float] | None,
    earliest: bool,
    max_distance: float,
    proven_offset: float,
) -> EdgeWalk:
    """Walk edges (m, 2, dof) of `steps` (m,) intervals each: a point collides when its
    clearance is ≤ `cut` metres, except inside `band` (clearances, verified mode), whose points
    are returned for an exact check instead."""
    low, high = band if band is not None else (math.inf, -math.inf)
    hits, checked, uncertain = _walk(
        tables,
        nets,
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
