"""Collision models that take joint angles: a feature map (FK inside) plus a head.

`CollisionModel(q)` returns one logit per configuration; P(collision) = sigmoid(logit) and the
decision is collision iff logit > 0 (i.e. P > 0.5). The default DeepCollide recipe trains the
logit with BCE, so its probabilities are meaningful. The paper recipe (L1 on ±1 targets) and
Fastron produce a *decision value* f, used as the logit as is: the decision at 0 is right, but
sigmoid(f) is an uncalibrated score, not a probability.

`export_model` / `import_model` turn a model into safetensors-ready tensors plus a JSON config
and back, bit for bit. The kinematic chain travels in the config (`SceneKinematics.to_config`),
so its buffers are not duplicated among the tensors.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from deepcollide_core.dataset import Dataset
from deepcollide_core.errors import IncompatibleModel
from deepcollide_core.kinematics import SceneKinematics
from deepcollide_core.models.composite import CompositeConfig, CompositeHead, train_composite
from deepcollide_core.models.deepcollide import DeepCollideConfig, DeepCollideNet
from deepcollide_core.models.fastron import FastronKernel
from deepcollide_core.models.features import FeatureMap
from deepcollide_core.spec import CompositeSpec, DeepCollideSpec, FastronSpec

__all__ = [
    "MODEL_FORMAT",
    "CollisionModel",
    "FitResult",
    "ModelKind",
    "export_model",
    "fit_model",
    "import_model",
]

ModelKind = Literal["deepcollide", "fastron", "deepcollide-composite"]
MODEL_KINDS = ("deepcollide", "fastron", "deepcollide-composite")
MODEL_FORMAT = 1  # bump when the config layout or tensor naming changes
_KINEMATICS_PREFIX = "features.kinematics."


Head = DeepCollideNet | FastronKernel | CompositeHead


class CollisionModel(nn.Module):
    """q (n, dof) float32 radians → logits (n,); collision iff logit > 0."""

    def __init__(
        self,
        kind: ModelKind,
        features: FeatureMap,
        head: Head,
        params: dict[str, Any],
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

    def head_config(self) -> dict[str, Any]:
        if isinstance(self.head, DeepCollideNet | CompositeHead):
            return self.head.config.to_dict()
        support = self.head.support
        return {
            "num_support": support.shape[0],
            "in_dim": support.shape[1],
            "gamma": self.head.gamma,
        }


@dataclass
class FitResult:
    """A trained model (eval mode, on the CPU) and how its training went."""

    model: CollisionModel
    train_seconds: float
    epochs_run: int
    history: dict[str, Any] = field(default_factory=dict)


def fit_model(
    spec: DeepCollideSpec | FastronSpec | CompositeSpec,
    kinematics: SceneKinematics,
    q_train: np.ndarray,
    y_train: np.ndarray,
    q_val: np.ndarray,
    y_val: np.ndarray,
    *,
    terms_train: np.ndarray | None = None,
    terms_val: np.ndarray | None = None,
    term_names: list[str] | None = None,
    progress: Callable[[float], None] | None = None,
    device: str = "cpu",
) -> FitResult:
    """Train the model a spec asks for. q: float64 radians (n, dof); y: uint8 0/1 (n,).

    `terms_*` (n, T) uint8 and `term_names` are the per-term labels (`Dataset.terms`): the
    composite model needs them (InvalidInput without), the others ignore them. `progress`
    receives the fraction of this fit done (0..1).
    """
    # Imported here because `training` builds on the classes of this module.
    from deepcollide_core import training

    if isinstance(spec, CompositeSpec):
        return train_composite(
            spec.params,
            kinematics,
            q_train,
            y_train,
            q_val,
            y_val,
            terms_train=terms_train,
            terms_val=terms_val,
            term_names=term_names,
            progress=progress,
            device=device,
        )
    if isinstance(spec, FastronSpec):
        return training.train_fastron(
            spec.params, kinematics, q_train, y_train, q_val, y_val, progress=progress
        )
    return training.train_deepcollide(
        spec.params, kinematics, q_train, y_train, q_val, y_val, progress=progress, device=device
    )


def fit_datasets(
    spec: DeepCollideSpec | FastronSpec | CompositeSpec,
    kinematics: SceneKinematics,
    train: Dataset,
    validation: Dataset,
    *,
    progress: Callable[[float], None] | None = None,
) -> FitResult:
    """`fit_model` on labelled datasets, their per-term labels passed along."""
    return fit_model(
        spec,
        kinematics,
        train.q,
        train.y,
        validation.q,
        validation.y,
        terms_train=train.terms,
        terms_val=validation.terms,
        term_names=train.term_names,
        progress=progress,
    )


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
        "head": model.head_config(),
    }
    return tensors, config


def _build(config: dict[str, Any]) -> CollisionModel:
    """An untrained model of the architecture a config describes."""
    kind = config.get("kind")
    if config.get("format") != MODEL_FORMAT:
        raise IncompatibleModel(f"model format {config.get('format')!r}, expected {MODEL_FORMAT}")
    if kind not in MODEL_KINDS:
        raise IncompatibleModel(f"unknown model kind {kind!r}")
    try:
        kinematics = SceneKinematics.from_config(config["kinematics"])
        features = FeatureMap(kinematics, **config["features"])
        head: Head
        if kind == "deepcollide":
            head = DeepCollideNet(DeepCollideConfig(**config["head"]))
        elif kind == "fastron":
            head = FastronKernel(**config["head"])
        else:
            head = CompositeHead(CompositeConfig.from_dict(config["head"]))
            head.check_kinematics(kinematics)
        params = dict(config["params"])
    except (KeyError, TypeError, ValueError) as exc:
        raise IncompatibleModel(f"model config cannot be built: {exc!r}") from exc
    if isinstance(head, CompositeHead):
        head_in = head.in_dim
    else:
        head_in = head.config.in_dim if isinstance(head, DeepCollideNet) else head.support.shape[1]
    if head_in != features.out_dim:
        raise IncompatibleModel(
            f"head takes {head_in} features, feature map gives {features.out_dim}"
        )
    return CollisionModel(kind, features, head, params)


def import_model(tensors: dict[str, torch.Tensor], config: dict[str, Any]) -> CollisionModel:
    """Rebuild an exported model (eval mode, CPU); IncompatibleModel if anything does not fit."""
    model = _build(config)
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
