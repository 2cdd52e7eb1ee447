""" "Training" the `spheres` kind: fit (or load from the cache) a covering per URDF, no labels.

The fit takes about a minute per URDF on two cores and depends only on the URDF's content and
the fit options, so it is cached in `FitContext.cache_dir` (the registry's `geometry/`
directory in the pipeline) and every later model of any scene with that robot reuses it.
"""

from __future__ import annotations

import dataclasses
import time

from deepcollide_core.errors import InvalidInput
from deepcollide_core.models import CollisionModel, FitResult
from deepcollide_core.models.features import FeatureMap
from deepcollide_core.models.spheres import SpheresConfig, SpheresHead
from deepcollide_core.spec import SpheresParams
from deepcollide_core.spheres import FIT_PRESETS, scene_fits
from deepcollide_core.training.context import FitJob
from deepcollide_core.training.prepare import check_splits

__all__ = ["fit_spheres"]


def fit_spheres(params: SpheresParams, job: FitJob) -> FitResult:
    """The covering of every URDF of the scene; the labels are not used (only checked)."""
    train, validation = job.train, job.validation
    started = time.perf_counter()
    if job.context is None:
        raise InvalidInput("a spheres model needs the scene (its obstacles)")
    check_splits(job.kinematics, train, validation)
    options = dataclasses.replace(FIT_PRESETS[params.fit], spheres=params.spheres, seed=params.seed)
    fits = scene_fits(job.context.scene, job.context.cache_dir, options)
    config = SpheresConfig(
        job.context.scene.model_dump(mode="json"),
        {urdf: fit.to_dict() for urdf, fit in fits.items()},
        params.margin,
    )
    head = SpheresHead(config, job.kinematics)
    model = CollisionModel(
        "spheres", FeatureMap(job.kinematics, "frames"), head, params.model_dump()
    )
    if job.progress is not None:
        job.progress(1.0)
    history = {urdf: {"fit_seconds": fit.fit_seconds} for urdf, fit in fits.items()}
    return FitResult(model.eval(), time.perf_counter() - started, 0, {"fits": history})
