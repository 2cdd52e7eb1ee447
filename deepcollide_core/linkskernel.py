"""The CPU pass of `deepcollide-links`: one compiled routine, from joint angles to clearance.

A call to the torch path (fastlinks.py) costs its ~400 tensor operations, about a millisecond
at a planner's batch sizes. Here the same model runs as one numba-compiled pass per chunk of
configurations: forward kinematics (4×4 transforms), the broadphase over the statically
possible pairs (one flat loop), the sphere mid-phase, and, for the pairs it leaves ambiguous
in configurations it did not prove colliding, the networks' input rows and the networks
themselves — float32 products of the serving weights, a chunk's rows at a time so that each
weight is read once per chunk. This one pass serves every CPU batch, certifies the safety
levels (the pipeline scores through the module that serves) and walks planners' edges
(linkedges.py); a large batch is split across threads. It is `FastLinks.clearance` (torch)
within 1e-5 m (tests/core/models/test_links.py).

numba compiles on first use (cached on disk, `cache=True`); `available()` is False where it
cannot be imported, and `FastLinks` then keeps its torch path for every batch. numba keys a
cached function on its own file only: after editing this file, delete the `linkedges.*.nbi`
and `linkedges.*.nbc` files in `deepcollide_core/__pycache__/`, or the edge walk keeps running
the old code of the functions it calls from here (an installed release is not affected: every
file is new).
"""

from __future__ import annotations

import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Any, NamedTuple

import numpy as np

try:  # an accelerator: everything works without it, only slower at small batches
    from numba import njit, typed
except ImportError:  # pragma: no cover - numba is a declared dependency
    njit = typed = None  # type: ignore[assignment]

__all__ = [
    "CHUNK_ROWS",
    "KINDS",
    "CompiledModel",
    "NET_ROWS",
    "PARALLEL_MIN_ROWS",
    "KernelNet",
    "KernelNets",
    "KernelTables",
    "available",
    "clearances",
    "compiled",
    "input_width",
    "probabilities",
    "unused_net",
    "within",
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
    sphere_pairs: np.ndarray
    sphere_reach2: np.ndarray
    link_pairs: np.ndarray  # (Pl, 2) int64: (global link, global link)
    link_reach2: np.ndarray
    object_pairs: np.ndarray  # (Po, 2) int64: (global link, obstacle): meshes and clouds
    part_centre: np.ndarray  # (S, 3) the objects' parts' spheres (linkpairs)
    part_radius: np.ndarray  # (S,)
    part_box_rotation: np.ndarray  # (S, 3, 3) the parts' boxes, box → world
    part_box_centre: np.ndarray  # (S, 3)
    part_box_half: np.ndarray  # (S, 3)
    flat_pairs: np.ndarray  # (P, 4) int64, every pair above: kind (0 box, 1 sphere, 2 link,
    # 3 object), index in its kind, global link, the other end in [links (G); obstacles (O);
    # parts (S)]: an object pair has an entry per part that can meet its link
    flat_reach2: np.ndarray  # (P,)
    flat_margin: np.ndarray  # (P,) each entry's pair's term margin (metres), less its answer
    obstacle_position: np.ndarray  # (O, 3)
    obstacle_rotation: np.ndarray  # (O, 3, 3) obstacle → world
    obstacle_half: np.ndarray  # (O, 3)
    obstacle_radius: np.ndarray  # (O,) a sphere's radius, an object's bounding radius
    obstacle_cube: np.ndarray  # (O,) bool
    obstacle_shape: np.ndarray  # (O,) int64: an object's shape (its one-hot input), −1 else
    shapes: int  # object shapes in the scene
    outer_centres: np.ndarray  # (T, K, 3)
    outer_radii: np.ndarray  # (T, K)
    inner_centres: np.ndarray
    inner_radii: np.ndarray
    outer_reach: np.ndarray  # (G,) how far each link's outer covering reaches from its centre
    has_bounds: bool
    keypoints: np.ndarray  # (T, P, 3)
    frequencies: np.ndarray  # (F,)
    sphere_frequencies: np.ndarray  # (F',)


class KernelNet(NamedTuple):
    """One pair network's serving weights for compiled code (float32, `fastlinks._FastNet`):
    x (in,) → relu(x·first + type_rows[a] (+ type_rows_b[b])) → hidden layers → clearance (m)."""

    first: np.ndarray  # (in, h): the geometry and size columns of the first layer
    type_rows: np.ndarray  # (T, h): first-layer bias per link type (a's type for link pairs)
    type_rows_b: np.ndarray  # (T, h): the second link type's rows (link pairs; (0, h) else)
    hidden: np.ndarray  # (D, h, h)
    hidden_bias: np.ndarray  # (D, h)
    out: np.ndarray  # (h,): the clearance output column, metres
    out_bias: float
    trained: bool  # an untrained network answers 0 m


class KernelNets(NamedTuple):
    box: KernelNet
    sphere: KernelNet
    link: KernelNet
    object: KernelNet


def unused_net(types: int) -> KernelNet:
    """The network of a kind the scene has no pairs of (the object network without a mesh or
    a cloud): never asked, it would answer 0 m."""
    f32 = np.float32
    return KernelNet(
        first=np.zeros((1, 1), f32),
        type_rows=np.zeros((types, 1), f32),
        type_rows_b=np.zeros((0, 1), f32),
        hidden=np.zeros((0, 1, 1), f32),
        hidden_bias=np.zeros((0, 1), f32),
        out=np.zeros(1, f32),
        out_bias=0.0,
        trained=False,
    )


def _jit(function: Any) -> Any:
    """Compile with numba (cached on disk) when it is there; plain Python otherwise."""
    return njit(cache=True, nogil=True)(function) if njit is not None else function


def _inline(function: Any) -> Any:
    """`_jit`, inlined into its callers in numba's IR."""
    return njit(cache=True, nogil=True, inline="always")(function) if njit is not None else function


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


@_inline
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
        for a in range(4):
            for b in range(4):
                out[base_global[r], a, b] = base[r, a, b]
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
        frame = base if p < 0 else moving  # (no view: each is a reference taken and released)
        f = -1 - p if p < 0 else p
        for a in range(4):
            for b in range(4):
                value = (
                    frame[f, a, 0] * joint[0, b]
                    + frame[f, a, 1] * joint[1, b]
                    + frame[f, a, 2] * joint[2, b]
                    + frame[f, a, 3] * joint[3, b]
                )
                moving[j, a, b] = value
                out[moving_global[j], a, b] = value


@_inline
def _place(
    frames: np.ndarray, g: int, local: np.ndarray, ta: int, out: np.ndarray, slot: int
) -> None:
    """Spheres local[ta] (K, 3) of link g (frames (G, 4, 4)) in the world, one R·p + t per
    row, into out[slot] (K, 3). Helpers index whole arrays instead of taking slices: every
    slice is a view whose reference is taken and released (two atomic operations), and at
    one per sphere that was a third of a configuration's time."""
    for k in range(local.shape[1]):
        for a in range(3):
            out[slot, k, a] = (
                frames[g, a, 0] * local[ta, k, 0]
                + frames[g, a, 1] * local[ta, k, 1]
                + frames[g, a, 2] * local[ta, k, 2]
                + frames[g, a, 3]
            )


@_inline
def _box_gap(
    x: float, y: float, z: float, rot: np.ndarray, centre: np.ndarray, half: np.ndarray, o: int
) -> float:
    """Signed distance of world point (x, y, z) to box o (rot (·, 3, 3) box → world, centre
    (·, 3), half extents (·, 3); geometry.distances)."""
    dx, dy, dz = x - centre[o, 0], y - centre[o, 1], z - centre[o, 2]
    outside, inside = 0.0, -1e9
    for a in range(3):
        local = rot[o, 0, a] * dx + rot[o, 1, a] * dy + rot[o, 2, a] * dz
        excess = abs(local) - half[o, a]
        outside += max(excess, 0.0) ** 2
        inside = max(inside, excess)
    return math.sqrt(outside) + min(inside, 0.0)


@_inline
def _distance(x: float, y: float, z: float, points: np.ndarray, i: int) -> float:
    """Distance of (x, y, z) to points[i]."""
    return math.sqrt((x - points[i, 0]) ** 2 + (y - points[i, 1]) ** 2 + (z - points[i, 2]) ** 2)


@_inline
def _bounds(
    frames: np.ndarray,
    g: int,
    ta: int,
    h: int,
    tb: int,
    other: int,
    kind: int,
    tables: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    obstacles: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    scratch: np.ndarray,
) -> tuple[float, float]:
    """(lb, ub) of one pair: outer and inner coverings' signed distance (models/midphase.py).
    kind 0: link g (type ta)–box, 1: link–sphere (obstacle `other`), 2: link–link (link h,
    type tb). A pair the outer covering proves free (lb > 0) gets ub = +inf: nothing reads it
    then. `scratch` (2, K, 3) holds the placed spheres."""
    pos, rot, half, radius = obstacles
    outer_c, outer_r, inner_c, inner_r = tables
    lb, ub = np.inf, np.inf
    for which in range(2):
        centres = outer_c if which == 0 else inner_c
        radii = outer_r if which == 0 else inner_r
        count = centres.shape[1]
        _place(frames, g, centres, ta, scratch, 0)
        best = 1e9
        if kind == 2:
            _place(frames, h, centres, tb, scratch, 1)
            for k in range(count):
                x, y, z = scratch[0, k, 0], scratch[0, k, 1], scratch[0, k, 2]
                for m in range(count):
                    gap = math.sqrt(
                        (x - scratch[1, m, 0]) ** 2
                        + (y - scratch[1, m, 1]) ** 2
                        + (z - scratch[1, m, 2]) ** 2
                    )
                    best = min(best, gap - radii[ta, k] - radii[tb, m])
        else:
            for k in range(count):
                x, y, z = scratch[0, k, 0], scratch[0, k, 1], scratch[0, k, 2]
                if kind == 0:
                    gap = _box_gap(x, y, z, rot, pos, half, other)
                else:
                    gap = _distance(x, y, z, pos, other) - radius[other]
                best = min(best, gap - radii[ta, k])
        if which == 0:
            lb = best
            if lb > 0.0:
                break
        else:
            ub = best
    return lb, ub


@_inline
def _part_bound(
    frames: np.ndarray,
    g: int,
    ta: int,
    part: int,
    outer: tuple[np.ndarray, np.ndarray],
    parts: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    scratch: np.ndarray,
) -> float:
    """Link g's (type ta) outer covering's distance to one part of an object: the larger of
    its box's and its sphere's, as `models.midphase.SphereBounds.objects`."""
    outer_c, outer_r = outer
    box_rotation, box_centre, box_half, centre, radius = parts
    _place(frames, g, outer_c, ta, scratch, 0)
    box, ball = np.inf, np.inf
    for k in range(outer_c.shape[1]):
        x, y, z = scratch[0, k, 0], scratch[0, k, 1], scratch[0, k, 2]
        r = outer_r[ta, k]
        box = min(box, _box_gap(x, y, z, box_rotation, box_centre, box_half, part) - r)
        ball = min(ball, _distance(x, y, z, centre, part) - r - radius[part])
    return max(box, ball)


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
def _keypoints_in(
    frame: np.ndarray, keypoints: np.ndarray, rot: np.ndarray, pos: np.ndarray
) -> np.ndarray:
    """A link's keypoints (P, 3), placed by its world transform `frame`, in the frame of an
    obstacle (rot (3, 3) obstacle → world, pos (3,))."""
    local = np.empty((keypoints.shape[0], 3))
    for k in range(keypoints.shape[0]):
        local[k] = _untransform(rot, pos, _transform(frame, keypoints[k]))
    return local


@_jit
def _box_input(
    local: np.ndarray, half: np.ndarray, cube: bool, frequencies: np.ndarray, row: np.ndarray
) -> None:
    """One link–box pair's network input into `row`: the link's keypoints in the box's frame
    (`_keypoints_in`) turned into its canonical frame, Fourier-encoded, then the half extents."""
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
def _object_input(
    local: np.ndarray, shape: int, shapes: int, frequencies: np.ndarray, row: np.ndarray
) -> None:
    """One link–object pair's network input into `row`: the link's keypoints in the object's
    frame (`_keypoints_in`), Fourier-encoded, then the object's one-hot shape."""
    at = _fourier(local.ravel(), frequencies, row, 0)
    row[at : at + shapes] = 0.0
    row[at + shape] = 1.0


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


def input_width(points: int, frequencies: int, kind: int, shapes: int) -> int:
    """Columns of a network's input row (kind 0 box, 1 sphere, 2 link, 3 object among
    `shapes`), before the one-hot link types (which serving folds into a gathered first-layer
    bias)."""
    geometry = (3 * points, 3, 6 * points, 3 * points)[kind]
    return geometry * (1 + 2 * frequencies) + (3, 1, 0, shapes)[kind]


_input_width = _jit(input_width)


KINDS = 4
"""Kinds of pair, each with its network: box, sphere, link, object (a mesh or a cloud)."""
CHUNK_ROWS = 64
"""Configurations one compiled step takes: their ambiguous pairs share each network's pass."""
NET_ROWS = 64
"""Pair rows a network pass holds before it runs (a chunk with more runs it several times)."""


@_jit
def _net_rows(
    net: KernelNet,
    x: np.ndarray,
    type_a: np.ndarray,
    type_b: np.ndarray,
    m: int,
    h1: np.ndarray,
    h2: np.ndarray,
    out: np.ndarray,
) -> None:
    """A network's clearances (metres) of input rows x[:m] (link types a, b ≥ 0 for link
    pairs) into out[:m]; each weight row is read once for all m rows."""
    if not net.trained:
        out[:m] = 0.0
        return
    first, type_rows, type_rows_b = net.first, net.type_rows, net.type_rows_b
    hidden, hidden_bias, last = net.hidden, net.hidden_bias, net.out
    width = first.shape[1]
    # Whole arrays indexed, no row slices: a slice per weight row took and released a
    # reference (two atomic operations) ~750 times a pass, most of a one-row pass's time.
    for r in range(m):
        for j in range(width):
            h1[r, j] = type_rows[type_a[r], j]
        if type_b[r] >= 0:
            for j in range(width):
                h1[r, j] += type_rows_b[type_b[r], j]
    for i in range(first.shape[0]):
        for r in range(m):
            xi = x[r, i]
            for j in range(width):
                h1[r, j] += xi * first[i, j]
    a, b = h1, h2
    for d in range(hidden.shape[0]):
        for r in range(m):
            for j in range(width):
                a[r, j] = max(a[r, j], 0.0)
                b[r, j] = hidden_bias[d, j]
        for i in range(width):
            for r in range(m):
                ai = a[r, i]
                if ai != 0.0:
                    for j in range(width):
                        b[r, j] += ai * hidden[d, i, j]
        a, b = b, a
    for r in range(m):
        total = np.float32(net.out_bias)
        for j in range(width):
            total += max(a[r, j], 0.0) * last[j]
        out[r] = total


class _Workspace(NamedTuple):
    """Scratch of the pass, allocated once per call."""

    frames: np.ndarray  # (G, 4, 4)
    moving: np.ndarray  # (L, 4, 4)
    joint: np.ndarray  # (4, 4)
    centres: np.ndarray  # (G + O, 3): the links' bounding-sphere centres, then the obstacles'
    spheres: np.ndarray  # (2, K, 3): placed covering spheres
    pair_kind: np.ndarray  # (P,) one configuration's ambiguous pairs
    pair_index: np.ndarray  # (P,)
    pair_ub: np.ndarray  # (P,)
    pair_margin: np.ndarray  # (P,)
    row: np.ndarray  # (W,) float64: one input row as built
    x: np.ndarray  # (KINDS, NET_ROWS, W) float32: the pending rows of each network
    type_a: np.ndarray  # (KINDS, NET_ROWS)
    type_b: np.ndarray  # (KINDS, NET_ROWS)
    owner: np.ndarray  # (KINDS, NET_ROWS): the configuration (in the chunk) of each pending row
    margin: np.ndarray  # (KINDS, NET_ROWS): its term margin
    pending: np.ndarray  # (KINDS,) rows pending per network
    h1: np.ndarray  # (NET_ROWS, H) float32
    h2: np.ndarray
    values: np.ndarray  # (NET_ROWS,) float32
    seen: np.ndarray  # (Po,) int64: the `visit` an object pair was last listed in
    visit: np.ndarray  # (1,) int64: configurations settled so far, this one included


@_jit
def _workspace(t: KernelTables, nets: KernelNets) -> _Workspace:
    links = t.link_type.shape[0]
    pairs = t.flat_pairs.shape[0]
    widest = max(
        _input_width(t.keypoints.shape[1], t.frequencies.shape[0], 0, t.shapes),
        _input_width(t.keypoints.shape[1], t.sphere_frequencies.shape[0], 1, t.shapes),
        _input_width(t.keypoints.shape[1], t.frequencies.shape[0], 2, t.shapes),
        _input_width(t.keypoints.shape[1], t.frequencies.shape[0], 3, t.shapes),
    )
    hidden = max(
        nets.box.first.shape[1],
        nets.sphere.first.shape[1],
        nets.link.first.shape[1],
        nets.object.first.shape[1],
    )
    return _Workspace(
        np.zeros((links, 4, 4)),
        np.zeros((t.parent.shape[0], 4, 4)),
        np.empty((4, 4)),
        np.concatenate((np.zeros((links, 3)), t.obstacle_position, t.part_centre)),
        np.empty((2, max(t.outer_centres.shape[1], t.inner_centres.shape[1]), 3)),
        np.empty(pairs, dtype=np.int64),
        np.empty(pairs, dtype=np.int64),
        np.empty(pairs),
        np.empty(pairs),
        np.empty(widest),
        np.empty((KINDS, NET_ROWS, widest), dtype=np.float32),
        np.empty((KINDS, NET_ROWS), dtype=np.int64),
        np.empty((KINDS, NET_ROWS), dtype=np.int64),
        np.empty((KINDS, NET_ROWS), dtype=np.int64),
        np.empty((KINDS, NET_ROWS)),
        np.zeros(KINDS, dtype=np.int64),
        np.empty((NET_ROWS, hidden), dtype=np.float32),
        np.empty((NET_ROWS, hidden), dtype=np.float32),
        np.empty(NET_ROWS, dtype=np.float32),
        np.zeros(t.object_pairs.shape[0], dtype=np.int64),
        np.zeros(1, dtype=np.int64),
    )


@_jit
def _flush(nets: KernelNets, kind: int, w: _Workspace, lowest: np.ndarray) -> None:
    """Run network `kind` on its pending rows and fold their clearances (less their margins)
    into `lowest` of the configurations they belong to."""
    m = w.pending[kind]
    if m == 0:
        return
    net = (
        nets.box
        if kind == 0
        else nets.sphere
        if kind == 1
        else nets.link
        if kind == 2
        else nets.object
    )
    width = net.first.shape[0]
    _net_rows(net, w.x[kind, :, :width], w.type_a[kind], w.type_b[kind], m, w.h1, w.h2, w.values)
    for r in range(m):
        i = w.owner[kind, r]
        lowest[i] = min(lowest[i], w.values[r] - w.margin[kind, r])
    w.pending[kind] = 0


@_inline
def _queue(
    t: KernelTables,
    nets: KernelNets,
    w: _Workspace,
    kind: int,
    p: int,
    margin: float,
    owner: int,
    lowest: np.ndarray,
) -> None:
    """Build pair `p`'s (of `kind`, term `margin`) network input row from the current frames
    and queue it for its network, running the network first if its queue is full."""
    if w.pending[kind] == NET_ROWS:
        _flush(nets, kind, w, lowest)
    frames, types, row = w.frames, t.link_type, w.row
    type_b = -1
    if kind == 0 or kind == 3:  # the link's keypoints in a box's or an object's frame
        pairs = t.box_pairs if kind == 0 else t.object_pairs
        g, o = pairs[p, 0], pairs[p, 1]
        type_a = types[g]
        width = _input_width(t.keypoints.shape[1], t.frequencies.shape[0], kind, t.shapes)
        rot, pos = t.obstacle_rotation[o], t.obstacle_position[o]
        local = _keypoints_in(frames[g], t.keypoints[type_a], rot, pos)
        if kind == 0:
            _box_input(local, t.obstacle_half[o], t.obstacle_cube[o], t.frequencies, row)
        else:
            _object_input(local, t.obstacle_shape[o], t.shapes, t.frequencies, row)
    elif kind == 1:
        g, o = t.sphere_pairs[p, 0], t.sphere_pairs[p, 1]
        type_a = types[g]
        width = _input_width(t.keypoints.shape[1], t.sphere_frequencies.shape[0], 1, t.shapes)
        _sphere_input(
            frames[g], t.obstacle_position[o], t.obstacle_radius[o], t.sphere_frequencies, row
        )
    else:
        a, b = t.link_pairs[p, 0], t.link_pairs[p, 1]
        if types[a] > types[b]:  # the lower link type first, as the network was trained
            a, b = b, a
        type_a, type_b = types[a], types[b]
        width = _input_width(t.keypoints.shape[1], t.frequencies.shape[0], 2, t.shapes)
        _link_input(
            frames[a], frames[b], t.keypoints[type_a], t.keypoints[type_b], t.frequencies, row
        )
    r = w.pending[kind]
    for i in range(width):
        w.x[kind, r, i] = row[i]
    w.type_a[kind, r], w.type_b[kind, r] = type_a, type_b
    w.owner[kind, r], w.margin[kind, r] = owner, margin
    w.pending[kind] = r + 1


@_inline
def _settle(
    t: KernelTables,
    nets: KernelNets,
    w: _Workspace,
    q: np.ndarray,
    owner: int,
    lowest: np.ndarray,
    stop: float,
    relevant: float,
    proven_offset: float,
) -> bool:
    """Configuration q (dof,): FK, broadphase and mid-phase, folding what the coverings settle
    into lowest[owner] and queueing the ambiguous pairs for the networks (none if a pair proved
    the configuration colliding: they answer their ub then). True as soon as a settled value
    is ≤ `stop` (the rest is skipped). Pairs whose outer coverings are provably farther than
    `relevant` are skipped too: the clearance stays exact wherever it is ≤ `relevant`."""
    if lowest[owner] <= stop:
        return True
    w.visit[0] += 1
    frames, centres = w.frames, w.centres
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
        w.moving,
        w.joint,
    )
    links = frames.shape[0]
    link_centre = t.link_centre
    for g in range(links):
        for a in range(3):
            centres[g, a] = (
                frames[g, a, 0] * link_centre[g, 0]
                + frames[g, a, 1] * link_centre[g, 1]
                + frames[g, a, 2] * link_centre[g, 2]
                + frames[g, a, 3]
            )
    coverings = (t.outer_centres, t.outer_radii, t.inner_centres, t.inner_radii)
    obstacle_position, obstacle_rotation = t.obstacle_position, t.obstacle_rotation
    obstacle_half = t.obstacle_half
    obstacles = (obstacle_position, obstacle_rotation, obstacle_half, t.obstacle_radius)
    outer = (t.outer_centres, t.outer_radii)
    parts = (t.part_box_rotation, t.part_box_centre, t.part_box_half, t.part_centre, t.part_radius)
    types = t.link_type
    proven = False
    count = 0
    # The loop's arrays, read out of the tables and the workspace once.
    flat_pairs, flat_reach2, flat_margin = t.flat_pairs, t.flat_reach2, t.flat_margin
    outer_reach, part_radius, obstacle_radius = t.outer_reach, t.part_radius, t.obstacle_radius
    has_bounds = t.has_bounds
    seen, visit, spheres = w.seen, w.visit[0], w.spheres
    listed_kind, listed_index, listed_ub = w.pair_kind, w.pair_index, w.pair_ub
    listed_margin = w.pair_margin
    obstacle_count = obstacle_position.shape[0]
    for r in range(flat_pairs.shape[0]):  # every kind of pair in one flat loop
        first, second = flat_pairs[r, 2], flat_pairs[r, 3]
        gap2 = (
            (centres[first, 0] - centres[second, 0]) ** 2
            + (centres[first, 1] - centres[second, 1]) ** 2
            + (centres[first, 2] - centres[second, 2]) ** 2
        )
        if gap2 >= flat_reach2[r]:
            continue
        kind, p = flat_pairs[r, 0], flat_pairs[r, 1]
        if kind == 3 and seen[p] == visit:
            continue  # listed already: another of its parts may touch the link
        margin = flat_margin[r]
        g, other = first, second if kind == 2 else second - links
        ub = np.inf
        if has_bounds:
            # The outer coverings lie within `outer_reach` of the link's centre, so the
            # centre's distance bounds the pair's lb from below: a far pair needs no more.
            if kind == 0:
                x, y, z = centres[g, 0], centres[g, 1], centres[g, 2]
                near = _box_gap(x, y, z, obstacle_rotation, obstacle_position, obstacle_half, other)
            elif kind == 3:  # this part's distance: the pair is near if one of its parts is
                near = math.sqrt(gap2) - part_radius[other - obstacle_count]
            else:
                near = math.sqrt(gap2) - (obstacle_radius[other] if kind == 1 else 0.0)
            near -= outer_reach[g] + (outer_reach[other] if kind == 2 else 0.0)
            if near > 0.0 or near - margin > relevant:
                continue  # proved free (lb ≥ near > 0; models.links.PROVEN_FREE), or too far
            if kind == 3:  # a part proved clear leaves the pair to its other near parts
                part = other - obstacle_count
                if _part_bound(frames, g, types[g], part, outer, parts, spheres) > 0.0:
                    continue
            else:
                h = other if kind == 2 else g
                type_b = types[other] if kind == 2 else 0
                lb, ub = _bounds(
                    frames, g, types[g], h, type_b, other, kind, coverings, obstacles, spheres
                )
                if lb > 0.0:  # proved free: never the nearest (models.links.PROVEN_FREE)
                    continue
                if ub < 0.0:
                    value = ub - proven_offset - margin
                    proven = True
                    lowest[owner] = min(lowest[owner], value)
                    if value <= stop:
                        return True
                    continue
        if kind == 3:
            seen[p] = visit
        listed_kind[count], listed_index[count], listed_ub[count] = kind, p, ub
        listed_margin[count] = margin
        count += 1
    for r in range(count):
        kind, p = listed_kind[r], listed_index[r]
        if proven:  # a configuration proved colliding asks no network: its pairs answer ub
            lowest[owner] = min(lowest[owner], listed_ub[r] - listed_margin[r])
        else:
            _queue(t, nets, w, kind, p, listed_margin[r], owner, lowest)
    return lowest[owner] <= stop


@_jit
def _chunk(
    t: KernelTables,
    nets: KernelNets,
    w: _Workspace,
    q: np.ndarray,
    lowest: np.ndarray,
    stop: float,
    relevant: float,
    max_distance: float,
    proven_offset: float,
) -> int:
    """Clearances of configurations q (c, dof) into lowest[:c]: exact where ≤ `relevant`
    (above it: above it). Returns the first configuration found at or below `stop` as soon
    as the coverings settle one there (the rest of the chunk is then not computed), else −1
    (every value computed, networks included)."""
    for i in range(q.shape[0]):
        lowest[i] = max_distance
        if _settle(t, nets, w, q[i], i, lowest, stop, relevant, proven_offset):
            w.pending[:] = 0
            return i
    for kind in range(KINDS):
        _flush(nets, kind, w, lowest)
    return -1


class CompiledModel:
    """A model's tables and networks as compiled calls take them: one numba container per
    calling thread holding (tables, networks, scratch workspace). A call then unboxes one
    object instead of ~60 arrays (~20 µs a call, a batch-1 call's whole budget) and allocates
    no scratch; threads never share a workspace, so the split batches and the
    service's threads may call one model at once."""

    def __init__(self, tables: KernelTables, nets: KernelNets) -> None:
        self.tables = tables
        self.nets = nets
        self._local = threading.local()

    def holder(self) -> Any:
        """The calling thread's container (built on its first call)."""
        holder = getattr(self._local, "holder", None)
        if holder is None:
            holder = self._local.holder = _holder(self.tables, self.nets)
        return holder


def compiled(tables: KernelTables, nets: KernelNets) -> CompiledModel:
    """A model's tables and networks, ready for `clearances`, `probabilities` and the edge
    walk (linkedges.py)."""
    return CompiledModel(tables, nets)


@_jit
def _holder(t: KernelTables, nets: KernelNets) -> Any:
    holder = typed.List()
    holder.append((t, nets, _workspace(t, nets)))
    return holder


@_jit
def within(q: np.ndarray, low: np.ndarray, high: np.ndarray) -> bool:
    """Every entry of q (n, dof) a number in [low[j], high[j]] (NaN fails): a request's
    limits check in one compiled call instead of numpy's four small-array operations."""
    for i in range(q.shape[0]):
        for j in range(q.shape[1]):
            if not low[j] <= q[i, j] <= high[j]:
                return False
    return True


@_jit
def _clearances(model: Any, q: np.ndarray, max_distance: float, proven_offset: float) -> np.ndarray:
    t, nets, w = model[0]
    out = np.empty(q.shape[0])
    rows = np.empty((min(CHUNK_ROWS, q.shape[0]), q.shape[1]))
    for start in range(0, q.shape[0], CHUNK_ROWS):
        end = min(start + CHUNK_ROWS, q.shape[0])
        for i in range(start, end):  # read as float32, as the model reads its input
            for j in range(q.shape[1]):
                rows[i - start, j] = np.float32(q[i, j])
        _chunk(
            t,
            nets,
            w,
            rows[: end - start],
            out[start:end],
            -np.inf,
            np.inf,
            max_distance,
            proven_offset,
        )
    return out


@_jit
def _probabilities(
    model: Any, q: np.ndarray, logit_metres: float, max_distance: float, proven_offset: float
) -> np.ndarray:
    """P(collision) = sigmoid(−clearance / logit_metres) in float32, as the torch path does."""
    clearance = _clearances(model, q, max_distance, proven_offset)
    out = np.empty(q.shape[0], dtype=np.float32)
    scale = np.float32(logit_metres)
    for i in range(q.shape[0]):
        logit = -np.float32(clearance[i]) / scale
        out[i] = np.float32(1.0) / (np.float32(1.0) + np.exp(-logit))
    return out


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


def _split(kernel: Any, model: CompiledModel, q: np.ndarray, threads: int, *args: float) -> Any:
    """`kernel(holder, part, *args)` over q (each thread its own holder), split across up to
    `threads` threads for a large batch (the compiled code releases the GIL)."""
    rows = np.ascontiguousarray(q)
    parts = max(1, min(threads, len(rows) // PARALLEL_MIN_ROWS))
    if parts == 1:
        return kernel(model.holder(), rows, *args)
    done = _pool().map(
        lambda part: kernel(model.holder(), part, *args), np.array_split(rows, parts)
    )
    return np.concatenate(list(done))


def clearances(
    model: CompiledModel,
    q: np.ndarray,
    max_distance: float,
    proven_offset: float,
    threads: int = 1,
) -> np.ndarray:
    """Each configuration's clearance (n,) float64 under `model`, in metres, at most
    `max_distance` (a pair proved penetrating answers its ub less `proven_offset`, one proved
    free nothing: models.links.settled_values), from rows q (n, dof) read as float32, as the
    model does."""
    return _split(_clearances, model, q, threads, max_distance, proven_offset)


def probabilities(
    model: CompiledModel,
    q: np.ndarray,
    logit_metres: float,
    max_distance: float,
    proven_offset: float,
    threads: int = 1,
) -> np.ndarray:
    """P(collision) (n,) float32 of rows q (n, dof) under `model`: `clearances` through the
    model's logit, −clearance / `logit_metres`, and a sigmoid — numpy in and out."""
    return _split(_probabilities, model, q, threads, logit_metres, max_distance, proven_offset)
