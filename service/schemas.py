"""HTTP request and response models.

Requests are strict: unknown fields are rejected, floats must be finite JSON numbers (no `NaN`,
no `1e309`, no `"1.0"` strings, no booleans). The training body is core's `TrainingRequest`
itself, so the CLI, the worker and the API accept exactly the same document.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator
from pydantic_core import PydanticCustomError

from deepcollide_core.meshfiles import MeshFormat
from deepcollide_core.scene import Robot, Scene
from deepcollide_core.types import Device, FiniteFloat
from service.jobs import JobInfo

MAX_CONFIGURATIONS_CONTEXT = "max_configurations"
"""Validation-context key carrying the service's per-request configuration cap."""


class DecisionOptions(BaseModel):
    """What every prediction route needs besides its configurations: which model, where, and
    how probabilities become answers.

    Lax on purpose: the binary paths read these from query parameters, which are strings
    (`threshold=0.5`); the JSON bodies use strict subclasses.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    model_id: Annotated[str, Field(min_length=1, max_length=64)]
    device: Device | None = None
    """`None`: the service's default device."""
    threshold: Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)] | None = None
    """A configuration collides when P(collision) >= threshold (default 0.5)."""
    safety: Annotated[float, Field(gt=0.0, lt=1.0, allow_inf_nan=False)] | None = None
    """A target TPR whose threshold the model's calibration certified (e.g. 0.995); excludes
    `threshold`."""
    verify: bool = False
    """Re-check configurations in the model's uncertain band with PyBullet (exact answers)."""


class PredictOptions(DecisionOptions):
    """`POST /predict`'s options (the query parameters of its `.npy` form)."""

    return_probabilities: bool = False


class PredictRequest(PredictOptions):
    """`POST /predict` JSON body: options plus `configurations`, (n, dof) radians."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    configurations: Annotated[list[list[FiniteFloat]], Field(min_length=1)]
    return_gradient: bool = False
    """Add `gradient`, d(collision logit)/dq per configuration (JSON bodies only)."""

    @field_validator("configurations")
    @classmethod
    def _rectangular_and_capped(cls, rows: list[list[float]], info: ValidationInfo) -> Any:
        cap = (info.context or {}).get(MAX_CONFIGURATIONS_CONTEXT)
        if cap is not None and len(rows) > cap:
            raise PydanticCustomError(
                "too_long",
                "at most {cap} configurations per request, got {n}",
                {"cap": cap, "n": len(rows)},
            )
        width = len(rows[0])
        for index, row in enumerate(rows):
            if len(row) != width:
                raise PydanticCustomError(
                    "ragged_configurations",
                    "configuration {index} has {got} values, configuration 0 has {want}",
                    {"index": index, "got": len(row), "want": width},
                )
        return rows


MIN_RESOLUTION_RAD = 1e-4
"""Finer than any planner checks (0.1 mrad); bounds the point count before it is computed."""
MAX_RESOLUTION_RAD = 2 * math.pi
"""A step as long as a joint's whole range: endpoints only."""


class SegmentOptions(DecisionOptions):
    """`POST /predict/segments`' options (the query parameters of its `.npy` form)."""

    resolution: Annotated[
        float, Field(ge=MIN_RESOLUTION_RAD, le=MAX_RESOLUTION_RAD, allow_inf_nan=False)
    ] = 0.05
    """Largest joint step (radians) between checked points; both endpoints are checked."""
    earliest: bool = True
    """`first_collision` is each segment's smallest colliding fraction; false: any colliding
    point found first (enough for a planner that only asks "free?", and sooner)."""


Segment = Annotated[list[list[FiniteFloat]], Field(min_length=2, max_length=2)]
"""[q_start, q_end], each dof radians."""


class SegmentsRequest(SegmentOptions):
    """`POST /predict/segments` JSON body: options plus `segments`, (m, 2, dof) radians."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    segments: Annotated[list[Segment], Field(min_length=1)]


class PredictResponse(BaseModel):
    model_id: str
    device: Literal["cpu", "cuda"]
    collision: list[bool]
    probability: list[float] | None
    threshold: float
    """The decision threshold applied (from `threshold`, `safety` or the 0.5 default)."""
    verified: int
    """How many configurations PyBullet re-checked (verify mode); their answers are exact."""
    latency_ms: float
    """Server time from body received to answer ready (excludes network and encoding)."""
    gradient: list[list[float]] | None = None
    """With `return_gradient`: d(collision logit)/dq, (n, dof), per radian."""
    uncertified_terms: list[str] | None = None
    """At a safety level, the OR-terms (an arm against the obstacles, a pair of arms) it
    answers without a certificate of their own, covered only by the overall bound: empty when
    every term is certified; null when no safety level was asked."""


class SegmentsResponse(BaseModel):
    model_id: str
    device: Literal["cpu", "cuda"]
    free: list[bool]
    """Per segment: every checked point is free."""
    first_collision: list[float | None]
    """Per segment: the fraction (0..1) along it of its first colliding point (with
    `earliest: false`, of a colliding point), or null."""
    configurations: int
    """Points checked over all segments (endpoints included)."""
    verified: int
    """Of them, how many PyBullet re-checked (verify mode)."""
    threshold: float
    latency_ms: float
    uncertified_terms: list[str] | None = None
    """As `PredictResponse`'s: the OR-terms a safety level answers without a certificate."""


class SceneCreated(BaseModel):
    scene_id: str
    job_id: str
    model_id: str
    """Reserved at once (content hash of the request); `GET /models/{id}` answers once done."""


class JointLimits(BaseModel):
    lower: list[float]
    upper: list[float]


class SceneOut(BaseModel):
    scene_id: str
    scene: Scene
    """The explicit scene: a generated one comes back with every pose expanded."""
    dof: int
    joint_limits: JointLimits
    """Radians, robot-major, as predict's configurations are."""


class ModelMetrics(BaseModel):
    model_id: str
    evaluation: dict[str, Any] | None
    """The manifest's evaluation block, measured at training time."""
    serving: dict[str, Any]
    """Live counts and latency percentiles (ms, null before traffic) of this process."""


class PendingModel(BaseModel):
    """`GET /models/{id}` of a reserved id whose training job has not published it yet."""

    model_id: str
    status: Literal["pending"] = "pending"
    job: JobInfo
    """The job's status, stage and progress, as `GET /jobs/{job_id}` reports them."""


class DatasetCreated(BaseModel):
    dataset_id: str
    """Content hash of the robots, configurations and labels: uploading them again answers
    the same id and stores nothing new."""
    rows: int
    dof: int
    collision_rate: float


class DatasetOut(DatasetCreated):
    robots: list[Robot]


class MeshOut(BaseModel):
    mesh: str
    """Content hash of the file: what a scene's `{"shape": "mesh", "mesh": ...}` names."""
    format: MeshFormat
    bytes: int
    pieces: int
    """Convex hulls PyBullet collides (one per OBJ group)."""
    vertices: int
    triangles: int


class ModelDeleted(BaseModel):
    model_id: str
    deleted: Literal[True] = True


class Health(BaseModel):
    status: Literal["ok"] = "ok"


class Readiness(BaseModel):
    status: Literal["ready", "not ready"]
    checks: dict[str, bool]
    detail: str | None = None
    """Which checks fail (503 only)."""
