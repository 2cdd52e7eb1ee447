"""What a trainer fits from (`FitJob`), and what some need beyond the robots and the labels.

Every trainer takes its kind's params and one `FitJob`. The pair and sphere kinds place the
scene's obstacles themselves (`FitContext`); the sphere coverings they read are fitted once
per URDF and kept in `cache_dir` (the registry's, in the pipeline) so later models of any
scene with that robot reuse them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from deepcollide_core.dataset import Dataset
from deepcollide_core.kinematics import SceneKinematics
from deepcollide_core.scene import Scene
from deepcollide_core.training.loop import Progress

__all__ = ["FitContext", "FitJob"]


@dataclass(frozen=True)
class FitContext:
    """The scene a model is trained for, and where per-URDF geometry fits are cached."""

    scene: Scene
    cache_dir: Path | None = None


@dataclass(frozen=True)
class FitJob:
    """One fit: the robots' kinematics, the labelled splits (q: float64 radians, y: 0/1), who
    hears the fraction done (0..1), the device, and the scene context (`FitContext`) for the
    kinds that read it; the others learn from the kinematics alone."""

    kinematics: SceneKinematics
    train: Dataset
    validation: Dataset
    progress: Progress | None = None
    device: str = "cpu"
    context: FitContext | None = None
