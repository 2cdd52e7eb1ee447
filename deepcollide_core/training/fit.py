"""The trainers' kinds table and the one call that fits whatever a spec asks for.

Every trainer takes (params, `FitJob`) and returns a `FitResult`; `TRAINERS` maps each model
kind to its trainer, as `models.HEADS` maps it to its architecture. The job's `context` (the
scene, a cache directory) is read by the kinds that place obstacles themselves (the pair and
sphere kinds); the others learn from the robots' kinematics alone and ignore it.
"""

from __future__ import annotations

from typing import Any, Protocol

from deepcollide_core.dataset import Dataset
from deepcollide_core.kinematics import SceneKinematics
from deepcollide_core.models import FitResult
from deepcollide_core.spec import ModelKind, ModelSpec
from deepcollide_core.training.composite import train_composite
from deepcollide_core.training.context import FitContext, FitJob
from deepcollide_core.training.deepcollide import train_deepcollide
from deepcollide_core.training.fastron import train_fastron
from deepcollide_core.training.links import train_links
from deepcollide_core.training.loop import Progress
from deepcollide_core.training.spheres import fit_spheres

__all__ = ["TRAINERS", "Trainer", "fit_model"]


class Trainer(Protocol):
    """Fit one model kind: its params and one job (kinematics, splits, device, context)."""

    def __call__(self, params: Any, job: FitJob) -> FitResult: ...


TRAINERS: dict[ModelKind, Trainer] = {
    "deepcollide": train_deepcollide,
    "fastron": train_fastron,
    "deepcollide-composite": train_composite,
    "deepcollide-links": train_links,
    "spheres": fit_spheres,
}


def fit_model(
    spec: ModelSpec,
    kinematics: SceneKinematics,
    train: Dataset,
    validation: Dataset,
    *,
    progress: Progress | None = None,
    device: str = "cpu",
    context: FitContext | None = None,
) -> FitResult:
    """Train the model a spec asks for on labelled splits (q: float64 radians, y: 0/1).

    The composite kind also reads the per-term labels (`Dataset.terms`); the others ignore
    them. `progress` receives the fraction of this fit done (0..1).
    """
    job = FitJob(kinematics, train, validation, progress, device, context)
    return TRAINERS[spec.kind](spec.params, job)
