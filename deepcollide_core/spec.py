"""The training request: which scene, which data, which model. Shared by CLI, worker and API.

Every model here rejects unknown fields, so a typo in a parameter name is an error instead
of a silently ignored setting. A request's content hash is its model id: the same request
(seeded end to end) always produces the same model, so re-running it publishes nothing new.
"""

from __future__ import annotations

import hashlib
import math
from typing import Annotated, Any, Literal, NamedTuple

from pydantic import ConfigDict, Field, Strict, model_validator
from pydantic_core import to_json

from deepcollide_core.cells import generate_cell
from deepcollide_core.geometry.obstacles import object_pieces
from deepcollide_core.scene import (
    CELL_ARRANGEMENTS,
    GenerateSpec,
    MeshObstacle,
    Scene,
    generate_scene,
)
from deepcollide_core.types import FiniteFloat, StrictModel

__all__ = [
    "DATASET_ID_PATTERN",
    "LabelledRows",
    "MAX_TEST_SAMPLES",
    "MAX_TRAIN_SAMPLES",
    "MODEL_PARAMS",
    "BudgetSpec",
    "DEFAULT_DATASETS",
    "DEFAULT_MODEL_KIND",
    "CompositeParams",
    "CompositeSpec",
    "DatasetSpec",
    "DeepCollideParams",
    "DeepCollideSpec",
    "FastronParams",
    "FastronSpec",
    "Features",
    "GeneratedScene",
    "LinksParams",
    "LinksSpec",
    "ModelKind",
    "ModelSpec",
    "PairFeatures",
    "Recipe",
    "Sampling",
    "SceneSource",
    "Seed",
    "SpheresParams",
    "SpheresSpec",
    "TERM_TOP_UP_FACTOR",
    "TrainingRequest",
    "UPLOAD_KINDS",
    "resolve_scene",
]

Seed = Annotated[int, Strict(), Field(ge=0, lt=2**32)]

MAX_TRAIN_SAMPLES = 2_000_000
MAX_TEST_SAMPLES = 200_000
DATASET_ID_PATTERN = r"^d-[0-9a-f]{16}$"
"""An uploaded dataset's id: a content hash of its configurations, labels and robots."""
TERM_TOP_UP_FACTOR = 30
"""A term top-up labels at most this many times the calibration split's rows more: a pair of
arms colliding in 0.2 % of configurations then still reaches ~1 000 positives, enough for a
99 % bound that survives a few misses (with ~400 positives a single miss breaks it)."""


class GeneratedScene(StrictModel):
    """`{"generate": {...}}`: a scene from the paper's generator."""

    generate: GenerateSpec


SceneSource = GeneratedScene | Scene

Sampling = Literal["uniform", "rejection", "combo"]


class BudgetSpec(StrictModel):
    """Label in growing rounds until a time or accuracy budget is met (deepcollide_core/budget.py).

    The first round is `DatasetSpec.train` rows; each later round grows the training set by
    `growth`×, up to `max_train`, and the model is retrained from scratch on it. Every round is
    scored on the same validation rows: the last `validation_fraction` of the first, uniform
    round. Labeling stops at the first of: validation accuracy ≥ `target_accuracy`; the next
    round predicted (the last round's cost scaled by its size) to end past `seconds` of
    labeling + training; a round improving validation accuracy by less than `plateau` (None:
    never); `max_train` reached. The first round always runs; the best round on validation
    is kept.

    `active` (Fastron's idea, for networks): `active_fraction` of each later round's new rows
    go where the current model is unsure — the uniform candidates with the smallest |p − 0.5|,
    and Gaussian perturbations (std `perturbation` radians, clipped to the joint limits) of
    the training rows it gets wrong; the rest are the next uniform rows. The test split stays
    uniform.

    A `seconds` budget makes the model depend on the machine's speed and load. The model id is
    still the request's hash, so re-running a request returns the model published first and
    publishes nothing new.
    """

    seconds: Annotated[FiniteFloat, Field(gt=0.0, le=7 * 86_400.0)] | None = None
    target_accuracy: Annotated[FiniteFloat, Field(gt=0.0, le=1.0)] | None = None
    max_train: Annotated[int, Strict(), Field(ge=10, le=MAX_TRAIN_SAMPLES)] = 100_000
    growth: Annotated[FiniteFloat, Field(ge=1.1, le=10.0)] = 2.0
    plateau: Annotated[FiniteFloat, Field(ge=0.0, lt=1.0)] | None = 0.002
    active: bool = False
    active_fraction: Annotated[FiniteFloat, Field(gt=0.0, le=1.0)] = 0.5
    perturbation: Annotated[FiniteFloat, Field(gt=0.0, le=math.pi)] = 0.1

    @model_validator(mode="after")
    def _has_a_limit(self) -> BudgetSpec:
        if self.seconds is None and self.target_accuracy is None:
            raise ValueError("a budget needs `seconds`, `target_accuracy` or both")
        return self


class LabelledRows(NamedTuple):
    """The most configurations PyBullet labels for one dataset, split by split: what a
    service's per-request cap (`max_labelled_rows`) is checked against."""

    train: int
    test: int
    calibration: int
    top_up: int

    @property
    def total(self) -> int:
        return self.train + self.test + self.calibration + self.top_up

    def breakdown(self) -> str:
        """`train 200000 + test 5000 + calibration 20000 + top-up ≤ 600000 = 825000`."""
        return (
            f"train {self.train} + test {self.test} + calibration {self.calibration} + "
            f"top-up ≤ {self.top_up} = {self.total}"
        )


class DatasetSpec(StrictModel):
    """How many labelled configurations to draw, and how.

    `rejection` keeps only configurations whose deepest robot–obstacle penetration is at most
    `max_penetration` × the obstacle's size (cube edge or sphere diameter); `combo` draws half
    uniform, half rejection. `self_collision` and `floor` add those contacts to the label
    (both off: the paper's rule). With a `budget`, `train` is the first round's size. An unset
    budget is left out of the request's JSON, so requests without one keep their model ids.

    `calibration` fresh uniform configurations are labelled for the certified operating points
    (calibration.py): the default, 20 000, certifies a TPR of 0.999 at 95 % confidence for
    scenes where at least 15 % of configurations collide (3 000 positives with no miss). An
    OR-term (an arm against the obstacles, a pair of arms) with fewer than `term_positives`
    positives there gets more fresh uniform calibration rows (`labeling.term_top_up`, at most
    thirty times the split), so that rare terms are certified too, as does the overall bound
    with fewer than `calibration.OVERALL_POSITIVES` (positives the model proves colliding do
    not count: calibration.py); 0 turns the top-up off.

    `from` (`source` in Python) names an uploaded dataset (`POST /datasets`): its rows are
    shuffled with `seed` and split into `test`, `calibration` and `train` rows (the service and
    the CLI fill the sizes from the upload when they are not given), and no PyBullet labelling
    happens: the labels are the user's.
    """

    model_config = ConfigDict(serialize_by_alias=True, validate_by_name=True)

    train: Annotated[int, Strict(), Field(ge=10, le=MAX_TRAIN_SAMPLES)] = 30_000
    test: Annotated[int, Strict(), Field(ge=0, le=MAX_TEST_SAMPLES)] = 5_000
    calibration: Annotated[int, Strict(), Field(ge=0, le=MAX_TEST_SAMPLES)] = 20_000
    term_positives: Annotated[int, Strict(), Field(ge=0, le=MAX_TEST_SAMPLES)] = 1_000
    sampling: Sampling = "uniform"
    seed: Seed = 0
    validation_fraction: Annotated[FiniteFloat, Field(gt=0.0, lt=0.5)] = 0.05
    max_penetration: Annotated[FiniteFloat, Field(gt=0.0, le=1.0)] = 0.075
    self_collision: bool = False
    floor: bool = False
    budget: BudgetSpec | None = Field(default=None, exclude_if=lambda budget: budget is None)
    source: Annotated[str, Field(pattern=DATASET_ID_PATTERN)] | None = Field(
        default=None, alias="from", exclude_if=lambda source: source is None
    )

    @model_validator(mode="after")
    def _uploaded_labels_are_given(self) -> DatasetSpec:
        """Sampling and labelling options mean nothing for labels a user uploaded."""
        if self.source is None:
            return self
        labelling = {
            "budget": self.budget is not None,
            "sampling": self.sampling != "uniform",
            "max_penetration": self.max_penetration
            != type(self).model_fields["max_penetration"].default,
            "self_collision": self.self_collision,
            "floor": self.floor,
            "term_positives": self.term_positives
            != type(self).model_fields["term_positives"].default,
        }
        given = [name for name, set_ in labelling.items() if set_]
        if given:
            raise ValueError(
                f"dataset {self.source} is uploaded with its labels; {', '.join(given)} "
                "apply only to labels that PyBullet draws"
            )
        return self

    @model_validator(mode="after")
    def _first_round_fits_the_budget(self) -> DatasetSpec:
        if self.budget is not None and self.budget.max_train < self.train:
            raise ValueError(
                f"budget.max_train ({self.budget.max_train}) is below train, the first round "
                f"({self.train})"
            )
        return self

    def labelled_rows_upper_bound(self) -> LabelledRows:
        """The most rows labelling this dataset can ask PyBullet for, before anything runs.

        A budget's rounds grow train up to `budget.max_train`; the top-up labels up to
        `TERM_TOP_UP_FACTOR` × the calibration split while a term or the overall bound is short
        (`labeling.term_top_up`; none with `term_positives` 0). Rows are the kept ones:
        rejection sampling also checks the candidates it turns away. An uploaded dataset's
        labels are its user's: none.
        """
        if self.source is not None:
            return LabelledRows(0, 0, 0, 0)
        train = self.train if self.budget is None else self.budget.max_train
        top_up = TERM_TOP_UP_FACTOR * self.calibration if self.term_positives else 0
        return LabelledRows(train, self.test, self.calibration, top_up)


Recipe = Literal["default", "paper"]
Features = Literal["fk", "joints"]


class DeepCollideParams(StrictModel):
    """The paper's network (arXiv 2305.15376) and our clean training recipe.

    `recipe="paper"`: L1 loss on ±1 targets with β on colliding samples, SGD 1e-3 momentum 0.9,
    cosine schedule, 50 epochs, batch 512, output BatchNorm. `recipe="default"`: BCE-with-logits
    with pos_weight β, AdamW, one-cycle schedule, reshuffled batches, checkpoint on the full
    validation loss, no output BatchNorm. `None` means "the recipe's value".
    """

    frequencies: Annotated[int, Strict(), Field(ge=0, le=32)] = 12
    sigma: Annotated[FiniteFloat, Field(gt=0.0, le=100.0)] = 1.0
    beta: Annotated[FiniteFloat, Field(gt=0.0, le=10_000.0)] = 1.0
    recipe: Recipe = "default"
    features: Features = "fk"
    hidden: Annotated[int, Strict(), Field(ge=8, le=4096)] = 256
    positional_encoding: bool = True
    skip: bool = True
    output_bn: bool | None = None
    standardize: bool = False
    """Standardise the features (mean 0, std 1) before the Fourier encoding."""
    epochs: Annotated[int, Strict(), Field(ge=1, le=1000)] | None = None
    batch_size: Annotated[int, Strict(), Field(ge=8, le=65_536)] = 512
    learning_rate: Annotated[FiniteFloat, Field(gt=0.0, le=10.0)] | None = None
    seed: Seed = 0


class FastronParams(StrictModel):
    """Fastron FK (arXiv 1910.06451): kernel perceptron with a rational-quadratic kernel."""

    gamma: Annotated[FiniteFloat, Field(gt=0.0, le=1e4)] = 1.0
    beta: Annotated[FiniteFloat, Field(gt=0.0, le=1e5)] = 1.0
    max_updates: Annotated[int, Strict(), Field(ge=1, le=1_000_000)] = 30_000
    max_support: Annotated[int, Strict(), Field(ge=1, le=1_000_000)] = 30_000


PairFeatures = Literal["concat", "distances"]


class CompositeParams(StrictModel):
    """One small DeepCollide network per OR-term of the label (models/composite.py).

    Each arm-vs-environment (and self-collision) term sees its own arm's link COMs; each arm
    pair sees both arms' COMs (`pair_features="concat"`), plus the distance between every
    link COM of one arm and every link COM of the other (`"distances"`). Every network uses
    the clean recipe: BCE-with-logits with pos_weight β, AdamW, one-cycle schedule, reshuffled
    batches, checkpoint on its own validation loss, early stopping. `standardize` scales each
    network's inputs by their training mean and std; off, they stay in metres. Defaults from
    the paper's seed-0 21-DoF scene (30k/5k): raw metres beat standardised (94.7 vs 90.5 %
    with distances; standardised nets overfit within ~10 epochs) and "distances" beat
    "concat" (94.7 vs 92.9 %, pair-term TPR 90 vs 79 %) at 1.5× the inference cost.
    """

    frequencies: Annotated[int, Strict(), Field(ge=0, le=32)] = 8
    sigma: Annotated[FiniteFloat, Field(gt=0.0, le=100.0)] = 1.0
    beta: Annotated[FiniteFloat, Field(gt=0.0, le=10_000.0)] = 1.0
    hidden: Annotated[int, Strict(), Field(ge=8, le=4096)] = 128
    standardize: bool = False
    pair_features: PairFeatures = "distances"
    epochs: Annotated[int, Strict(), Field(ge=1, le=1000)] = 30
    batch_size: Annotated[int, Strict(), Field(ge=8, le=65_536)] = 512
    learning_rate: Annotated[FiniteFloat, Field(gt=0.0, le=10.0)] = 1e-3
    seed: Seed = 0


class LinksParams(StrictModel):
    """`deepcollide-links` (models/links.py): narrow-phase networks over candidate link pairs.

    One network for link–box pairs, one for link–sphere pairs, one for link–link pairs of
    different robots, each `depth` × `hidden` ReLU layers on Fourier features (`octaves`
    frequencies 2^k rad/m; `sphere_octaves` for the 3-D sphere input) with a collision-logit
    and a clearance output, trained with BCE + `clearance_weight` × smooth L1 (β =
    `clearance_beta` units of 5 cm). `epochs` None: 20 up to `AUTO_EPOCH_PAIRS` training pairs
    per network, fewer beyond so that the optimiser steps stay about constant (training/links.py).
    `bfloat16` trains under bfloat16 autocast where the hardware has it natively (AMX, GPUs).
    """

    hidden: Annotated[int, Strict(), Field(ge=8, le=4096)] = 256
    depth: Annotated[int, Strict(), Field(ge=1, le=8)] = 3
    octaves: Annotated[int, Strict(), Field(ge=0, le=12)] = 5
    sphere_octaves: Annotated[int, Strict(), Field(ge=0, le=12)] = 6
    clearance_weight: Annotated[FiniteFloat, Field(ge=0.0, le=1000.0)] = 3.0
    clearance_beta: Annotated[FiniteFloat, Field(gt=0.0, le=10.0)] = 0.1
    epochs: Annotated[int, Strict(), Field(ge=1, le=1000)] | None = None
    batch_size: Annotated[int, Strict(), Field(ge=8, le=65_536)] = 1024
    learning_rate: Annotated[FiniteFloat, Field(gt=0.0, le=10.0)] = 2e-3
    bfloat16: bool = True
    spheres: Literal["quick", "full", "none"] = "full"
    """The certified mid-phase's sphere coverings (`spheres.FIT_PRESETS`, fitted once per URDF
    and cached in the registry; the package ships the full fits of its robots): the networks
    answer only the pairs they leave ambiguous, and a configuration they prove free answers
    free at every safety level, so the tighter full fit keeps more free space (the sphere
    checker's own fit: a certified answer is never below its TNR at margin 0). "none" sends
    every candidate pair to the networks."""
    far_fraction: Annotated[FiniteFloat, Field(gt=0.0, le=1.0)] = 1.0
    """Share of the pairs farther than 2 cm from contact each epoch visits (weighted up to
    match); the pairs near contact are visited every epoch (training/links.py `focus`)."""
    seed: Seed = 0


class SpheresParams(StrictModel):
    """`spheres`: the geometric checker (spheres.py) — each link covered by `spheres` spheres
    fitted once per URDF (cached in the registry), robot spheres grown by `margin` metres
    (negative: shrunk). No training; its clearance is certified on calibration data like a
    learned model's."""

    spheres: Annotated[int, Strict(), Field(ge=1, le=64)] = 10
    margin: Annotated[FiniteFloat, Field(ge=-0.05, le=0.1)] = 0.0
    fit: Literal["full", "quick"] = "full"
    """`spheres.FIT_PRESETS`: the full fit, or a coarser one that takes seconds."""
    seed: Seed = 0


class DeepCollideSpec(StrictModel):
    kind: Literal["deepcollide"] = "deepcollide"
    params: DeepCollideParams = DeepCollideParams()


class FastronSpec(StrictModel):
    kind: Literal["fastron"]
    params: FastronParams = FastronParams()


class CompositeSpec(StrictModel):
    kind: Literal["deepcollide-composite"]
    params: CompositeParams = CompositeParams()


class LinksSpec(StrictModel):
    kind: Literal["deepcollide-links"] = "deepcollide-links"
    params: LinksParams = LinksParams()


class SpheresSpec(StrictModel):
    kind: Literal["spheres"]
    params: SpheresParams = SpheresParams()


ModelSpec = Annotated[
    DeepCollideSpec | FastronSpec | CompositeSpec | LinksSpec | SpheresSpec,
    Field(discriminator="kind"),
]

ModelKind = Literal[
    "deepcollide", "fastron", "deepcollide-composite", "deepcollide-links", "spheres"
]
"""Every kind a request may name; `models.HEADS` and `training.TRAINERS` hold one entry each."""
MODEL_PARAMS: dict[ModelKind, type[StrictModel]] = {
    "deepcollide": DeepCollideParams,
    "fastron": FastronParams,
    "deepcollide-composite": CompositeParams,
    "deepcollide-links": LinksParams,
    "spheres": SpheresParams,
}
"""The parameters of each kind (what a sweep's grid is checked against)."""

UPLOAD_KINDS: tuple[ModelKind, ...] = ("deepcollide", "fastron")
"""Kinds that learn from configurations and labels alone, hence from an uploaded dataset (the
first is the default there): the pair and sphere kinds place obstacles the upload does not
have, and the composite kind needs per-term labels."""

DEFAULT_MODEL_KIND: ModelKind = "deepcollide-links"
"""What a request without `model` trains: the most accurate kind (README, Results)."""
DEFAULT_DATASETS: dict[ModelKind, DatasetSpec] = {
    "deepcollide-links": DatasetSpec(train=200_000),
}
"""A request without `dataset` gets its kind's entry here (others: `DatasetSpec()`, the
paper's 30 000). The pair model's default is sized so that labelling and training fit about
three minutes on two cores (benchmarks/precision.py)."""


class TrainingRequest(StrictModel):
    """Scene → dataset → model: everything a job needs, JSON-serialisable.

    Without `model` a request trains `DEFAULT_MODEL_KIND`; without `dataset`, that kind's
    default dataset (`DEFAULT_DATASETS`, else `DatasetSpec()`).
    """

    scene: SceneSource
    dataset: DatasetSpec = DatasetSpec()
    model: ModelSpec = LinksSpec()

    @model_validator(mode="before")
    @classmethod
    def _kind_defaults(cls, data: Any) -> Any:
        """Fill an omitted dataset with the model kind's default dataset, and an omitted model
        of an uploaded dataset with the first of `UPLOAD_KINDS`."""
        dataset = data.get("dataset") if isinstance(data, dict) else None
        uploaded = isinstance(dataset, dict) and bool({"from", "source"} & dataset.keys())
        if isinstance(data, dict) and uploaded and "model" not in data:
            return {**data, "model": {"kind": UPLOAD_KINDS[0]}}
        if isinstance(data, dict) and "dataset" not in data:
            model = data.get("model")
            kind = DEFAULT_MODEL_KIND
            if isinstance(model, dict):
                kind = model.get("kind", kind)
            elif model is not None:
                kind = getattr(model, "kind", kind)
            default = DEFAULT_DATASETS.get(kind)
            if default is not None:
                data = {**data, "dataset": default}
        return data

    @model_validator(mode="after")
    def _meshes_are_readable(self) -> TrainingRequest:
        """Read every mesh obstacle's file now: a URDF of several links, a mesh without faces
        is a 422, not a failed job."""
        if isinstance(self.scene, Scene):
            for obstacle in self.scene.obstacles:
                if isinstance(obstacle, MeshObstacle):
                    object_pieces(obstacle)
        return self

    @model_validator(mode="after")
    def _uploads_have_robots_only(self) -> TrainingRequest:
        """A model of uploaded labels knows the robots, not the obstacles."""
        source = self.dataset.source
        if source is None:
            return self
        if not isinstance(self.scene, Scene) or self.scene.obstacles:
            raise ValueError(
                f"dataset {source} is uploaded: the scene is its robots, without obstacles"
            )
        if self.model.kind not in UPLOAD_KINDS:
            raise ValueError(
                f"model kind {self.model.kind!r} cannot learn from uploaded labels (dataset "
                f"{source}): the pair and sphere kinds need the obstacles' geometry and the "
                f"composite kind per-term labels; use one of {', '.join(UPLOAD_KINDS)} "
                f"({UPLOAD_KINDS[0]} when `model` is omitted)"
            )
        return self

    @property
    def model_id(self) -> str:
        """Content hash of the request: the id its model is published under.

        Fields left at their defaults are not hashed, so adding a new optional setting in a
        later version keeps the ids (and the published models) of existing requests. The
        default model kind is hashed by name: requests that omit `model` change id when the
        default kind changes, while a request naming the paper's network with its default
        parameters keeps the id it had when that network was the default. Every other kind is
        hashed by name too, so equal parameters of two kinds never give one id.
        """
        data = self.model_dump(mode="json", exclude_defaults=True)
        model = data.get("model")
        if model is None:
            data["model"] = {"kind": DEFAULT_MODEL_KIND}
        elif model == {}:  # `{"kind": "deepcollide"}` with default parameters: the old default
            del data["model"]
        elif self.model.kind != "deepcollide":  # a kind whose `kind` field has a default is
            model["kind"] = self.model.kind  # not dumped: without it two kinds shared an id
        canonical = to_json(data)  # pydantic's JSON, as `model_dump_json` writes it
        return "m-" + hashlib.sha256(canonical).hexdigest()[:16]


def resolve_scene(source: SceneSource) -> Scene:
    """The explicit scene of a request, running the generator (or the cells') when asked to."""
    if not isinstance(source, GeneratedScene):
        return source
    if source.generate.arrangement in CELL_ARRANGEMENTS:
        return generate_cell(source.generate)
    return generate_scene(source.generate)
