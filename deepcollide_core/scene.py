"""Scenes: fixed-base robot arms and static obstacles, and the paper's seeded generator.

A scene is plain data (pydantic, JSON round trip) with a stable content-hash id. The
generator reproduces the authors' `_GenerateEnvironment` random stream draw for draw
(the authors' `generate_environment.py`), so `generate_scene(GenerateSpec(seed=s))` is their
environment `s`.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import pybullet_data
from pydantic import Field, Strict, field_validator, model_validator

from deepcollide_core.errors import InvalidInput
from deepcollide_core.meshfiles import is_mesh_id, uploaded_mesh_path
from deepcollide_core.types import FiniteFloat, StrictModel

__all__ = [
    "BASE_XY_RANGE",
    "CELL_ARRANGEMENTS",
    "DEFAULT_URDF",
    "IDENTITY",
    "MAX_CELL_FURNITURE",
    "MAX_OBSTACLES",
    "MAX_PLACEMENT_DRAWS",
    "MAX_POINTS",
    "MESH_SUFFIXES",
    "MAX_ROBOTS",
    "OBSTACLE_BASE_DISTANCE",
    "OBSTACLE_SCALE",
    "OBSTACLE_SPACING",
    "OBSTACLE_XY_RANGE",
    "OBSTACLE_Z_RANGE",
    "QUATERNION_NORM_TOLERANCE",
    "ROBOT_DISTANCE_BOUNDS",
    "Arrangement",
    "BoxObstacle",
    "GenerateSpec",
    "MeshObstacle",
    "PointsObstacle",
    "Obstacle",
    "Quaternion",
    "Robot",
    "Scene",
    "SphereObstacle",
    "Vec3",
    "generate_robots",
    "generate_scene",
    "quaternion_from_euler",
    "resolve_data_file",
    "resolve_mesh",
    "resolve_urdf",
]

Vec3 = tuple[FiniteFloat, FiniteFloat, FiniteFloat]
Quaternion = tuple[FiniteFloat, FiniteFloat, FiniteFloat, FiniteFloat]
"""Quaternions are `[x, y, z, w]`, PyBullet's order."""

DEFAULT_URDF = "kuka_iiwa/model.urdf"
MAX_ROBOTS = 6
MAX_OBSTACLES = 200
MAX_POINTS = 100_000
"""Points in all of a scene's clouds together: 100 000 points are ~6 MB of JSON, within the
service's 8 MiB body limit."""
MESH_SUFFIXES = (".obj", ".stl")
IDENTITY: Quaternion = (0.0, 0.0, 0.0, 1.0)


QUATERNION_NORM_TOLERANCE = 1e-3


def _check_quaternion(q: Quaternion) -> Quaternion:
    """Accept near-unit quaternions unchanged (normalising would shift the content hash)."""
    norm = math.sqrt(sum(c * c for c in q))
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise ValueError(f"quaternion [x, y, z, w] must have unit length, got norm {norm:.6g}")
    return q


def _check_urdf(urdf: str | None) -> str | None:
    """Accept a URDF name that `resolve_urdf` finds (it raises otherwise), unchanged; an unset
    optional field (None) passes."""
    if urdf is not None:
        resolve_urdf(urdf)
    return urdf


def _check_mesh(mesh: str | None) -> str | None:
    """Accept a mesh name or upload id that `resolve_mesh` finds, unchanged; None passes."""
    if mesh is not None:
        resolve_mesh(mesh)
    return mesh


class Robot(StrictModel):
    """A fixed-base arm loaded from a URDF relative to `pybullet_data`."""

    urdf: Annotated[str, Field(min_length=1, max_length=200)] = DEFAULT_URDF
    base_position: Vec3 = (0.0, 0.0, 0.0)
    base_orientation: Quaternion = IDENTITY

    _unit = field_validator("base_orientation")(_check_quaternion)

    _urdf_found = field_validator("urdf")(_check_urdf)


class BoxObstacle(StrictModel):
    shape: Literal["box"] = "box"
    half_extents: tuple[
        Annotated[FiniteFloat, Field(gt=0, le=10)],
        Annotated[FiniteFloat, Field(gt=0, le=10)],
        Annotated[FiniteFloat, Field(gt=0, le=10)],
    ]
    position: Vec3
    orientation: Quaternion = IDENTITY

    _unit = field_validator("orientation")(_check_quaternion)

    @property
    def size(self) -> float:
        """Edge length of the smallest edge (the cube's edge in the paper's scenes), metres."""
        return 2.0 * min(self.half_extents)


class SphereObstacle(StrictModel):
    shape: Literal["sphere"] = "sphere"
    radius: Annotated[FiniteFloat, Field(gt=0, le=10)]
    position: Vec3
    orientation: Quaternion = IDENTITY

    _unit = field_validator("orientation")(_check_quaternion)

    @property
    def size(self) -> float:
        """Diameter, metres."""
        return 2.0 * self.radius


class MeshObstacle(StrictModel):
    """A rigid object: a single-link URDF of `pybullet_data` (`urdf`, e.g. a table) or a mesh
    file (`mesh`, .obj or .stl: a `pybullet_data` path or an uploaded mesh's id, `meshfiles`),
    scaled by `scale` and placed at the pose. It collides as PyBullet collides it: a URDF's
    collision elements, one convex hull per mesh (per OBJ group), inflated by PyBullet's 1 mm
    collision margin (`geometry.obstacles`, which also reads the file and refuses a URDF of
    several links)."""

    shape: Literal["mesh"] = "mesh"
    urdf: Annotated[str, Field(min_length=1, max_length=200)] | None = None
    mesh: Annotated[str, Field(min_length=1, max_length=200)] | None = None
    scale: Annotated[FiniteFloat, Field(gt=0, le=10)] = 1.0
    position: Vec3
    orientation: Quaternion = IDENTITY

    _unit = field_validator("orientation")(_check_quaternion)

    _urdf_found = field_validator("urdf")(_check_urdf)
    _mesh_found = field_validator("mesh")(_check_mesh)

    @model_validator(mode="after")
    def _one_source(self) -> MeshObstacle:
        if (self.urdf is None) == (self.mesh is None):
            raise ValueError("a mesh obstacle names exactly one of `urdf` and `mesh`")
        return self

    @property
    def source(self) -> str:
        """The file it is loaded from: a `pybullet_data` path or an uploaded mesh's id."""
        return self.urdf if self.urdf is not None else str(self.mesh)


class PointsObstacle(StrictModel):
    """A point cloud in world coordinates (metres), each point a sphere of `radius`, as
    depth-camera pipelines inflate their points."""

    shape: Literal["points"] = "points"
    points: Annotated[list[Vec3], Field(min_length=1, max_length=MAX_POINTS)]
    radius: Annotated[FiniteFloat, Field(gt=0, le=0.5)] = 0.01

    @property
    def position(self) -> Vec3:
        """The cloud's centroid (where a view or a table row places it)."""
        c = np.asarray(self.points, dtype=np.float64).mean(axis=0)
        return (float(c[0]), float(c[1]), float(c[2]))

    @property
    def size(self) -> float:
        """One point's diameter, metres."""
        return 2.0 * self.radius


Obstacle = Annotated[
    BoxObstacle | SphereObstacle | MeshObstacle | PointsObstacle, Field(discriminator="shape")
]


class Scene(StrictModel):
    """Robots (robot-major joint order everywhere) and static obstacles."""

    robots: Annotated[list[Robot], Field(min_length=1, max_length=MAX_ROBOTS)]
    obstacles: Annotated[list[Obstacle], Field(max_length=MAX_OBSTACLES)] = []

    @model_validator(mode="after")
    def _points_within_limit(self) -> Scene:
        total = sum(len(o.points) for o in self.obstacles if isinstance(o, PointsObstacle))
        if total > MAX_POINTS:
            raise ValueError(f"the scene's point clouds hold {total} points; at most {MAX_POINTS}")
        return self

    @property
    def scene_id(self) -> str:
        """Stable content hash: equal scenes (same numbers) get the same id."""
        canonical = self.model_dump_json()
        return "s-" + hashlib.sha256(canonical.encode()).hexdigest()[:16]


Arrangement = Literal["default", "close", "far", "cell", "cell-points"]
CELL_ARRANGEMENTS = ("cell", "cell-points")
"""Arrangements whose obstacles are work-cell furniture (meshes) or a camera's point cloud."""

ROBOT_DISTANCE_BOUNDS: dict[str, tuple[float, float]] = {
    "default": (0.5, 5.0),
    "close": (0.5, 2.0),
    "far": (2.0, 5.0),
    "cell": (1.0, 2.0),
    "cell-points": (1.0, 2.0),
}
"""(min, max) distance between robot bases per arrangement (the authors'
`generate_environment.py`; the cells' arms share their furniture, a metre or two apart)."""
MAX_CELL_FURNITURE = 12

BASE_XY_RANGE = 1.5
OBSTACLE_XY_RANGE = 2.0
OBSTACLE_Z_RANGE = (0.1, 1.75)
OBSTACLE_BASE_DISTANCE = (0.5, 1.25)
OBSTACLE_SPACING = (0.1, 10.0)
OBSTACLE_SCALE = 0.1
MAX_PLACEMENT_DRAWS = 10_000
"""Candidate positions tried per placement before a spec is declared infeasible: the paper's
feasible specs need fewer than 3 000, and an impossible one (6 far arms) must fail in well
under a second, not pin a request thread for 40 s."""


class GenerateSpec(StrictModel):
    """The paper's scene generator: `robots` arms, `obstacles` alternating cubes/spheres."""

    robots: Annotated[int, Strict(), Field(ge=1, le=MAX_ROBOTS)] = 3
    obstacles: Annotated[int, Strict(), Field(ge=0, le=MAX_OBSTACLES)] = 25
    arrangement: Arrangement = "default"
    seed: Annotated[int, Strict(), Field(ge=0, lt=2**32)] = 0
    urdf: Annotated[str, Field(min_length=1, max_length=200)] = DEFAULT_URDF
    points: Annotated[int, Strict(), Field(ge=1, le=MAX_POINTS)] = 4096
    """The camera's points in a `cell-points` arrangement."""

    _urdf_found = field_validator("urdf")(_check_urdf)

    @model_validator(mode="after")
    def _cells_fit(self) -> GenerateSpec:
        if self.arrangement in CELL_ARRANGEMENTS and self.obstacles > MAX_CELL_FURNITURE:
            raise ValueError(
                f"a {self.arrangement!r} arrangement places at most {MAX_CELL_FURNITURE} pieces "
                f"of furniture; obstacles = {self.obstacles}"
            )
        return self


def resolve_mesh(mesh: str) -> Path:
    """Path of a scene's `mesh`: an upload's stored file (`meshfiles`, an id "m-…") or a mesh
    inside `pybullet_data`."""
    if is_mesh_id(mesh):
        return uploaded_mesh_path(mesh)
    return resolve_data_file(mesh, MESH_SUFFIXES)


def resolve_urdf(urdf: str) -> Path:
    """Path of a URDF inside `pybullet_data`; anything that escapes that root is refused."""
    return resolve_data_file(urdf, (".urdf",))


def resolve_data_file(name: str, suffixes: tuple[str, ...]) -> Path:
    """Path of a file inside `pybullet_data` ending in one of `suffixes`; anything that
    escapes that root is refused."""
    root = Path(pybullet_data.getDataPath()).resolve()
    candidate = Path(name)
    kind = " or ".join(suffixes)
    if candidate.is_absolute() or ".." in candidate.parts or not name.lower().endswith(suffixes):
        raise InvalidInput(f"{name!r} must be a relative {kind} path inside pybullet_data")
    path = (root / candidate).resolve()
    if root not in path.parents or not path.is_file():
        raise InvalidInput(f"{name!r} is not a file in pybullet_data ({root})")
    return path


def quaternion_from_euler(roll: float, pitch: float, yaw: float) -> Quaternion:
    """PyBullet's `getQuaternionFromEuler`: R = Rz(yaw)·Ry(pitch)·Rx(roll), as [x, y, z, w]."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    )


def _place(
    rng: np.random.RandomState,
    count: int,
    draw: list[tuple[float, float]],
    fixed: list[np.ndarray],
    fixed_bounds: tuple[float, float],
    own_bounds: tuple[float, float],
    what: str,
) -> list[np.ndarray]:
    """The authors' rejection routine: a candidate must be ≥ min from every point and ≤ max
    from at least one, both against the `fixed` points and against earlier accepted ones."""
    accepted: list[np.ndarray] = []
    for _ in range(MAX_PLACEMENT_DRAWS):
        if len(accepted) == count:
            return accepted
        candidate = np.array([rng.uniform(lo, hi) for lo, hi in draw] + [0.0] * (3 - len(draw)))
        if not _admissible(candidate, fixed, fixed_bounds) or not _admissible(
            candidate, accepted, own_bounds
        ):
            continue
        accepted.append(candidate)
    raise InvalidInput(f"could not place {count} {what} in {MAX_PLACEMENT_DRAWS} draws")


def _admissible(
    candidate: np.ndarray, points: list[np.ndarray], bounds: tuple[float, float]
) -> bool:
    if not points:
        return True
    distances = np.linalg.norm(np.asarray(points) - candidate, axis=1)
    return bool(distances.min() >= bounds[0] and distances.min() <= bounds[1])


def generate_robots(
    rng: np.random.RandomState, spec: GenerateSpec
) -> tuple[list[Robot], list[np.ndarray]]:
    """The authors' first draws: the arms' bases (x, y, 0) and yaws, as `Robot`s and points."""
    bounds = ROBOT_DISTANCE_BOUNDS[spec.arrangement]
    xy = (-BASE_XY_RANGE, BASE_XY_RANGE)
    bases = _place(rng, spec.robots, [xy, xy], [], (0.0, math.inf), bounds, "robot bases")
    yaws = [float(rng.uniform(0, 2 * math.pi, size=3)[2]) for _ in bases]  # roll, pitch zeroed
    robots = [
        Robot(
            urdf=spec.urdf,
            base_position=(float(b[0]), float(b[1]), 0.0),
            base_orientation=quaternion_from_euler(0.0, 0.0, yaw),
        )
        for b, yaw in zip(bases, yaws, strict=True)
    ]
    return robots, bases


def generate_scene(spec: GenerateSpec) -> Scene:
    """The authors' environment for `spec` (bases, yaws, obstacle poses), fully expanded. The
    cell arrangements are furnished by `cells.generate_cell` (`spec.resolve_scene` picks)."""
    if spec.arrangement in CELL_ARRANGEMENTS:
        raise InvalidInput(f"arrangement {spec.arrangement!r} is cells.generate_cell's")
    rng = np.random.RandomState(spec.seed)
    robots, bases = generate_robots(rng, spec)
    oxy = (-OBSTACLE_XY_RANGE, OBSTACLE_XY_RANGE)
    centres = _place(
        rng,
        spec.obstacles,
        [oxy, oxy, OBSTACLE_Z_RANGE],
        bases,
        OBSTACLE_BASE_DISTANCE,
        OBSTACLE_SPACING,
        "obstacles",
    )
    obstacles: list[Obstacle] = []
    for index, centre in enumerate(centres):
        roll, pitch, yaw = rng.uniform(0, 2 * math.pi, size=3)
        pose = {
            "position": tuple(float(c) for c in centre),
            "orientation": quaternion_from_euler(float(roll), float(pitch), float(yaw)),
        }
        if index % 2 == 0:
            obstacles.append(BoxObstacle(half_extents=(OBSTACLE_SCALE,) * 3, **pose))
        else:
            obstacles.append(SphereObstacle(radius=OBSTACLE_SCALE, **pose))
    return Scene(robots=robots, obstacles=obstacles)
