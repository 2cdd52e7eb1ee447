"""Meshes a user uploads (`POST /meshes`): a scan, a CAD export, a bin that pybullet_data does
not ship. A scene names one by its id (`"mesh": "mesh-…"`, the content hash) wherever it could
name a pybullet_data mesh, and it collides as PyBullet collides any mesh file (one convex hull
per OBJ group, `scene.MeshObstacle`).

`check_mesh` reads the bytes as PyBullet would and refuses, with the reason, what it could not
collide or what passes the size limits, so nothing unreadable is stored. The files live in the
registry's `meshes/` directory; the processes that resolve scenes (the service, a worker and
the labelling processes it spawns) find it through `DEEPCOLLIDE_MESH_DIR`, which `use_mesh_dir`
sets, because a scene is validated wherever it is read, without a registry at hand.
Torch-free: the API imports it.
"""

from __future__ import annotations

import hashlib
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from deepcollide_core.errors import InvalidInput
from deepcollide_core.geometry.hulls import Hull
from deepcollide_core.geometry.meshes import parse_obj, parse_stl

__all__ = [
    "MAX_MESH_BYTES",
    "MAX_MESH_TRIANGLES",
    "MESH_DIR_ENV",
    "MESH_FORMATS",
    "MESH_ID_PATTERN",
    "MeshFormat",
    "MeshUpload",
    "check_mesh",
    "is_mesh_id",
    "uploaded_mesh_path",
    "use_mesh_dir",
]

MeshFormat = Literal["obj", "stl"]
MESH_FORMATS: tuple[MeshFormat, ...] = ("obj", "stl")
MESH_ID_PATTERN = r"^mesh-[0-9a-f]{16}$"
MAX_MESH_BYTES = 32 * 1024 * 1024
"""An OBJ of `MAX_MESH_TRIANGLES` triangles is about 10 MB; STL's 50 bytes a triangle fit too."""
MAX_MESH_TRIANGLES = 200_000
"""Twice the scaling benchmark's largest mesh: past it the labeller's per-triangle cost (PyBullet
closest points on a hull of that many vertices) dominates a job."""
MESH_DIR_ENV = "DEEPCOLLIDE_MESH_DIR"

_MESH_ID = re.compile(MESH_ID_PATTERN)


@dataclass(frozen=True)
class MeshUpload:
    """Checked mesh bytes: `format`, the convex `pieces` PyBullet will build, `triangles`."""

    data: bytes
    format: MeshFormat
    pieces: int
    vertices: int
    triangles: int

    @property
    def mesh_id(self) -> str:
        """Content hash of the format and the bytes: the same file is the same mesh."""
        return "mesh-" + hashlib.sha256(self.format.encode() + b"\0" + self.data).hexdigest()[:16]

    def info(self) -> dict[str, Any]:
        return {
            "mesh": self.mesh_id,
            "format": self.format,
            "bytes": len(self.data),
            "pieces": self.pieces,
            "vertices": self.vertices,
            "triangles": self.triangles,
        }


def check_mesh(data: bytes, format: MeshFormat) -> MeshUpload:
    """The upload if PyBullet can collide it and it is within the limits; `InvalidInput` with
    the reason otherwise."""
    if len(data) > MAX_MESH_BYTES:
        raise InvalidInput(f"a mesh is at most {MAX_MESH_BYTES} bytes; this one is {len(data)}")
    name = f"upload ({format})"
    if format == "stl":
        corners = parse_stl(data, name)
        pieces, triangles = [corners], len(corners) // 3
    else:
        obj = parse_obj(data.decode("utf-8", errors="replace"), name)
        pieces, triangles = obj.pieces, obj.triangles
    if triangles > MAX_MESH_TRIANGLES:
        raise InvalidInput(
            f"a mesh has at most {MAX_MESH_TRIANGLES} triangles; this one has {triangles}"
        )
    for index, piece in enumerate(pieces):
        try:
            Hull.of_points(piece)
        except InvalidInput:
            raise InvalidInput(
                f"piece {index} of the mesh (an OBJ group) is flat: its convex hull has no volume"
            ) from None
    vertices = sum(len(piece) for piece in pieces)
    return MeshUpload(data, format, len(pieces), vertices, triangles)


def is_mesh_id(name: str) -> bool:
    """Whether a scene's `mesh` names an upload rather than a pybullet_data file."""
    return _MESH_ID.fullmatch(name) is not None


def use_mesh_dir(directory: Path) -> None:
    """Resolve uploaded meshes in `directory` in this process and the ones it starts."""
    os.environ[MESH_DIR_ENV] = str(directory.resolve())


def uploaded_mesh_path(mesh_id: str) -> Path:
    """The stored file of an uploaded mesh; `InvalidInput` when it was never uploaded here."""
    directory = os.environ.get(MESH_DIR_ENV)
    if directory is None:
        raise InvalidInput(
            f"mesh {mesh_id!r} names an upload, and this process has no mesh directory "
            f"({MESH_DIR_ENV}, the registry's meshes/)"
        )
    for format in MESH_FORMATS:
        path = Path(directory) / f"{mesh_id}.{format}"
        if path.is_file():
            return path
    raise InvalidInput(f"mesh {mesh_id!r} has not been uploaded (POST /meshes)")
