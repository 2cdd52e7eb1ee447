"""`POST /scenes` (queue a training job), `GET /scenes/{id}`, `GET /scenes/{id}/image`."""

from __future__ import annotations

import json
from typing import Annotated, Any

import anyio.to_thread
from fastapi import APIRouter, Depends, HTTPException, Path, Query, Request, Response
from pydantic import ValidationError

from deepcollide_core.errors import InvalidInput
from deepcollide_core.kinematics import SceneKinematics
from deepcollide_core.registry import DATASET_ID, SCENE_ID, Registry
from deepcollide_core.render import render_scene_png
from deepcollide_core.spec import TrainingRequest, resolve_scene
from deepcollide_core.uploads import complete_request
from service.decoding import located, media_type
from service.deps import ApiKeyDep, ReadKeyDep, StateDep
from service.errors import TooManyJobs, error_responses, input_error
from service.schemas import JointLimits, SceneCreated, SceneOut

router = APIRouter(tags=["scenes"], dependencies=[ReadKeyDep], responses=error_responses(401))

SceneId = Annotated[str, Path(pattern=SCENE_ID.pattern)]


def _require_json(request: Request) -> None:
    """415 for a body that is not declared JSON: validating the raw bytes would answer a 422
    "Input should be a valid dictionary", which hides the actual mistake."""
    kind = media_type(request)
    if kind != "application/json" and not kind.endswith("+json"):
        raise HTTPException(415, f"Content-Type must be application/json, got {kind!r}")


def _inline(schema: Any, defs: dict[str, Any]) -> Any:
    """`schema` with every `#/$defs/...` reference replaced by its definition (the request
    body is documented inline: `$defs` mean nothing inside an OpenAPI document)."""
    if isinstance(schema, dict):
        ref = schema.get("$ref")
        if isinstance(ref, str) and ref.startswith("#/$defs/"):
            return _inline(defs[ref.removeprefix("#/$defs/")], defs)
        return {key: _inline(value, defs) for key, value in schema.items() if key != "$defs"}
    if isinstance(schema, list):
        return [_inline(item, defs) for item in schema]
    return schema


def _body_schema() -> dict[str, Any]:
    schema = TrainingRequest.model_json_schema()
    body: dict[str, Any] = _inline(schema, schema.get("$defs", {}))
    body["required"] = [name for name in body.get("required", []) if name != "scene"]
    body["properties"]["scene"]["description"] = (
        "Required, unless `dataset.from` names an uploaded dataset: its robots are the scene."
    )
    return body


def _uploaded_source(body: bytes) -> str | None:
    """`dataset.from` of a JSON body, when it names one (anything else is left to the
    request's validation)."""
    try:
        data = json.loads(body)
    except (ValueError, RecursionError):
        return None
    dataset = data.get("dataset") if isinstance(data, dict) else None
    source = dataset.get("from") if isinstance(dataset, dict) else None
    return source if isinstance(source, str) else None


def _training_request(body: bytes, registry: Registry) -> TrainingRequest:
    """The body as a `TrainingRequest`; one naming an uploaded dataset gets its scene (the
    upload's robots) and split sizes from that dataset (`uploads.complete_request`)."""
    source = _uploaded_source(body)
    try:
        if source is None:
            return TrainingRequest.model_validate_json(body)
        if not DATASET_ID.fullmatch(source):
            raise input_error(
                ["body", "dataset", "from"], f"dataset id {source!r} is not {DATASET_ID.pattern}"
            )
        return complete_request(json.loads(body), registry.get_dataset(source))
    except ValidationError as exc:
        raise located(exc, "body") from None
    except InvalidInput as exc:
        raise input_error(["body", "dataset"], str(exc)) from None


@router.post(
    "/scenes",
    status_code=202,
    response_model=SceneCreated,
    dependencies=[ApiKeyDep, Depends(_require_json)],
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"application/json": {"schema": _body_schema()}},
        }
    },
    responses=error_responses(401, 404, 409, 415, 422, 429, 503),
)
async def create_scene(request: Request, state: StateDep) -> SceneCreated:
    """Store the scene and queue its training; the model id is reserved at once.

    The body is a training request (scene, dataset, model). With `{"dataset": {"from":
    "<dataset_id>"}}` the model learns from an uploaded dataset (`POST /datasets`) instead of
    PyBullet labels: no `scene` (the upload's robots are the scene), kind `deepcollide` by
    default. A request whose model is already published is still accepted (202): its job
    finishes at once, since training is idempotent by content hash, and it does not count
    against the cap. A dataset whose labelling could exceed `max_labelled_rows` is a 422.
    """
    settings = state.settings
    body = await request.body()
    training = await anyio.to_thread.run_sync(_training_request, body, state.registry)
    rows = training.dataset.labelled_rows_upper_bound()
    if rows.total > settings.max_labelled_rows:
        raise input_error(
            ["body", "dataset"],
            f"PyBullet would label up to {rows.breakdown()} configurations; this service labels "
            f"at most {settings.max_labelled_rows} per request (DEEPCOLLIDE_MAX_LABELLED_ROWS)",
            "too_large",
        )
    scene = await anyio.to_thread.run_sync(resolve_scene, training.scene)
    scene_id = await anyio.to_thread.run_sync(state.registry.put_scene, scene)
    model_id = training.model_id
    published = await anyio.to_thread.run_sync(state.registry.has_model, model_id)
    async with state.admission:
        if not published:
            queued = await anyio.to_thread.run_sync(state.jobs.queued_count)
            if queued >= settings.max_queued_jobs:
                raise TooManyJobs(f"{queued} training jobs are already queued; retry later")
        job_id = await anyio.to_thread.run_sync(state.jobs.submit, training)
    return SceneCreated(scene_id=scene_id, job_id=job_id, model_id=model_id)


@router.get("/scenes/{scene_id}", response_model=SceneOut, responses=error_responses(404, 409, 422))
async def read_scene(scene_id: SceneId, state: StateDep) -> SceneOut:
    """The explicit scene with its dof and joint limits (radians, robot-major)."""
    scene = await anyio.to_thread.run_sync(state.registry.get_scene, scene_id)
    kinematics = await anyio.to_thread.run_sync(SceneKinematics.from_scene, scene)
    return SceneOut(
        scene_id=scene_id,
        scene=scene,
        dof=kinematics.dof,
        joint_limits=JointLimits(lower=kinematics.lower.tolist(), upper=kinematics.upper.tolist()),
    )


@router.get(
    "/scenes/{scene_id}/image",
    response_class=Response,
    responses={200: {"content": {"image/png": {}}}, **error_responses(404, 409, 422)},
)
async def read_scene_image(
    scene_id: SceneId,
    state: StateDep,
    width: Annotated[int, Query(ge=16, le=2048)] = 640,
    height: Annotated[int, Query(ge=16, le=2048)] = 480,
) -> Response:
    """A PNG rendering of the scene, arms at zero configuration."""
    scene = await anyio.to_thread.run_sync(state.registry.get_scene, scene_id)
    png = await anyio.to_thread.run_sync(render_scene_png, scene, width, height)
    return Response(content=png, media_type="image/png")
