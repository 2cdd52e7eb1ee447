"""The CPU path of `deepcollide-links`: one compiled pass instead of hundreds of tensor ops.

A call to the torch serving path (fastlinks.py) costs its ~400 tensor operations, about a
millisecond at a planner's batch sizes, and at large batches its mid-phase — every candidate
pair against both sphere coverings, as batched tensors — costs more than the networks. Here
the same model runs as one numba-compiled pass — forward kinematics (4×4 transforms), the
broadphase over the statically possible pairs, the sphere mid-phase, and the networks' input
features for the pairs it leaves ambiguous in configurations it did not prove colliding —
followed by the three networks' products on just those rows. A large batch is split across
threads. The answer is `FastLinks`' to float32 rounding (tests/core/models/test_links.py).

numba compiles on first use (cached on disk, `cache=True`); `available()` is False where it
cannot be imported, and `FastLinks` then keeps its torch path for every batch.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import torch

try:  # an accelerator: everything works without it, only slower at small batches
    from numba import njit
except ImportError:  # pragma: no cover - numba is a declared dependency
    njit = None  # type: ignore[assignment]

__all__ = [
    "PARALLEL_MIN_ROWS",
    "Ambiguous",
    "KernelTables",
    "available",
    "certain_and_ambiguous",
]


def available() -> bool:
    return njit is not None


class KernelTables(NamedTuple):
    """Every constant the compiled pass reads, as contiguous numpy arrays (float64 geometry);
    a named tuple, so compiled code takes it whole."""

    parent: np.ndarray  # (L,) int64: parent moving link, or -1 - robot for a robot's base
    column: np.ndarray  # (L,) int64: the joint angle that drives it, -1 if fixed
    kind: np.ndarray  # (L,) int64: 0 fixed, 1 revolute, 2 prismatic
    parts: np.ndarray  # (L, 4, 4, 4): transform = P0 + sin q·P1 + (1 − cos q)·P2 + q·P3
    base: np.ndarray  # (R, 4, 4)
    moving_global: np.ndarray  # (L,) int64: global link index of each moving link
    base_global: np.ndarray  # (R,) int64: global link index of each robot's base
    link_centre: np.ndarray  # (G, 3) bounding-sphere centres, link frames
    link_type: np.ndarray  # (G,) int64
    box_pairs: np.ndarray  # (Pb, 2) int64: (global link, obstacle)
    box_reach2: np.ndarray  # (Pb,)
    ball_pairs: np.ndarray
    ball_reach2: np.ndarray
    link_pairs: np.ndarray  # (Pl, 2) int64: (global link, global link)
    link_reach2: np.ndarray
    flat_pairs: np.ndarray  # (P, 4) int64, every pair above: kind (0 box, 1 sphere, 2 link),
    # index in its kind, global link, and the other end in [links (G); obstacles (O)]
    flat_reach2: np.ndarray  # (P,)
    box_margin: np.ndarray  # (Pb,) the pair's term margin (metres), subtracted from its answer
    ball_margin: np.ndarray
    link_margin: np.ndarray
    obstacle_position: np.ndarray  # (O, 3)
    obstacle_rotation: np.ndarray  # (O, 3, 3) obstacle → world
    obstacle_half: np.ndarray  # (O, 3)
    obstacle_radius: np.ndarray  # (O,)
    obstacle_cube: np.ndarray  # (O,) bool
    outer_centres: np.ndarray  # (T, K, 3)
    outer_radii: np.ndarray  # (T, K)
    inner_centres: np.ndarray
    inner_radii: np.ndarray
    outer_reach: np.ndarray  # (G,) how far each link's outer covering reaches from its centre
    has_bounds: bool
    keypoints: np.ndarray  # (T, P, 3)
    frequencies: np.ndarray  # (F,)
    sphere_frequencies: np.ndarray  # (F',)


def _jit(function: Any) -> Any:
    """Compile with numba (cached on disk) when it is there; plain Python otherwise."""
    return njit(cache=True, nogil=True)(function) if njit is not None else function


@_jit
def _transform(frame: np.ndarray, v: np.ndarray) -> np.ndarray:
    """R·v + t of a 4×4 transform (written out: slices of it are not contiguous)."""
    out = np.empty(3)
    for a in range(3):
        out[a] = frame[a, 0] * v[0] + frame[a, 1] * v[1] + frame[a, 2] * v[2] + frame[a, 3]
    return out


@_jit
def _untransform(rot: np.ndarray, origin: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rᵀ·(v − origin): a world point in the frame (rot (≥3, ≥3), origin (3,))."""
    d0, d1, d2 = v[0] - origin[0], v[1] - origin[1], v[2] - origin[2]
    out = np.empty(3)
    for a in range(3):
        out[a] = rot[0, a] * d0 + rot[1, a] * d1 + rot[2, a] * d2
    return out


@_jit
def _frames_one(
    q: np.ndarray,
    parent: np.ndarray,
    column: np.ndarray,
    kind: np.ndarray,
    parts: np.ndarray,
    base: np.ndarray,
    moving_global: np.ndarray,
    base_global: np.ndarray,
    out: np.ndarray,
    moving: np.ndarray,
    joint: np.ndarray,
) -> None:
    """World transforms of every link (bases included) of one configuration `q` (dof,) into
    `out` (G, 4, 4); `moving` (L, 4, 4) and `joint` (4, 4) are scratch. Written out as loops
    into preallocated arrays: numba's `@` on a 4×4 is a BLAS call, and with a temporary per
    joint it cost 18 µs per configuration (docs/PERFORMANCE.md)."""
    for r in range(base.shape[0]):
        out[base_global[r]] = base[r]
    for j in range(parent.shape[0]):
        s, c, t = 0.0, 0.0, 0.0
        if kind[j] == 1:
            angle = q[column[j]]
            s, c = math.sin(angle), 1.0 - math.cos(angle)
        elif kind[j] == 2:
            t = q[column[j]]
        for a in range(4):
            for b in range(4):
                joint[a, b] = (
                    parts[j, 0, a, b]
                    + s * parts[j, 1, a, b]
                    + c * parts[j, 2, a, b]
                    + t * parts[j, 3, a, b]
                )
        p = parent[j]
        frame = base[-1 - p] if p < 0 else moving[p]
        for a in range(4):
            for b in range(4):
                moving[j, a, b] = (
                    frame[a, 0] * joint[0, b]
                    + frame[a, 1] * joint[1, b]
                    + frame[a, 2] * joint[2, b]
                    + frame[a, 3] * joint[3, b]
                )
        out[moving_global[j]] = moving[j]


@_jit
def _frames(
    q: np.ndarray,
    parent: np.ndarray,
    column: np.ndarray,
    kind: np.ndarray,
    parts: np.ndarray,
    base: np.ndarray,
    moving_global: np.ndarray,
    base_global: np.ndarray,
    links: int,
) -> np.ndarray:
    """(n, G, 4, 4) world transforms of every link of each configuration (`_frames_one`)."""
    n = q.shape[0]
    out = np.zeros((n, links, 4, 4))
    moving = np.zeros((parent.shape[0], 4, 4))
    joint = np.empty((4, 4))
    for i in range(n):
        _frames_one(
            q[i],
            parent,
            column,
            kind,
            parts,
            base,
            moving_global,
            base_global,
            out[i],
            moving,
            joint,
        )
    return out


@_jit
def _place(frame: np.ndarray, local: np.ndarray, out: np.ndarray) -> None:
    """Points (K, 3) of a link frame in the world, one R·p + t per row, into `out` (no
    allocation: this runs for every candidate pair)."""
    for k in range(local.shape[0]):
        for a in range(3):
            out[k, a] = (
                frame[a, 0] * local[k, 0]
                + frame[a, 1] * local[k, 1]
                + frame[a, 2] * local[k, 2]
                + frame[a, 3]
            )


@_jit
def _box_gap(point: np.ndarray, rot: np.ndarray, centre: np.ndarray, half: np.ndarray) -> float:
    """Signed distance of a world point to an oriented box (geometry.distances)."""
    outside, inside = 0.0, -1e9
    for a in range(3):
        local = (
            rot[0, a] * (point[0] - centre[0])
            + rot[1, a] * (point[1] - centre[1])
            + rot[2, a] * (point[2] - centre[2])
        )
        excess = abs(local) - half[a]
        outside += max(excess, 0.0) ** 2
        inside = max(inside, excess)
    return math.sqrt(outside) + min(inside, 0.0)


@_jit
def _distance(a: np.ndarray, b: np.ndarray) -> float:
    return math.sqrt((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2 + (a[2] - b[2]) ** 2)


@_jit
def _bounds(
    frame_a: np.ndarray,
    ta: int,
    frame_b: np.ndarray,
    tb: int,
    other: int,
    kind: int,
    tables: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    obstacles: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    scratch: np.ndarray,
) -> tuple[float, float]:
    """(lb, ub) of one pair: outer and inner coverings' signed distance (models/midphase.py).
    kind 0: link–box, 1: link–sphere (obstacle `other`), 2: link–link (frame_b, type tb).
    A pair the outer covering proves free (lb > 0) gets ub = +inf: nothing reads it then.
    `scratch` (2, K, 3) holds the placed spheres."""
    pos, rot, half, radius = obstacles
    outer_c, outer_r, inner_c, inner_r = tables
    lb, ub = np.inf, np.inf
    for which in range(2):
        centres = outer_c if which == 0 else inner_c
        radii = outer_r if which == 0 else inner_r
        count = centres.shape[1]
        spheres_a, spheres_b = scratch[0, :count], scratch[1, :count]
        _place(frame_a, centres[ta], spheres_a)
        best = 1e9
        if kind == 2:
            _place(frame_b, centres[tb], spheres_b)
            for k in range(spheres_a.shape[0]):
                for m in range(spheres_b.shape[0]):
                    gap = _distance(spheres_a[k], spheres_b[m]) - radii[ta, k] - radii[tb, m]
                    best = min(best, gap)
        else:
            for k in range(spheres_a.shape[0]):
                if kind == 0:
                    gap = _box_gap(spheres_a[k], rot[other], pos[other], half[other])
                else:
                    gap = _distance(spheres_a[k], pos[other]) - radius[other]
                best = min(best, gap - radii[ta, k])
        if which == 0:
            lb = best
            if lb > 0.0:
                break
        else:
            ub = best
    return lb, ub


@_jit
def _sweep(
    frames: np.ndarray,
    centres: np.ndarray,
    types: np.ndarray,
    pairs: np.ndarray,
    reach2: np.ndarray,
    margin: np.ndarray,
    kind: int,
    has_bounds: bool,
    tables: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    obstacles: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    certain: np.ndarray,
    proven: np.ndarray,
    proven_offset: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Candidates of one pair kind (0 box, 1 sphere, 2 link) among the static pairs, with
    `centres` (n, G, 3) the links' world bounding-sphere centres: settle what the mid-phase
    can in `certain` (in place, min, less the pair's `margin`; a penetrating pair's ub less
    `proven_offset` too), mark in `proven` the configurations with a penetrating pair;
    return the (row, pair) of the ambiguous ones and their ub (+inf without coverings)."""
    n = frames.shape[0]
    positions = obstacles[0]
    found = np.empty((n * pairs.shape[0], 2), dtype=np.int64)
    upper = np.empty(n * pairs.shape[0])
    scratch = np.empty((2, max(tables[0].shape[1], tables[2].shape[1]), 3))
    count = 0
    for i in range(n):
        for p in range(pairs.shape[0]):
            g, other = pairs[p, 0], pairs[p, 1]
            target = centres[i, other] if kind == 2 else positions[other]
            c = centres[i, g]
            gap2 = (c[0] - target[0]) ** 2 + (c[1] - target[1]) ** 2 + (c[2] - target[2]) ** 2
            if gap2 >= reach2[p]:
                continue
            ub = np.inf
            if has_bounds:
                tb = types[other] if kind == 2 else 0
                frame_b = frames[i, other] if kind == 2 else frames[i, g]
                lb, ub = _bounds(
                    frames[i, g], types[g], frame_b, tb, other, kind, tables, obstacles, scratch
                )
                if lb > 0.0:
                    certain[i] = min(certain[i], lb - margin[p])
                    continue
                if ub < 0.0:
                    certain[i] = min(certain[i], ub - proven_offset - margin[p])
                    proven[i] = True
                    continue
            found[count, 0] = i
            found[count, 1] = p
            upper[count] = ub
            count += 1
    return found[:count], upper[:count]


@_jit
def _centres(frames: np.ndarray, local: np.ndarray) -> np.ndarray:
    """World bounding-sphere centres (n, G, 3) of every link."""
    out = np.empty((frames.shape[0], frames.shape[1], 3))
    for i in range(frames.shape[0]):
        for g in range(frames.shape[1]):
            for a in range(3):
                out[i, g, a] = (
                    frames[i, g, a, 0] * local[g, 0]
                    + frames[i, g, a, 1] * local[g, 1]
                    + frames[i, g, a, 2] * local[g, 2]
                    + frames[i, g, a, 3]
                )
    return out


@_jit
def _fourier(values: np.ndarray, frequencies: np.ndarray, out: np.ndarray, start: int) -> int:
    """Write [x, sin(f·x) for x, f, cos(f·x) for x, f] of `values` (d,) into out[start:]."""
    d, f = values.shape[0], frequencies.shape[0]
    for a in range(d):
        out[start + a] = values[a]
        for b in range(f):
            angle = values[a] * frequencies[b]
            out[start + d + a * f + b] = math.sin(angle)
            out[start + d + d * f + a * f + b] = math.cos(angle)
    return start + d * (1 + 2 * f)


@_jit
def _canonical(points: np.ndarray, cube: bool) -> np.ndarray:
    """models.links.canonical_box_frame for one sample's points (P, 3)."""
    first = points[0]
    sign = np.where(first < 0.0, -1.0, 1.0)
    if not cube:
        sign[2] = sign[0] * sign[1]
    flipped = points * sign
    order = np.arange(3)
    if cube:
        order = np.argsort(-flipped[0], kind="mergesort")
    permuted = flipped[:, order]
    inversions = int(order[0] > order[1]) + int(order[0] > order[2]) + int(order[1] > order[2])
    determinant = sign[0] * sign[1] * sign[2] * (-1.0 if inversions % 2 == 1 else 1.0)
    permuted[:, 2] *= determinant
    return permuted


@_jit
def _box_input(
    frame: np.ndarray,
    keypoints: np.ndarray,
    rot: np.ndarray,
    pos: np.ndarray,
    half: np.ndarray,
    cube: bool,
    frequencies: np.ndarray,
    row: np.ndarray,
) -> None:
    """One link–box pair's network input into `row`: the link's keypoints (P, 3) in the box's
    canonical frame, Fourier-encoded, then the half extents."""
    points = keypoints.shape[0]
    local = np.empty((points, 3))
    for k in range(points):
        local[k] = _untransform(rot, pos, _transform(frame, keypoints[k]))
    at = _fourier(_canonical(local, cube).ravel(), frequencies, row, 0)
    row[at : at + 3] = half


@_jit
def _sphere_input(
    frame: np.ndarray, pos: np.ndarray, radius: float, frequencies: np.ndarray, row: np.ndarray
) -> None:
    """One link–sphere pair's network input into `row`: the centre in the link's frame,
    Fourier-encoded, then the radius."""
    centre = _untransform(frame, frame[:3, 3].copy(), pos)
    at = _fourier(centre, frequencies, row, 0)
    row[at] = radius


@_jit
def _link_input(
    fa: np.ndarray,
    fb: np.ndarray,
    keypoints_a: np.ndarray,
    keypoints_b: np.ndarray,
    frequencies: np.ndarray,
    row: np.ndarray,
) -> None:
    """One link–link pair's network input into `row` (a: the lower link type): b's keypoints
    in a's frame, then a's in b's, Fourier-encoded."""
    points = keypoints_a.shape[0]
    values = np.empty(6 * points)
    for k in range(points):
        wb = _transform(fb, keypoints_b[k])
        wa = _transform(fa, keypoints_a[k])
        values[3 * k : 3 * k + 3] = _untransform(fa, fa[:3, 3].copy(), wb)
        values[3 * points + 3 * k : 3 * points + 3 * k + 3] = _untransform(fb, fb[:3, 3].copy(), wa)
    _fourier(values, frequencies, row, 0)


def input_width(points: int, frequencies: int, kind: int) -> int:
    """Columns of a network's input row (kind 0 box, 1 sphere, 2 link), before the one-hot
    link types (which serving folds into a gathered first-layer bias)."""
    geometry = (3 * points, 3, 6 * points)[kind]
    return geometry * (1 + 2 * frequencies) + (3, 1, 0)[kind]


_input_width = _jit(input_width)


@_jit
def _obstacle_features(
    frames: np.ndarray,
    found: np.ndarray,
    pairs: np.ndarray,
    types: np.ndarray,
    keypoints: np.ndarray,
    frequencies: np.ndarray,
    pos: np.ndarray,
    rot: np.ndarray,
    half: np.ndarray,
    radius: np.ndarray,
    cube: np.ndarray,
    box: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """Rows of a box (or sphere) network's input for the ambiguous pairs; their link types."""
    m = found.shape[0]
    width = _input_width(keypoints.shape[1], frequencies.shape[0], 0 if box else 1)
    x = np.empty((m, width), dtype=np.float32)
    kinds = np.empty(m, dtype=np.int64)
    row = np.empty(width)
    for r in range(m):
        i, p = found[r, 0], found[r, 1]
        g, o = pairs[p, 0], pairs[p, 1]
        kinds[r] = types[g]
        if box:
            _box_input(
                frames[i, g],
                keypoints[types[g]],
                rot[o],
                pos[o],
                half[o],
                cube[o],
                frequencies,
                row,
            )
        else:
            _sphere_input(frames[i, g], pos[o], radius[o], frequencies, row)
        x[r] = row
    return x, kinds


@_jit
def _link_features(
    frames: np.ndarray,
    found: np.ndarray,
    pairs: np.ndarray,
    types: np.ndarray,
    keypoints: np.ndarray,
    frequencies: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Rows of the link–link network's input (lower link type first); both types."""
    m = found.shape[0]
    width = _input_width(keypoints.shape[1], frequencies.shape[0], 2)
    x = np.empty((m, width), dtype=np.float32)
    kinds = np.empty((m, 2), dtype=np.int64)
    row = np.empty(width)
    for r in range(m):
        i, p = found[r, 0], found[r, 1]
        a, b = pairs[p, 0], pairs[p, 1]
        if types[a] > types[b]:
            a, b = b, a
        kinds[r, 0], kinds[r, 1] = types[a], types[b]
        _link_input(
            frames[i, a], frames[i, b], keypoints[types[a]], keypoints[types[b]], frequencies, row
        )
        x[r] = row
    return x, kinds


@dataclass(frozen=True)
class Ambiguous:
    """One network's ambiguous pairs: input rows, link type(s), and their configurations."""

    x: torch.Tensor
    types: torch.Tensor  # (m,) or (m, 2) for link pairs
    rows: torch.Tensor
    margin: torch.Tensor  # (m,) float32, the pairs' term margins (metres)


PARALLEL_MIN_ROWS = 256
"""Configurations per thread below which a batch is not split: handing a part to a thread
costs tens of µs, which a planner's handful of configurations never earns back."""

_POOL: list[ThreadPoolExecutor] = []
os.register_at_fork(after_in_child=_POOL.clear)  # a forked child (an RQ job) has no threads


def _pool() -> ThreadPoolExecutor:
    """The threads batches are split across (created on first use, one per core)."""
    if not _POOL:
        _POOL.append(ThreadPoolExecutor(os.cpu_count() or 1, thread_name_prefix="linkskernel"))
    return _POOL[0]


_Found = dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]
"""Per network: input rows, link type(s), configurations and term margins of its pairs."""


def certain_and_ambiguous(
    tables: KernelTables,
    q: np.ndarray,
    max_distance: float,
    proven_offset: float,
    threads: int = 1,
) -> tuple[torch.Tensor, dict[str, Ambiguous]]:
    """The mid-phase's clearance per configuration (n,) and each network's ambiguous pairs
    (a pair proved penetrating answers its ub less `proven_offset`,
    models.links.settled_values); a large batch is split across up to `threads` threads
    (the compiled code releases the GIL)."""
    q64 = np.ascontiguousarray(q, dtype=np.float64)
    parts = max(1, min(threads, len(q64) // PARALLEL_MIN_ROWS))
    if parts == 1:
        certain, found = _one_pass(tables, q64, max_distance, proven_offset)
    else:
        chunks = np.array_split(q64, parts)
        done = list(
            _pool().map(lambda part: _one_pass(tables, part, max_distance, proven_offset), chunks)
        )
        offsets = np.cumsum([0] + [len(chunk) for chunk in chunks])
        certain = np.concatenate([part[0] for part in done])
        found = {
            name: (
                np.concatenate([part[1][name][0] for part in done]),
                np.concatenate([part[1][name][1] for part in done]),
                np.concatenate(
                    [p[1][name][2] + at for p, at in zip(done, offsets[:-1], strict=True)]
                ),
                np.concatenate([part[1][name][3] for part in done]),
            )
            for name in done[0][1]
        }
    ambiguous = {
        name: Ambiguous(*(torch.from_numpy(array) for array in arrays))
        for name, arrays in found.items()
    }
    return torch.from_numpy(certain.astype(np.float32)), ambiguous


def _one_pass(
    tables: KernelTables, q64: np.ndarray, max_distance: float, proven_offset: float
) -> tuple[np.ndarray, _Found]:
    """`certain_and_ambiguous` of one part of a batch, as numpy arrays."""
    t = tables
    frames = _frames(
        q64,
        t.parent,
        t.column,
        t.kind,
        t.parts,
        t.base,
        t.moving_global,
        t.base_global,
        t.link_type.shape[0],
    )
    certain = np.full(q64.shape[0], max_distance)
    proven = np.zeros(q64.shape[0], dtype=np.bool_)
    centres = _centres(frames, t.link_centre)
    coverings = (t.outer_centres, t.outer_radii, t.inner_centres, t.inner_radii)
    obstacles = (t.obstacle_position, t.obstacle_rotation, t.obstacle_half, t.obstacle_radius)
    sweeps = {
        "box": (t.box_pairs, t.box_reach2, t.box_margin, 0),
        "sphere": (t.ball_pairs, t.ball_reach2, t.ball_margin, 1),
        "link": (t.link_pairs, t.link_reach2, t.link_margin, 2),
    }
    swept = {
        name: _sweep(
            frames,
            centres,
            t.link_type,
            pairs,
            reach2,
            margin,
            kind,
            t.has_bounds,
            coverings,
            obstacles,
            certain,
            proven,
            proven_offset,
        )
        for name, (pairs, reach2, margin, kind) in sweeps.items()
    }
    found: _Found = {}
    for name, (candidates, upper) in swept.items():
        # A configuration proven colliding asks no network: its ambiguous pairs answer their
        # ub, less their margin, as in models.links.LinksHead.pair_values.
        skipped = proven[candidates[:, 0]]
        margins = sweeps[name][2][candidates[:, 1]]
        np.minimum.at(certain, candidates[skipped, 0], upper[skipped] - margins[skipped])
        pairs_found = candidates[~skipped]
        if name == "link":
            x, kinds = _link_features(
                frames, pairs_found, t.link_pairs, t.link_type, t.keypoints, t.frequencies
            )
        else:
            box = name == "box"
            pairs = t.box_pairs if box else t.ball_pairs
            freqs = t.frequencies if box else t.sphere_frequencies
            x, kinds = _obstacle_features(
                frames,
                pairs_found,
                pairs,
                t.link_type,
                t.keypoints,
                freqs,
                *obstacles,
                t.obstacle_cube,
                box,
            )
        margin = margins[~skipped].astype(np.float32)
        found[name] = (x, kinds, pairs_found[:, 0].copy(), margin)
    return certain, found
