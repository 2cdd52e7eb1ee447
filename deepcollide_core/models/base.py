"""What a collision model is: the protocol every kind implements, and its stored form.

`CollisionModel(q)` returns one logit per configuration; P(collision) = sigmoid(logit) and the
decision is collision iff logit > 0 (i.e. P > 0.5). The default DeepCollide recipe trains the
logit with BCE, so its probabilities are meaningful. The paper recipe (L1 on ±1 targets) and
Fastron produce a *decision value* f, used as the logit as is: the decision at 0 is right, but
sigmoid(f) is an uncalibrated score, not a probability.

A model is a `FeatureMap` (joint angles → features, FK inside) and a `Head` (features →
logits). `HEADS` is the kinds table: adding a model kind adds its architecture module and one
entry here (and its trainer to `training.TRAINERS`).

`export_model` / `import_model` turn a model into safetensors-ready tensors plus a JSON config
and back, bit for bit. The kinematic chain travels in the config (`SceneKinematics.to_config`),
so its buffers are not duplicated among the tensors.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import torch
from torch import nn

from deepcollide_core.errors import IncompatibleModel, InvalidInput
from deepcollide_core.kinematics import SceneKinematics
from deepcollide_core.models.composite import CompositeHead
from deepcollide_core.models.deepcollide import DeepCollideNet
from deepcollide_core.models.fastron import FastronKernel
from deepcollide_core.models.features import FeatureMap
from deepcollide_core.models.links import LinksHead
from deepcollide_core.models.spheres import SpheresHead
from deepcollide_core.spec import ModelKind

__all__ = [
    "HEADS",
    "MODEL_FORMAT",
    "CollisionModel",
    "FitResult",
    "Head",
    "export_model",
    "import_model",
]

MODEL_FORMAT = 1
"""Bump when the config layout or tensor naming changes."""
_KINEMATICS_PREFIX = "features.kinematics."
_RENAMED_TENSORS = {
    "head.checker.ball_positions": "head.checker.obstacle_sphere_positions",
    "head.checker.ball_radii": "head.checker.obstacle_sphere_radii",
}
"""Older tensor name → today's, so that files stored before a rename still load."""


class Head(Protocol):
    """Features (n, in_dim) → logits (n,), rebuildable from the config it reports."""

    @property
    def in_dim(self) -> int: ...

    def to_config(self) -> dict[str, Any]:
        """What `from_config` needs, besides the tensors (JSON-serialisable)."""
        ...

    @classmethod
    def from_config(cls, config: dict[str, Any], kinematics: SceneKinematics) -> Head:
        """An untrained head of the architecture `config` describes, for `kinematics`."""
        ...

    def __call__(self, features: torch.Tensor) -> torch.Tensor: ...


HEADS: dict[ModelKind, type[Head]] = {
    "deepcollide": DeepCollideNet,
    "fastron": FastronKernel,
    "deepcollide-composite": CompositeHead,
    "deepcollide-links": LinksHead,
    "spheres": SpheresHead,
}
"""The head class of every model kind: what `import_model` builds a stored config with."""


class CollisionModel(nn.Module):
    """q (n, dof) float32 radians → logits (n,); collision iff logit > 0."""

    def __init__(
        self, kind: ModelKind, features: FeatureMap, head: Head, params: dict[str, Any]
    ) -> None:
        super().__init__()
        self.kind: ModelKind = kind
        self.features = features
        self.head = head
        self.params = params

    @property
    def kinematics(self) -> SceneKinematics:
        return self.features.kinematics

    @property
    def dof(self) -> int:
        return self.features.kinematics.dof

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(q))

    def term_probabilities(self, q: torch.Tensor) -> torch.Tensor:
        """P(term) (n, T) for joint angles q (n, dof), columns in the model's term order."""
        if not isinstance(self.head, CompositeHead):
            raise InvalidInput(f"a {self.kind!r} model has no per-term probabilities")
        return torch.sigmoid(self.head.term_logits(self.features(q)))


@dataclass
class FitResult:
    """A trained model (eval mode, on the CPU) and how its training went."""

    model: CollisionModel
    train_seconds: float
    epochs_run: int
    history: dict[str, Any] = field(default_factory=dict)


def _weights(model: CollisionModel) -> dict[str, torch.Tensor]:
    """The state that defines a trained model, without the chain (that lives in the config)."""
    return {k: v for k, v in model.state_dict().items() if not k.startswith(_KINEMATICS_PREFIX)}


def export_model(model: CollisionModel) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """(tensors for safetensors: CPU, contiguous, no shared storage; JSON-serialisable config)."""
    tensors = {k: v.detach().to("cpu", copy=True).contiguous() for k, v in _weights(model).items()}
    config = {
        "format": MODEL_FORMAT,
        "kind": model.kind,
        "params": model.params,
        "kinematics": model.kinematics.to_config(),
        "features": model.features.to_config(),
        "head": model.head.to_config(),
    }
    return tensors, config


def _build(config: dict[str, Any]) -> CollisionModel:
    """An untrained model of the architecture a config describes."""
    kind = config.get("kind")
    if config.get("format") != MODEL_FORMAT:
        raise IncompatibleModel(f"model format {config.get('format')!r}, expected {MODEL_FORMAT}")
    if kind not in HEADS:
        raise IncompatibleModel(f"unknown model kind {kind!r}")
    try:
        kinematics = SceneKinematics.from_config(config["kinematics"])
        features = FeatureMap(kinematics, **config["features"])
        head = HEADS[kind].from_config(config["head"], kinematics)
        params = dict(config["params"])
    except (KeyError, TypeError, ValueError) as exc:
        raise IncompatibleModel(f"model config cannot be built: {exc!r}") from exc
    if head.in_dim != features.out_dim:
        raise IncompatibleModel(
            f"head takes {head.in_dim} features, feature map gives {features.out_dim}"
        )
    return CollisionModel(kind, features, head, params)


def import_model(tensors: dict[str, torch.Tensor], config: dict[str, Any]) -> CollisionModel:
    """Rebuild an exported model (eval mode, CPU); IncompatibleModel if anything does not fit."""
    model = _build(config)
    tensors = {_RENAMED_TENSORS.get(name, name): value for name, value in tensors.items()}
    expected = _weights(model)
    missing = sorted(expected.keys() - tensors.keys())
    extra = sorted(tensors.keys() - expected.keys())
    if missing or extra:
        raise IncompatibleModel(f"tensor names differ: missing {missing}, unexpected {extra}")
    for name, target in expected.items():
        got = tensors[name]
        if got.shape != target.shape or got.dtype != target.dtype:
            raise IncompatibleModel(
                f"tensor {name!r} is {got.dtype}{list(got.shape)}, "
                f"expected {target.dtype}{list(target.shape)}"
            )
    with torch.no_grad():
        for name, target in expected.items():
            target.copy_(tensors[name])
    return model.eval()
