"""What PyBullet collides for a mesh obstacle, as convex pieces: in its own frame and placed.

A `MeshObstacle` is a single-link URDF of `pybullet_data` (its collision elements, as
`geometry.links` reads a robot's base link) or a mesh file (one convex hull per file, per
`o`/`g` group for OBJ: what `createCollisionShape(GEOM_MESH)` builds), scaled uniformly.
PyBullet inflates each piece by its 1 mm collision margin (`HULL_MARGIN`); the tests check
the pieces against PyBullet's closest points.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from deepcollide_core.errors import InvalidInput
from deepcollide_core.geometry.hulls import Hull
from deepcollide_core.geometry.links import HULL_MARGIN, ConvexPiece, link_geometries
from deepcollide_core.geometry.meshes import read_mesh
from deepcollide_core.rotations import rotation_from_quaternion
from deepcollide_core.scene import (
    MeshObstacle,
    Obstacle,
    PointsObstacle,
    resolve_mesh,
    resolve_urdf,
)

__all__ = [
    "BoundingBox",
    "ObjectFrame",
    "ObjectParts",
    "PART_SIZE",
    "bounding_boxes",
    "covering_parts",
    "object_frame",
    "object_pieces",
    "obstacle_size",
    "placed_vertices",
]


def object_pieces(obstacle: MeshObstacle) -> tuple[ConvexPiece, ...]:
    """The obstacle's convex pieces in its own frame (scaled, not yet placed)."""
    return _pieces(obstacle.urdf, obstacle.mesh, obstacle.scale)


@functools.lru_cache(maxsize=64)
def _pieces(urdf: str | None, mesh: str | None, scale: float) -> tuple[ConvexPiece, ...]:
    if urdf is not None:
        links = link_geometries(resolve_urdf(urdf))
        if len(links) != 1:
            raise InvalidInput(f"urdf obstacle {urdf!r} has {len(links)} links; it must have one")
        pieces = [(p.outer.vertices, p.inner.vertices) for p in links[0].pieces]
    else:
        vertices = read_mesh(resolve_mesh(str(mesh)))
        pieces = [(v, v) for v in vertices]
    if not pieces:
        raise InvalidInput(f"obstacle {urdf or mesh!r} has no collision geometry")
    return tuple(
        ConvexPiece(Hull.of_points(outer * scale), Hull.of_points(inner * scale), HULL_MARGIN)
        for outer, inner in pieces
    )


def placed_vertices(obstacle: MeshObstacle) -> list[np.ndarray]:
    """Each piece's outer vertices in world coordinates (k, 3), metres."""
    rotation = rotation_from_quaternion(obstacle.orientation)
    position = np.asarray(obstacle.position, dtype=np.float64)
    return [piece.outer.vertices @ rotation.T + position for piece in object_pieces(obstacle)]


def obstacle_size(obstacle: Obstacle) -> float:
    """An obstacle's size for depth ratios (metres): a box's smallest edge, a sphere's or a
    cloud point's diameter, the smallest edge of a mesh's bounding box."""
    if not isinstance(obstacle, MeshObstacle):
        return obstacle.size
    points = np.concatenate([piece.outer.vertices for piece in object_pieces(obstacle)])
    return float((points.max(axis=0) - points.min(axis=0)).min())


PART_SIZE = 0.25
"""Metres: about how far across each of an object's parts is (`covering_parts`)."""


@dataclass(frozen=True)
class BoundingBox:
    """An oriented box in world coordinates: `rotation` (box → world), `centre`, `half_extents`."""

    rotation: np.ndarray
    centre: np.ndarray
    half_extents: np.ndarray


def bounding_boxes(obstacle: MeshObstacle) -> list[BoundingBox]:
    """One box per convex piece that contains it inflated by its margin, along the piece's
    principal axes: what a box-and-sphere checker may collide instead, never missing a contact."""
    boxes = []
    for piece, vertices in zip(object_pieces(obstacle), placed_vertices(obstacle), strict=True):
        mean = vertices.mean(axis=0)
        _, _, axes = np.linalg.svd(vertices - mean, full_matrices=False)
        rotation = axes.T if np.linalg.det(axes) > 0 else axes.T * np.array([1.0, 1.0, -1.0])
        local = vertices @ rotation
        low, high = local.min(axis=0), local.max(axis=0)
        centre = rotation @ (0.5 * (low + high))
        boxes.append(BoundingBox(rotation, centre, 0.5 * (high - low) + piece.margin))
    return boxes


@dataclass(frozen=True)
class ObjectFrame:
    """Where the pair networks read a mesh or a cloud from: a rigid frame (`rotation` frame →
    world, `origin`), the radius around the origin that holds the obstacle as it collides
    (`bound`, margin or point radius included), and `shape`, a key equal for obstacles of one
    shape (a mesh file at one scale; each cloud is its own shape), which share what they learn."""

    rotation: np.ndarray
    origin: np.ndarray
    bound: float
    shape: str


def object_frame(obstacle: MeshObstacle | PointsObstacle, index: int) -> ObjectFrame:
    """A mesh in its own pose; a cloud (`index`: its place in the scene) at its centroid,
    axis-aligned."""
    if isinstance(obstacle, PointsObstacle):
        points = np.asarray(obstacle.points, dtype=np.float64)
        origin = points.mean(axis=0)
        bound = float(np.linalg.norm(points - origin, axis=1).max()) + obstacle.radius
        return ObjectFrame(np.eye(3), origin, bound, f"cloud {index}")
    origin = np.asarray(obstacle.position, dtype=np.float64)
    vertices = np.concatenate(placed_vertices(obstacle))
    margin = max(piece.margin for piece in object_pieces(obstacle))
    bound = float(np.linalg.norm(vertices - origin, axis=1).max()) + margin
    rotation = rotation_from_quaternion(obstacle.orientation)
    return ObjectFrame(rotation, origin, bound, f"{obstacle.source} x{obstacle.scale:g}")


@dataclass(frozen=True)
class ObjectParts:
    """An object's parts (world frame), each about `PART_SIZE` across, holding it as it
    collides (margin or point radius included): a sphere per part (`centres` (S, 3), `radii`
    (S,)), what the pair kind's broadphase tests a link's sphere against, so that a link by a
    table's leg is no candidate of its far edge; and a box per part (`rotations` box → world
    (S, 3, 3), `box_centres` (S, 3), `half_extents` (S, 3)), tighter on flat pieces, against
    which the mid-phase's outer link coverings prove a pair free. The part of the object
    inside each part's region lies in both its sphere and its box."""

    centres: np.ndarray
    radii: np.ndarray
    rotations: np.ndarray
    box_centres: np.ndarray
    half_extents: np.ndarray


def covering_parts(obstacle: MeshObstacle | PointsObstacle, size: float = PART_SIZE) -> ObjectParts:
    """The obstacle's `ObjectParts`. A mesh: a grid over each convex piece's bounding box,
    keeping the cells whose sphere meets the piece (the cell is the part's box, its
    circumscribed sphere the part's sphere); a cloud: its points split at the median of their
    longest side until a part is `size` across (the part's points' box and bounding sphere,
    inflated by the point radius)."""
    if isinstance(obstacle, PointsObstacle):
        return _cloud_parts(np.asarray(obstacle.points, dtype=np.float64), obstacle.radius, size)
    rotation = rotation_from_quaternion(obstacle.orientation)
    position = np.asarray(obstacle.position, dtype=np.float64)
    centres, radii, rotations, halves = [], [], [], []
    for piece, box in zip(object_pieces(obstacle), bounding_boxes(obstacle), strict=True):
        cells = np.maximum(1, np.ceil(2 * box.half_extents / size)).astype(np.int64)
        steps = [(np.arange(c) + 0.5) / c * 2 - 1 for c in cells]  # cell centres in [−1, 1]
        grid = np.stack(np.meshgrid(*steps, indexing="ij"), axis=-1).reshape(-1, 3)
        world = (grid * box.half_extents) @ box.rotation.T + box.centre
        half = box.half_extents / cells
        radius = float(np.linalg.norm(half))
        # A sphere meeting the piece inflated by its margin has every plane value ≤ r + margin.
        meets = piece.outer.within((world - position) @ rotation, radius + piece.margin)
        kept = int(meets.sum())
        centres.append(world[meets])
        radii.append(np.full(kept, radius))
        rotations.append(np.broadcast_to(box.rotation, (kept, 3, 3)))
        halves.append(np.broadcast_to(half, (kept, 3)))
    centre = np.concatenate(centres)
    return ObjectParts(
        centre, np.concatenate(radii), np.concatenate(rotations), centre, np.concatenate(halves)
    )


def _cloud_parts(points: np.ndarray, radius: float, size: float) -> ObjectParts:
    centres, radii, low_corners, high_corners = [], [], [], []
    parts = [points]
    while parts:
        part = parts.pop()
        low, high = part.min(axis=0), part.max(axis=0)
        if (high - low).max() <= size or len(part) == 1:
            centre = 0.5 * (low + high)
            centres.append(centre)
            radii.append(float(np.linalg.norm(part - centre, axis=1).max()) + radius)
            low_corners.append(low - radius)
            high_corners.append(high + radius)
            continue
        order = np.argsort(part[:, int(np.argmax(high - low))], kind="stable")
        half = len(part) // 2
        parts += [part[order[:half]], part[order[half:]]]
    centre = np.array(centres).reshape(-1, 3)
    low_all, high_all = np.array(low_corners).reshape(-1, 3), np.array(high_corners).reshape(-1, 3)
    rotations = np.broadcast_to(np.eye(3), (len(centre), 3, 3))
    return ObjectParts(
        centre, np.array(radii), rotations, 0.5 * (low_all + high_all), 0.5 * (high_all - low_all)
    )
