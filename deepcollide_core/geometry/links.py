"""What PyBullet collides for each link of a URDF, as convex pieces in the link's URDF frame.

The frame is the one `SceneKinematics.link_frames` returns (the child link's joint frame; the
robot's base pose for the base link), so a piece placed with those frames sits where PyBullet
puts it: checked against `getClosestPoints` in the tests. PyBullet builds one convex hull per
mesh (per `o`/`g` group for OBJ) and collides it inflated by its URDF collision margin.
"""

from __future__ import annotations

import xml.etree.ElementTree as ElementTree
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deepcollide_core.errors import InvalidInput
from deepcollide_core.geometry.hulls import Hull, circle, fibonacci_sphere
from deepcollide_core.geometry.meshes import read_mesh
from deepcollide_core.rotations import rotation_from_rpy
from deepcollide_core.urdf import parse_urdf

__all__ = [
    "ConvexPiece",
    "HULL_MARGIN",
    "LinkGeometry",
    "link_geometries",
    "mesh_paths",
]

HULL_MARGIN = 0.001
"""PyBullet's URDF collision margin (metres): its reported distance between a link and an
obstacle is the hull's distance minus this, so the outer covering must cover hull ⊕ margin."""

_CIRCLE_POINTS = 64
_SPHERE_POINTS = 162
"""Polygon and polyhedron sizes for rounded primitives (cylinder; sphere and capsule ends)."""


@dataclass(frozen=True, eq=False)
class ConvexPiece:
    """One convex collision shape: `outer` contains it, `inner` lies inside it (metres).

    They coincide for meshes and boxes; rounded primitives get a circumscribed and an inscribed
    polytope. PyBullet collides the shape inflated by `margin`.
    """

    outer: Hull
    inner: Hull
    margin: float


@dataclass(frozen=True, eq=False)
class LinkGeometry:
    """The convex pieces of one link; `link` is PyBullet's index (-1 for the base link)."""

    name: str
    link: int
    pieces: list[ConvexPiece]


def link_geometries(path: Path) -> list[LinkGeometry]:
    """Every link of the URDF at `path`: the base link first, then PyBullet's link order."""
    base, joints = parse_urdf(path)
    root = ElementTree.parse(path).getroot()
    elements = {link.attrib["name"]: link for link in root.findall("link")}
    names = [base, *(joint.child_link for joint in joints)]
    return [
        LinkGeometry(
            name,
            index - 1,
            [piece for c in elements[name].findall("collision") for piece in _pieces(c, path)],
        )
        for index, name in enumerate(names)
    ]


def mesh_paths(path: Path) -> list[Path]:
    """Every collision mesh file the URDF at `path` refers to (sorted, for content hashing)."""
    root = ElementTree.parse(path).getroot()
    found = {
        _mesh_path(mesh.attrib["filename"], path) for mesh in root.iterfind("link/collision//mesh")
    }
    return sorted(found)


def _pieces(collision: ElementTree.Element, path: Path) -> list[ConvexPiece]:
    origin = collision.find("origin")
    xyz = _numbers(origin, "xyz", 3, 0.0)
    rotation = rotation_from_rpy(_triple(_numbers(origin, "rpy", 3, 0.0)))
    geometry = collision.find("geometry")
    shape = None if geometry is None or len(geometry) == 0 else geometry[0]
    if shape is None:
        raise InvalidInput(f"URDF {path}: a <collision> element has no geometry")
    return [
        ConvexPiece(
            outer=Hull.of_points(outer @ rotation.T + xyz),
            inner=Hull.of_points(inner @ rotation.T + xyz),
            margin=HULL_MARGIN,
        )
        for outer, inner in _shape_points(shape, path)
    ]


def _shape_points(shape: ElementTree.Element, path: Path) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per convex piece: (points whose hull contains it, points whose hull lies inside it)."""
    if shape.tag == "mesh":
        scale = _numbers(shape, "scale", 3, 1.0)
        pieces = read_mesh(_mesh_path(shape.attrib["filename"], path))
        return [(piece * scale, piece * scale) for piece in pieces]
    if shape.tag == "box":
        corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
        points = 0.5 * corners * _numbers(shape, "size", 3, 0.0)
        return [(points, points)]
    radius = float(_numbers(shape, "radius", 1, 0.0)[0])
    half = 0.5 * float(_numbers(shape, "length", 1, 0.0)[0])
    if shape.tag == "cylinder":
        ring = radius * circle(_CIRCLE_POINTS)
        inner = np.concatenate([np.c_[ring, np.full(len(ring), z)] for z in (-half, half)])
        grow = 1 / np.cos(np.pi / _CIRCLE_POINTS)
        return [(inner * [grow, grow, 1.0], inner)]
    if shape.tag in ("sphere", "capsule"):
        if shape.tag == "sphere":
            half = 0.0
        directions = fibonacci_sphere(_SPHERE_POINTS)
        grow = 1.0 / Hull.of_points(directions).inradius_about_origin
        ends = [np.array([0.0, 0.0, z]) for z in (-half, half)]
        inner = np.concatenate([radius * directions + end for end in ends])
        outer = np.concatenate([grow * radius * directions + end for end in ends])
        return [(outer, inner)]
    raise InvalidInput(f"URDF {path}: collision geometry <{shape.tag}> is not supported")


def _mesh_path(filename: str, urdf: Path) -> Path:
    """PyBullet's lookup: strip `package://`, then relative to the URDF, then minus the package."""
    relative = Path(filename.removeprefix("package://"))
    for candidate in (urdf.parent / relative, urdf.parent / Path(*relative.parts[1:])):
        if candidate.is_file():
            return candidate
    raise InvalidInput(f"URDF {urdf}: mesh {filename!r} not found")


def _numbers(
    element: ElementTree.Element | None, name: str, count: int, default: float
) -> np.ndarray:
    text = None if element is None else element.get(name)
    values = [default] * count if text is None else [float(v) for v in text.split()]
    if len(values) != count:
        raise InvalidInput(f"attribute {name}={text!r} must have {count} numbers")
    return np.array(values, dtype=np.float64)


def _triple(values: np.ndarray) -> tuple[float, float, float]:
    return (float(values[0]), float(values[1]), float(values[2]))
