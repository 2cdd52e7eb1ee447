"""`POST /meshes` (store a mesh file a scene can name) and `GET /meshes/{id}`.

The body is the file itself (`.obj` or `.stl`, `?format=` says which). It is read as PyBullet
will collide it before anything is stored (`meshfiles.check_mesh`), so a refused file leaves
the registry as it was; the answer's `mesh` id goes where a scene names a mesh
(`{"shape": "mesh", "mesh": "mesh-…", ...}`).
"""

from __future__ import annotations

from typing import Annotated

import anyio.to_thread
from fastapi import APIRouter, Path, Query, Request

from deepcollide_core.errors import InvalidInput
from deepcollide_core.meshfiles import MESH_ID_PATTERN, MeshFormat, check_mesh
from service.deps import ApiKeyDep, ReadKeyDep, StateDep
from service.errors import error_responses, input_error
from service.schemas import MeshOut

router = APIRouter(tags=["meshes"], dependencies=[ReadKeyDep], responses=error_responses(401))

_OPENAPI = {
    "requestBody": {
        "required": True,
        "content": {
            "application/octet-stream": {
                "schema": {"type": "string", "format": "binary", "description": "the mesh file"}
            }
        },
    }
}


@router.post(
    "/meshes",
    status_code=201,
    response_model=MeshOut,
    dependencies=[ApiKeyDep],
    openapi_extra=_OPENAPI,
    responses=error_responses(401, 413, 422),
)
async def create_mesh(
    request: Request, state: StateDep, format: Annotated[MeshFormat, Query()] = "obj"
) -> MeshOut:
    """Store a mesh (a scan, a CAD export) that scenes then name by the returned id."""
    data = await request.body()
    try:
        upload = await anyio.to_thread.run_sync(check_mesh, data, format)
    except InvalidInput as exc:
        raise input_error(["body"], str(exc)) from None
    info = await anyio.to_thread.run_sync(state.registry.put_mesh, upload)
    return MeshOut.model_validate(info)


@router.get("/meshes/{mesh_id}", response_model=MeshOut, responses=error_responses(404, 409, 422))
async def read_mesh(
    mesh_id: Annotated[str, Path(pattern=MESH_ID_PATTERN)], state: StateDep
) -> MeshOut:
    """An uploaded mesh's format, size, convex pieces and triangles."""
    info = await anyio.to_thread.run_sync(state.registry.mesh_info, mesh_id)
    return MeshOut.model_validate(info)
