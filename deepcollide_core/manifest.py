"""The manifest of a published model: what it is, where it came from and how it scored.

The pipeline writes it, the registry stores it as JSON beside the weights, and the predictor,
the service, the CLI and sweeps read it, all through `Manifest`. Its fields are typed where
code reads them; keys it does not know (added by hand, or by a later minor version) are kept,
and every part writes back exactly the keys it was read with, so a manifest round-trips.

`schema_version` names the layout. Manifests written before the field existed have none and
are version 1; a later version is refused with `IncompatibleModel` (HTTP 409) naming it.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SerializationInfo,
    SerializerFunctionWrapHandler,
    ValidationError,
    field_serializer,
    model_serializer,
)

from deepcollide_core.errors import IncompatibleModel
from deepcollide_core.spec import TrainingRequest

__all__ = [
    "MANIFEST_SCHEMA_VERSION",
    "DtypeScore",
    "Evaluation",
    "InferenceSeconds",
    "JointLimits",
    "Manifest",
    "OperatingPoint",
    "Record",
    "ServingDtype",
    "Sizes",
    "VerificationBand",
]

MANIFEST_SCHEMA_VERSION = 1
"""The layout this library writes and reads; bump it when a reader could misread the old one."""


class Record(BaseModel):
    """A frozen part of a manifest that keeps unknown keys and writes back the keys it was
    given: a field absent on disk stays absent (its default is not added), a null stays null."""

    model_config = ConfigDict(frozen=True, extra="allow", populate_by_name=True)

    @model_serializer(mode="wrap")
    def _given_keys(
        self, handler: SerializerFunctionWrapHandler, info: SerializationInfo
    ) -> dict[str, Any]:
        data: dict[str, Any] = handler(self)
        fields = type(self).model_fields
        given = set(self.model_extra or {})
        for name in self.model_fields_set & fields.keys():
            alias = fields[name].alias
            given.add(alias if info.by_alias and alias else name)
        return {key: value for key, value in data.items() if key in given}


class JointLimits(Record):
    lower: list[float]
    upper: list[float]


class Sizes(Record):
    train: int
    validation: int
    test: int


class OperatingPoint(Record):
    """A stored safety level: the highest threshold whose TPR is certified to reach
    `target_tpr` (calibration.py); None when the calibration split could not certify it, with
    `labels_to_certify` saying how many calibration labels would. `confidence` is the joint
    level of its overall and per-term bounds, `bound_confidence` each one's (stored since
    the bounds are joint; older points state 95 % per bound). `terms_too_rare_to_certify`:
    the OR-terms it answers without a certificate of their own (`decision.uncertified_terms`;
    absent in points stored before terms were certified)."""

    target_tpr: float
    threshold: float | None
    positives: int | None = None
    labels_to_certify: int | None = None
    confidence: float | None = None
    bound_confidence: float | None = None
    terms_too_rare_to_certify: list[str] | None = None


class VerificationBand(Record):
    """Probabilities in [lower, upper] are re-checked by PyBullet in verified mode."""

    lower: float
    upper: float
    threshold: float


class DtypeScore(Record):
    accuracy: float
    seconds_per_config: float


class ServingDtype(Record):
    """The dtype the fast path serves in, and the measurements it was chosen on."""

    dtype: Literal["float32", "bfloat16"]
    float32: DtypeScore | None = None
    bfloat16: DtypeScore | None = None


class InferenceSeconds(Record):
    """Seconds per configuration of one batched forward pass, by device."""

    cpu: float | None = None
    cuda: float | None = None


class Evaluation(Record):
    """Scores measured at training time: validation always, test figures with a test split."""

    validation_accuracy: float | None = None
    validation_size: int | None = None
    train_size: int | None = None
    train_seconds: float | None = None
    pybullet_seconds_per_config: float | None = None
    accuracy: float | None = None
    tpr: float | None = None
    tnr: float | None = None
    balanced_accuracy: float | None = None
    majority_accuracy: float | None = None
    test_collision_rate: float | None = None
    test_size: int | None = None
    confusion: dict[str, int] | None = None
    inference_seconds_per_config: InferenceSeconds | None = None
    serving_dtype: ServingDtype | None = None
    calibration_size: int | None = None
    term_top_up_rows: int | None = None
    """Calibration rows drawn after the split for rare OR-terms and the overall bound
    (`labeling.term_top_up`)."""
    term_top_up_labels: int | None = None
    """How many of them PyBullet labelled: those the model does not prove colliding."""
    term_margins_m: dict[str, float] | None = None
    """A links model's clearance margin per OR-term, chosen on the calibration rows
    (`termmargins.fit_term_margins`); terms not named have none."""
    certification: dict[str, Any] | None = None
    """What the operating points are certified on (`pipeline.evaluate`): distribution, pass
    and dtype, the joint and per-bound confidence, the rows of the fit and certify parts of
    the calibration stream; absent in manifests stored before margins and bounds were split."""
    operating_points: list[OperatingPoint] = []
    verification_band: VerificationBand | None = None


class Manifest(Record):
    """Everything the registry stores about a model besides its tensors."""

    schema_version: int = MANIFEST_SCHEMA_VERSION
    model_id: str
    kind: str
    params: dict[str, Any]
    scene_id: str
    request: TrainingRequest
    job_id: str | None
    dof: int
    joint_limits: JointLimits
    term_names: list[str]
    architecture: dict[str, Any] = Field(alias="model_config")
    """`models.export_model`'s config: what `import_model` rebuilds the network from."""
    sizes: Sizes
    training: dict[str, Any]
    evaluation: Evaluation
    versions: dict[str, str]
    sha256: str | None = None
    """Of the weights file; set by the registry when it publishes."""
    created_at: str | None = None
    """ISO 8601 UTC; set by the registry when it publishes."""

    @field_serializer("request")
    def _request_json(self, request: TrainingRequest) -> dict[str, Any]:
        """The request as it is sent (every field, JSON types), whatever was passed in."""
        return request.model_dump(mode="json")

    @classmethod
    def parse(cls, data: object, model_id: str) -> Manifest:
        """A stored manifest, or IncompatibleModel saying which version or field does not fit."""
        version = data.get("schema_version", 1) if isinstance(data, dict) else None
        if version != MANIFEST_SCHEMA_VERSION:
            raise IncompatibleModel(
                f"model {model_id}: manifest schema version {version!r}; this library reads "
                f"version {MANIFEST_SCHEMA_VERSION}"
            )
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            problems = "; ".join(
                f"{'.'.join(str(part) for part in error['loc'])}: {error['msg']}"
                for error in exc.errors(include_input=False)
            )
            raise IncompatibleModel(
                f"model {model_id}: manifest (schema version {version}) does not fit: {problems}"
            ) from None

    def to_json(self) -> dict[str, Any]:
        """The stored form: JSON-ready Python values, keys as on disk (`model_config`)."""
        return self.model_dump(by_alias=True)
