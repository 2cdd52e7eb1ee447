"""`POST /predict` and `POST /predict/segments`: JSON or `.npy` bodies in, JSON answers out.

Decoding and validation run per request, before the batcher, so one bad request is answered
422 on its own and never fails a batch shared with others. The `.npy` forms exist because
parsing 20k x 21 JSON numbers costs far more than the forward pass; their options are query
parameters (listed in the OpenAPI schema) and their answers are JSON too.

A small request is decoded, validated and (when no other request is in flight) answered on
the event loop: at batch 1 every thread hop and the micro-batch wait cost more than the work.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import partial
from typing import Any, Generic, Literal, TypeVar, cast

import anyio.to_thread
import numpy as np
from fastapi import APIRouter, HTTPException, Request, Response
from pydantic import BaseModel, ValidationError

from deepcollide_core.errors import InvalidInput
from deepcollide_core.predictor import Predictor, resolve_device
from deepcollide_core.segments import TooManyPoints, points_needed
from service.decoding import JSON_MEDIA_TYPE, NPY_MEDIA_TYPE, load_npy, located, media_type
from service.deps import READ_KEY_SECURITY, ServiceState, reader_state
from service.errors import error_responses, input_error
from service.schemas import (
    MAX_CONFIGURATIONS_CONTEXT,
    DecisionOptions,
    PredictOptions,
    PredictRequest,
    PredictResponse,
    SegmentOptions,
    SegmentsRequest,
    SegmentsResponse,
)

JSON_ONLY_OPTIONS = frozenset({"return_gradient"})
"""Options the `.npy` form refuses with a reason (instead of a bare "extra field")."""

# No FastAPI dependencies here (see `reader_state`): the routes check the read key themselves.
router = APIRouter(tags=["predict"], responses=error_responses(401))

INLINE_BODY_BYTES = 16 * 1024
"""Bodies up to this size are decoded and validated on the event loop, larger ones in a worker
thread: a thread hop costs more than ~30 JSON or ~90 `.npy` configurations of 21 joints."""

Options = TypeVar("Options", bound=DecisionOptions)
Result = TypeVar("Result")
Decoded = tuple[Options, np.ndarray]


@dataclass(frozen=True)
class Parsed(Generic[Options]):
    """A decoded request: its options, its array, and where the options came from."""

    options: Options
    array: np.ndarray
    where: str
    """"body" (JSON) or "query" (`.npy`): the `loc` prefix of the options' errors."""
    small: bool
    """At most `INLINE_BODY_BYTES`: its decoding and validation ran on the event loop."""


def encoded(answer: BaseModel) -> Response:
    """`answer` as its JSON response, encoded by pydantic at once: returned as a model, FastAPI
    would validate it against the route's `response_model` again and encode it in Python (a
    tenth of a batch-1 request's server time). The `response_model` still documents it."""
    return Response(answer.model_dump_json(), media_type=JSON_MEDIA_TYPE)


async def run_sized(small: bool, fn: Callable[..., Result], *args: Any) -> Result:
    """`fn(*args)` on the event loop for a small request, in a worker thread otherwise."""
    return fn(*args) if small else await anyio.to_thread.run_sync(fn, *args)


def _query_options(model: type[Options], query: Mapping[str, str]) -> Options:
    """The options of a `.npy` request from its query string (lax: values are strings)."""
    for name in query:
        if name in JSON_ONLY_OPTIONS:
            raise input_error(
                ["query", name],
                f"{name} is answered for JSON bodies only: send the configurations as JSON",
                "json_only",
            )
    try:
        return model.model_validate(dict(query))
    except ValidationError as exc:
        raise located(exc, "query") from None


def _json_body(model: type[Options], body: bytes, context: dict[str, Any] | None = None) -> Options:
    try:
        return model.model_validate_json(body, context=context)
    except ValidationError as exc:
        raise located(exc, "body") from None


def _predict_json(body: bytes, cap: int) -> Decoded[PredictOptions]:
    request = _json_body(PredictRequest, body, {MAX_CONFIGURATIONS_CONTEXT: cap})
    return request, np.asarray(request.configurations, dtype=np.float64)


def _predict_npy(body: bytes, query: Mapping[str, str], cap: int) -> Decoded[PredictOptions]:
    options = _query_options(PredictOptions, query)
    array = load_npy(body, 2, "(n, dof)")
    if len(array) > cap:
        raise input_error(
            ["body"], f"at most {cap} configurations per request, got {len(array)}", "too_long"
        )
    return options, array


def _segments_json(body: bytes) -> Decoded[SegmentOptions]:
    request = _json_body(SegmentsRequest, body)
    widths = {len(q) for segment in request.segments for q in segment}
    if len(widths) != 1:
        raise input_error(
            ["body", "segments"], "every configuration of every segment needs the same length"
        )
    return request, np.asarray(request.segments, dtype=np.float64)


def _segments_npy(body: bytes, query: Mapping[str, str]) -> Decoded[SegmentOptions]:
    options = _query_options(SegmentOptions, query)
    return options, load_npy(body, 3, "(m, 2, dof)")


async def decode(
    request: Request,
    from_json: Callable[[bytes], Decoded[Options]],
    from_npy: Callable[[bytes, Mapping[str, str]], Decoded[Options]],
) -> Parsed[Options]:
    """The request decoded by the route's JSON or `.npy` decoder (off the event loop unless
    the body is small); 415 for any other Content-Type."""
    kind = media_type(request)
    body = await request.body()
    small = len(body) <= INLINE_BODY_BYTES
    if kind == NPY_MEDIA_TYPE:
        options, array = await run_sized(small, from_npy, body, request.query_params)
        return Parsed(options, array, "query", small)
    if kind == JSON_MEDIA_TYPE:
        if request.query_params:
            name = next(iter(request.query_params))
            raise input_error(
                ["query", name], "query parameters go in the JSON body", "extra_forbidden"
            )
        options, array = await run_sized(small, from_json, body)
        return Parsed(options, array, "body", small)
    raise HTTPException(
        415, f"Content-Type must be {JSON_MEDIA_TYPE} or {NPY_MEDIA_TYPE}, got {kind!r}"
    )


async def target(
    state: ServiceState, options: DecisionOptions, where: str
) -> tuple[Predictor, str, float]:
    """(predictor, device, decision threshold) of a request, each refusal a 422 naming its
    option: an absent CUDA device, an uncertifiable safety target, verify without geometry."""
    try:
        device = resolve_device(options.device or state.settings.device)
    except InvalidInput as exc:
        raise input_error([where, "device"], str(exc)) from None
    predictor = await state.cache.aget(options.model_id, device)
    try:
        threshold = predictor.threshold_for(options.safety, options.threshold)
    except InvalidInput as exc:
        raise input_error([where, "safety"], str(exc)) from None
    source = predictor.manifest.request.dataset.source
    if options.verify and source is not None:  # (a model without a band re-checks every row)
        raise input_error(
            [where, "verify"],
            f"model {options.model_id} learned from uploaded labels (dataset {source}): there "
            "is no scene geometry for PyBullet to re-check; ask without verify",
        )
    return predictor, device, threshold


def _uncertified(predictor: Predictor, safety: float | None) -> list[str] | None:
    """A response's `uncertified_terms`: None without a safety level (`target` has refused
    the levels the model cannot answer)."""
    return None if safety is None else predictor.uncertified_terms(safety)


def _points(segments: np.ndarray, resolution: float) -> float:
    """The points `check_segments` would answer at most; inf where they cannot be counted
    (non-finite values: `check_segments` then says what is wrong)."""
    try:
        return points_needed(segments, resolution)
    except InvalidInput:
        return math.inf


def _openapi(body: type[BaseModel], options: type[BaseModel], npy: str) -> dict[str, Any]:
    """Both body forms, the `.npy` form's query parameters (one per option field), and the
    read key the route checks itself."""
    schema = options.model_json_schema()
    required = set(schema.get("required", ()))
    parameters = [
        {
            "name": name,
            "in": "query",
            "required": False,
            "schema": field,
            "description": (
                f"`{NPY_MEDIA_TYPE}` bodies only{' (required there)' if name in required else ''}"
                f": {field.get('description', name)}"
            ),
        }
        for name, field in schema["properties"].items()
    ]
    return {
        "security": READ_KEY_SECURITY,
        "parameters": parameters,
        "requestBody": {
            "required": True,
            "content": {
                JSON_MEDIA_TYPE: {"schema": body.model_json_schema()},
                NPY_MEDIA_TYPE: {
                    "schema": {"type": "string", "format": "binary"},
                    "description": f"np.save bytes of an {npy} float32/float64 array; the "
                    "options as query parameters",
                },
            },
        },
    }


@router.post(
    "/predict",
    response_model=PredictResponse,
    openapi_extra=_openapi(PredictRequest, PredictOptions, "(n, dof)"),
    responses=error_responses(404, 409, 415, 422, 503),
)
async def predict(request: Request) -> Response:
    """Collision flags for a batch of configurations (radians, robot-major); with
    `return_gradient` (JSON only) also d(collision logit)/dq per configuration."""
    started = time.perf_counter()
    state = reader_state(request)
    cap = state.settings.max_batch_configurations
    parsed = await decode(request, partial(_predict_json, cap=cap), partial(_predict_npy, cap=cap))
    options, q, where = parsed.options, parsed.array, parsed.where
    predictor, device, threshold = await target(state, options, where)
    try:
        validated = await run_sized(parsed.small, predictor.validate, q)
    except InvalidInput as exc:
        raise input_error(
            ["body"] if where == "query" else ["body", "configurations"], str(exc)
        ) from None
    gradient = None
    if isinstance(options, PredictRequest) and options.return_gradient:
        loop = asyncio.get_running_loop()
        gradient = loop.run_in_executor(state.executor, predictor.logit_gradient, validated)
    batcher = state.batcher(predictor, options.safety is not None)
    result = await batcher.submit(validated, alone=await state.alone())
    if options.verify:  # PyBullet re-checks the uncertain band, off the event loop
        answer = await anyio.to_thread.run_sync(
            predictor.decide, validated, result.values, threshold, True
        )
    else:
        answer = predictor.decide(validated, result.values, threshold)
    slopes = (await gradient)[1].tolist() if gradient is not None else None
    verified = int(answer.verified.sum())
    latency_s = time.perf_counter() - started
    state.metrics.observe_request(
        options.model_id, device, len(q), result.queue_wait_s, latency_s, verified
    )
    return encoded(
        PredictResponse(
            model_id=options.model_id,
            device=cast(Literal["cpu", "cuda"], device),
            collision=answer.collision.tolist(),
            probability=answer.probability.tolist() if options.return_probabilities else None,
            threshold=threshold,
            verified=verified,
            latency_ms=round(latency_s * 1e3, 4),
            gradient=slopes,
            uncertified_terms=_uncertified(predictor, options.safety),
        )
    )


@router.post(
    "/predict/segments",
    response_model=SegmentsResponse,
    openapi_extra=_openapi(SegmentsRequest, SegmentOptions, "(m, 2, dof)"),
    responses=error_responses(404, 409, 415, 422, 503),
)
async def predict_segments(request: Request) -> Response:
    """Edge checks for planners: each straight segment [q_start, q_end] is sampled at most
    `resolution` rad apart per joint (endpoints included) and every point answered in one
    batch; a segment is free iff all its points are."""
    started = time.perf_counter()
    state = reader_state(request)
    parsed = await decode(request, _segments_json, _segments_npy)
    options, segments, where = parsed.options, parsed.array, parsed.where
    predictor, device, _ = await target(state, options, where)  # refusals first
    check = partial(
        predictor.check_segments,
        segments,
        options.resolution,
        threshold=options.threshold,
        safety=options.safety,
        verify=options.verify,
        earliest=options.earliest,
        max_points=state.settings.max_segment_points,
    )
    # PyBullet's re-checks (verify) take unbounded time: never on the event loop.
    small = not options.verify and (
        _points(segments, options.resolution) <= state.settings.inline_max_configurations
    )
    try:
        if small and await state.alone():
            answer = check()
        else:
            answer = await asyncio.get_running_loop().run_in_executor(state.executor, check)
    except TooManyPoints as exc:
        raise input_error(
            ["body"] if where == "query" else ["body", "segments"],
            f"{exc} (this service's cap, DEEPCOLLIDE_MAX_SEGMENT_POINTS)",
            "too_long",
        ) from None
    except InvalidInput as exc:
        raise input_error(
            ["body"] if where == "query" else ["body", "segments"], str(exc)
        ) from None
    latency_s = time.perf_counter() - started
    state.metrics.observe_request(
        options.model_id, device, answer.configurations, 0.0, latency_s, answer.verified
    )
    return encoded(
        SegmentsResponse(
            model_id=options.model_id,
            device=cast(Literal["cpu", "cuda"], device),
            free=answer.free.tolist(),
            first_collision=answer.first_collision,
            configurations=answer.configurations,
            verified=answer.verified,
            threshold=answer.threshold,
            latency_ms=round(latency_s * 1e3, 4),
            uncertified_terms=_uncertified(predictor, options.safety),
        )
    )
