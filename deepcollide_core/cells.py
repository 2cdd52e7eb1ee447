"""Work cells: `pybullet_data` furniture around the generator's arms, or a camera's view of it.

`arrangement: "cell"` places tables, bins, shelves and trays (`FURNITURE`, each a
`MeshObstacle`) on the floor around the arms, seeded like the paper's generator: each piece
0.55–0.95 m from a random arm's base, at a random yaw and scale, clear of every base and of
the other pieces. `"cell-points"` furnishes the same cell, then replaces the furniture by what
two depth cameras above opposite sides of the cell see of it: rays from each camera towards
points spread over the furniture's surfaces stop where they first enter a convex piece (each
ray clipped against the pieces' face planes, so hidden faces are not seen), with 2 mm of
depth noise, each point a 1 cm sphere.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from deepcollide_core.errors import InvalidInput
from deepcollide_core.geometry.hulls import Hull
from deepcollide_core.geometry.obstacles import placed_vertices
from deepcollide_core.scene import (
    CELL_ARRANGEMENTS,
    MAX_PLACEMENT_DRAWS,
    GenerateSpec,
    MeshObstacle,
    Obstacle,
    PointsObstacle,
    Quaternion,
    Scene,
    generate_robots,
    quaternion_from_euler,
)

__all__ = [
    "BASE_CLEARANCE",
    "CAMERA_DISTANCE",
    "CAMERA_HEIGHT",
    "CLOUD_RADIUS",
    "DEPTH_NOISE",
    "DISTANCE_FROM_BASE",
    "FURNITURE",
    "Furniture",
    "camera_cloud",
    "furnish",
    "generate_cell",
]

BASE_CLEARANCE = 0.25
"""Metres between a piece's footprint and any arm's base axis (an iiwa base is 0.11 m wide)."""
DISTANCE_FROM_BASE = (0.55, 0.95)
CAMERA_HEIGHT = 2.0
CAMERA_DISTANCE = 2.5
"""Each camera looks at the cell from this far out (horizontally) and this high, metres."""
DEPTH_NOISE = 0.002
CLOUD_RADIUS = 0.01


@dataclass(frozen=True)
class Furniture:
    """One kind of furniture: a `pybullet_data` file, its scale range, and the rotation
    (roll, pitch) that stands it upright on the floor."""

    urdf: str | None
    mesh: str | None
    scale: tuple[float, float]
    upright: tuple[float, float] = (0.0, 0.0)


FURNITURE: tuple[Furniture, ...] = (
    Furniture("table/table.urdf", None, (0.45, 0.6)),
    Furniture("tray/traybox.urdf", None, (0.7, 1.0)),
    Furniture(None, "kiva_shelf/meshes/pod_lowres.stl", (0.4, 0.5), (math.pi / 2, 0.0)),
    Furniture(None, "tray/tray_textured4.obj", (0.4, 0.6)),
)
"""Placed in this order, cycling: a table, a bin, a shelf, a tray."""


def generate_cell(spec: GenerateSpec) -> Scene:
    """The cell of `spec`: the paper generator's arms for its seed, furnished."""
    if spec.arrangement not in CELL_ARRANGEMENTS:
        raise InvalidInput(f"arrangement {spec.arrangement!r} is not a cell")
    rng = np.random.RandomState(spec.seed)
    robots, bases = generate_robots(rng, spec)
    return Scene(robots=robots, obstacles=furnish(rng, spec, bases))


def furnish(
    rng: np.random.RandomState, spec: GenerateSpec, bases: list[np.ndarray]
) -> list[Obstacle]:
    """The cell's obstacles for the arms at `bases`, drawn from `rng` after the arms."""
    pieces: list[MeshObstacle] = []
    footprints: list[tuple[np.ndarray, float]] = []
    for index in range(spec.obstacles):
        item = FURNITURE[index % len(FURNITURE)]
        for _ in range(MAX_PLACEMENT_DRAWS):
            base = bases[rng.randint(len(bases))]
            angle, yaw = rng.uniform(0, 2 * math.pi, size=2)
            distance = rng.uniform(*DISTANCE_FROM_BASE)
            scale = float(rng.uniform(*item.scale))
            centre = base[:2] + distance * np.array([math.cos(angle), math.sin(angle)])
            orientation = quaternion_from_euler(*item.upright, float(yaw))
            piece = _standing(item, scale, (float(centre[0]), float(centre[1])), orientation)
            reach = _footprint_radius(piece)
            clear_of_arms = all(
                np.linalg.norm(centre - b[:2]) >= reach + BASE_CLEARANCE for b in bases
            )
            clear_of_pieces = all(
                np.linalg.norm(centre - other) >= reach + other_reach
                for other, other_reach in footprints
            )
            if clear_of_arms and clear_of_pieces:
                pieces.append(piece)
                footprints.append((centre, reach))
                break
        else:
            raise InvalidInput(
                f"could not place furniture piece {index} of {spec.obstacles} in "
                f"{MAX_PLACEMENT_DRAWS} draws: ask for fewer obstacles or arms further apart"
            )
    if spec.arrangement == "cell-points":
        points = camera_cloud(
            pieces, np.mean(bases, axis=0), spec.points, np.random.default_rng(spec.seed)
        )
        return [PointsObstacle(points=[tuple(p) for p in points.tolist()], radius=CLOUD_RADIUS)]
    return list(pieces)


def _standing(
    item: Furniture, scale: float, xy: tuple[float, float], orientation: Quaternion
) -> MeshObstacle:
    """The piece at (x, y), lifted where its geometry reaches below the floor (a table's legs
    are visual only: its top collides at its own height, and stays there)."""
    placed = MeshObstacle(
        urdf=item.urdf,
        mesh=item.mesh,
        scale=scale,
        position=(xy[0], xy[1], 0.0),
        orientation=orientation,
    )
    lowest = min(float(v[:, 2].min()) for v in placed_vertices(placed))
    return placed.model_copy(update={"position": (xy[0], xy[1], max(0.0, -lowest))})


def _footprint_radius(piece: MeshObstacle) -> float:
    """Largest horizontal distance from the piece's position to its geometry, metres."""
    centre = np.asarray(piece.position[:2])
    return max(
        float(np.linalg.norm(v[:, :2] - centre, axis=1).max()) for v in placed_vertices(piece)
    )


def camera_cloud(
    pieces: list[MeshObstacle], centre: np.ndarray, count: int, rng: np.random.Generator
) -> np.ndarray:
    """(count, 3) points two cameras on opposite sides of `centre` see of the pieces."""
    hulls = [Hull.of_points(v) for piece in pieces for v in placed_vertices(piece)]
    areas = np.array([h.face_areas.sum() for h in hulls])
    heading = rng.uniform(0, 2 * math.pi)
    seen = []
    for camera, share in enumerate((count // 2, count - count // 2)):
        side = heading + math.pi * camera
        eye = np.array(
            [
                centre[0] + CAMERA_DISTANCE * math.cos(side),
                centre[1] + CAMERA_DISTANCE * math.sin(side),
                CAMERA_HEIGHT,
            ]
        )
        seen.append(_visible(hulls, eye, _surface_targets(hulls, areas, share, rng), rng))
    return np.concatenate(seen)


def _surface_targets(
    hulls: list[Hull], areas: np.ndarray, count: int, rng: np.random.Generator
) -> np.ndarray:
    """`count` points spread over the hulls' surfaces by area."""
    per_hull = rng.multinomial(count, areas / areas.sum())
    chosen = [h.sample_surface(rng, k) for h, k in zip(hulls, per_hull, strict=True) if k]
    return np.concatenate(chosen)


def _visible(
    hulls: list[Hull], eye: np.ndarray, targets: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """Where each ray from `eye` towards a target first enters a hull, with depth noise."""
    offset = targets - eye
    reach = np.linalg.norm(offset, axis=1)
    direction = offset / reach[:, None]
    first = reach.copy()  # the target lies on a surface: the ray meets it there at the latest
    for hull in hulls:
        first = np.minimum(first, _entry(hull, eye, direction))
    points = eye + first[:, None] * direction
    return points + rng.normal(0.0, DEPTH_NOISE, size=(len(points), 1)) * direction


def _entry(hull: Hull, eye: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Distance along each ray (m, 3) from `eye` at which it enters the hull (inf: misses),
    by clipping the ray against every face plane."""
    normals, offsets = hull.planes[:, :3], hull.planes[:, 3]
    height = normals @ eye + offsets  # (F,) > 0: the eye is outside that face
    speed = direction @ normals.T  # (m, F)
    with np.errstate(divide="ignore", invalid="ignore"):
        crossing = -height[None] / speed
    entering = np.where(speed < 0, crossing, -np.inf).max(axis=1)
    leaving = np.where(speed > 0, crossing, np.inf).min(axis=1)
    parallel_outside = ((speed == 0) & (height[None] > 0)).any(axis=1)
    hit = (entering <= leaving) & (leaving > 0) & ~parallel_outside
    return np.where(hit, np.maximum(entering, 0.0), np.inf)
