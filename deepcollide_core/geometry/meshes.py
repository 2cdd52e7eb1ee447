"""Vertices of STL (binary and ASCII) and Wavefront OBJ meshes.

Only vertices matter: PyBullet collides the convex hull of a non-static link's mesh, so faces,
normals and materials are ignored. An OBJ is split into its `o`/`g` groups because PyBullet
builds one convex hull per group (a compound shape), not one hull of the whole file.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deepcollide_core.errors import InvalidInput

__all__ = [
    "ObjMesh",
    "parse_obj",
    "parse_stl",
    "read_mesh",
    "read_obj",
    "read_stl",
]

_STL_HEADER_BYTES = 80
_STL_TRIANGLE = np.dtype([("normal", "<f4", 3), ("vertices", "<f4", (3, 3)), ("attribute", "<u2")])


def read_stl(path: Path) -> np.ndarray:
    """Every triangle corner of an STL file, (3·triangles, 3) float64 (duplicates kept)."""
    return parse_stl(path.read_bytes(), str(path))


def parse_stl(data: bytes, name: str) -> np.ndarray:
    """`read_stl` of a file's bytes; `name` is what an error calls it."""
    if len(data) >= _STL_HEADER_BYTES + 4:
        (count,) = struct.unpack("<I", data[_STL_HEADER_BYTES : _STL_HEADER_BYTES + 4])
        # The size test, not the "solid" prefix, decides: binary exporters often start with it.
        if len(data) == _STL_HEADER_BYTES + 4 + count * _STL_TRIANGLE.itemsize:
            body = data[_STL_HEADER_BYTES + 4 :]
            triangles = np.frombuffer(body, dtype=_STL_TRIANGLE, count=count)
            return _checked(triangles["vertices"].reshape(-1, 3).astype(np.float64), name)
    words = data.decode("ascii", errors="replace").split()
    try:
        corners = [
            [float(w) for w in words[i + 1 : i + 4]]
            for i, word in enumerate(words)
            if word == "vertex"
        ]
        table = np.array(corners, dtype=np.float64).reshape(-1, 3)
    except ValueError as exc:
        raise InvalidInput(f"mesh {name}: not a binary or ASCII STL ({exc})") from None
    return _checked(table, name)


def read_obj(path: Path) -> list[np.ndarray]:
    """Vertices used by the faces of each `o`/`g` group of an OBJ file, one (m, 3) per group."""
    return parse_obj(path.read_text(errors="replace"), str(path)).pieces


@dataclass(frozen=True)
class ObjMesh:
    """What PyBullet collides of an OBJ file: `pieces` (one vertex set per group) and the
    number of `triangles` its faces make (a k-gon counts k − 2)."""

    pieces: list[np.ndarray]
    triangles: int


def parse_obj(text: str, name: str) -> ObjMesh:
    """`read_obj` of a file's text, with its triangle count; `name` is what an error calls it."""
    vertices: list[list[float]] = []
    groups: list[list[int]] = [[]]
    triangles = 0
    try:
        for line in text.splitlines():
            parts = line.split()
            if not parts:
                continue
            if parts[0] == "v":
                vertices.append([float(v) for v in parts[1:4]])
            elif parts[0] in ("o", "g") and groups[-1]:
                groups.append([])
            elif parts[0] == "f":
                triangles += max(len(parts) - 3, 0)
                for corner in parts[1:]:
                    index = int(corner.split("/")[0])
                    groups[-1].append(index - 1 if index > 0 else len(vertices) + index)
        table = np.array(vertices, dtype=np.float64).reshape(-1, 3)
        pieces = [_checked(table[np.unique(group)], name) for group in groups if group]
    except (ValueError, IndexError) as exc:
        raise InvalidInput(
            f"mesh {name}: not a Wavefront OBJ its faces can be read from ({exc})"
        ) from None
    if not pieces:
        raise InvalidInput(f"mesh {name} has no faces")
    return ObjMesh(pieces, triangles)


def read_mesh(path: Path) -> list[np.ndarray]:
    """Vertex sets of a mesh file, one per convex piece PyBullet builds from it."""
    suffix = path.suffix.lower()
    if not path.is_file():
        raise InvalidInput(f"mesh {path} does not exist")
    if suffix == ".stl":
        return [read_stl(path)]
    if suffix == ".obj":
        return read_obj(path)
    raise InvalidInput(f"mesh {path}: only .stl and .obj collision meshes are supported")


def _checked(vertices: np.ndarray, name: str) -> np.ndarray:
    if len(vertices) < 4 or not np.isfinite(vertices).all():
        raise InvalidInput(f"mesh {name} has fewer than 4 finite vertices")
    return vertices
