"""The compositional DeepCollide model: one small network per OR-term of the collision label.

The label is an OR of terms (`simulation.term_names`): each arm against the static
environment, which depends only on that arm's joints, and each pair of arms. One PyBullet
call labels every term, so each term gets its own network that sees only the link COMs that
matter: arm r's for "arm{r}-env" (and "arm{r}-self"), both arms' for "arm{i}-arm{j}". With
per-term probabilities p_t the model answers P = 1 − Π(1 − p_t), computed in log space.

Rare terms are handled honestly instead of fitting noise:
- "never": the two arms provably cannot touch — their bases are further apart than the sum of
  their reaches (`arm_reach`) — and the training data agree; p = 0, no weights.
- "prior": fewer than `MIN_TERM_POSITIVES` positive training labels; p is the positive rate
  with a Laplace correction, (k + 1) / (n + 2), and the config records k and n.
- "net": a DeepCollide network (method.md §D.1 without output BatchNorm), clean recipe.

Networks whose inputs have the same shape (the arm terms of identical arms, say) are stacked
into one `TermGroup` and evaluated together with batched matrix products, so a forward pass
costs one `bmm` per layer per group rather than one small matmul per term.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from deepcollide_core.errors import IncompatibleModel, InvalidInput
from deepcollide_core.kinematics import RobotChain, SceneKinematics
from deepcollide_core.models.deepcollide import DeepCollideConfig, FourierEncoding
from deepcollide_core.models.features import MIN_FEATURE_STD
from deepcollide_core.spec import CompositeParams, PairFeatures

if TYPE_CHECKING:
    from deepcollide_core.models import CollisionModel, FitResult
    from deepcollide_core.training import EpochLoop

MIN_TERM_POSITIVES = 20
"""A term with fewer positive training labels gets a constant prior instead of a network."""

REACH_MARGIN = 0.3
"""Metres added to an arm's chain length for the geometry around its link frames. The Kuka
iiwa's links are ≤ 0.1 m in radius and its flange ends ~0.05 m past the last frame, so 0.3 m
is conservative (tests/test_composite.py checks it against PyBullet's link AABBs)."""

BN_MOMENTUM = 0.1  # torch.nn.BatchNorm1d's defaults
BN_EPS = 1e-5

TermMode = Literal["net", "prior", "never"]
TERM_MODES = ("net", "prior", "never")
_ARM_TERM = re.compile(r"arm(\d+)-(env|self)")
_PAIR_TERM = re.compile(r"arm(\d+)-arm(\d+)")


def term_arms(name: str) -> tuple[int, ...]:
    """The arms a term depends on: (r,) for "arm{r}-env" / "arm{r}-self", (i, j) for a pair."""
    if match := _ARM_TERM.fullmatch(name):
        return (int(match.group(1)),)
    if (match := _PAIR_TERM.fullmatch(name)) and int(match.group(1)) < int(match.group(2)):
        return (int(match.group(1)), int(match.group(2)))
    raise InvalidInput(f"unknown collision term {name!r}")


def links_per_arm(kinematics: SceneKinematics) -> list[int]:
    """Moving links of each arm: the layout of the COM feature vector, 3 columns a link."""
    return [
        (kinematics.feature_slice(r).stop - kinematics.feature_slice(r).start) // 3
        for r in range(kinematics.num_robots)
    ]


def arm_reach(chain: RobotChain) -> float:
    """An upper bound on how far any point of the arm gets from its base, in metres.

    Along the chain every link frame is its parent's plus the joint origin offset (rotations
    keep lengths), so the longest path of offset lengths bounds every frame origin; prismatic
    joints add their largest travel. Link COMs are not enough (a link's geometry extends
    past them), so `REACH_MARGIN` covers the geometry around each frame.
    """
    lengths: list[float] = []
    for joint in chain.joints:
        step = math.hypot(*joint.origin_xyz)
        if joint.type == "prismatic":
            step += max(abs(joint.lower), abs(joint.upper))
        lengths.append(step + (lengths[joint.parent] if joint.parent >= 0 else 0.0))
    return max(lengths, default=0.0) + REACH_MARGIN


def arms_can_meet(kinematics: SceneKinematics, i: int, j: int) -> bool:
    """False only when arms i and j provably cannot touch, whatever their joints."""
    a, b = kinematics.chains[i], kinematics.chains[j]
    gap = math.dist(a.base_position, b.base_position)
    return gap <= arm_reach(a) + arm_reach(b)


@dataclass(frozen=True)
class TermSpec:
    """One OR-term: how it is predicted and the training evidence for that choice."""

    name: str
    mode: TermMode
    positives: int  # training labels with this term set
    samples: int  # training labels in all
    prior: float = 0.0  # P(term) for mode "prior"; 0 for "never"; unused for "net"

    @property
    def arms(self) -> tuple[int, ...]:
        return term_arms(self.name)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def laplace_prior(positives: int, samples: int) -> float:
    """The positive rate with one pseudo-count per class: never exactly 0 or 1."""
    return (positives + 1) / (samples + 2)


def plan_terms(
    kinematics: SceneKinematics, term_names: Sequence[str], terms: np.ndarray
) -> list[TermSpec]:
    """Decide each term's mode from the geometry and the training labels (n, T)."""
    specs = []
    samples = int(terms.shape[0])
    for t, name in enumerate(term_names):
        arms = term_arms(name)
        if max(arms) >= kinematics.num_robots:
            raise InvalidInput(f"term {name!r} names an arm the scene does not have")
        positives = int(terms[:, t].sum())
        # A contact PyBullet saw overrules the reach bound: a contradicted proof is no proof.
        if len(arms) == 2 and positives == 0 and not arms_can_meet(kinematics, *arms):
            specs.append(TermSpec(name, "never", positives, samples))
        elif positives < MIN_TERM_POSITIVES:
            specs.append(
                TermSpec(name, "prior", positives, samples, laplace_prior(positives, samples))
            )
        else:
            specs.append(TermSpec(name, "net", positives, samples))
    return specs


@dataclass(frozen=True)
class CompositeConfig:
    """Everything `import_model` needs to rebuild a composite head (besides its tensors)."""

    arm_links: list[int]  # moving links per arm: the layout of the COM feature vector
    terms: list[TermSpec]
    frequencies: int
    sigma: float
    hidden: int
    standardize: bool
    pair_features: PairFeatures

    @property
    def in_dim(self) -> int:
        return 3 * sum(self.arm_links)

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["terms"] = [t.to_dict() for t in self.terms]
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> CompositeConfig:
        """Parse and check a stored config; IncompatibleModel if it does not make sense."""
        try:
            terms = [TermSpec(**t) for t in data["terms"]]
            config = cls(**{**data, "terms": terms, "arm_links": list(data["arm_links"])})
            for term in terms:
                if term.mode not in TERM_MODES:
                    raise ValueError(f"term {term.name!r} has mode {term.mode!r}")
                if max(term.arms) >= len(config.arm_links):
                    raise ValueError(f"term {term.name!r} names an arm the scene does not have")
                if term.mode == "prior" and not 0.0 < term.prior < 1.0:
                    raise ValueError(f"term {term.name!r} has prior {term.prior!r}")
            if config.pair_features not in ("concat", "distances"):
                raise ValueError(f"pair_features {config.pair_features!r}")
        except (KeyError, TypeError, ValueError, InvalidInput) as exc:
            raise IncompatibleModel(f"composite config cannot be built: {exc!r}") from exc
        return config


class StackedLinear(nn.Module):
    """G independent Linear layers: x (G, n, in) → (G, n, out) in one batched product."""

    def __init__(self, groups: int, in_dim: int, out_dim: int) -> None:
        super().__init__()
        bound = 1.0 / math.sqrt(in_dim)  # nn.Linear's default initialisation
        self.weight = nn.Parameter(torch.empty(groups, in_dim, out_dim).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(groups, 1, out_dim).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class StackedBatchNorm(nn.Module):
    """G independent BatchNorm1d layers over x (G, n, h), with running statistics."""

    running_mean: torch.Tensor
    running_var: torch.Tensor

    def __init__(self, groups: int, hidden: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(groups, 1, hidden))
        self.bias = nn.Parameter(torch.zeros(groups, 1, hidden))
        self.register_buffer("running_mean", torch.zeros(groups, 1, hidden))
        self.register_buffer("running_var", torch.ones(groups, 1, hidden))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.training:
            mean = x.mean(dim=1, keepdim=True)
            var = x.var(dim=1, keepdim=True, correction=0)
            with torch.no_grad():  # like torch: the running variance is the unbiased one
                n = x.shape[1]
                self.running_mean.lerp_(mean, BN_MOMENTUM)
                self.running_var.lerp_(var * (n / max(n - 1, 1)), BN_MOMENTUM)
        else:
            mean, var = self.running_mean, self.running_var
        scale = self.weight * torch.rsqrt(var + BN_EPS)
        return (x - mean) * scale + self.bias


def _stacked_layers(groups: int, in_dim: int, hidden: int, count: int) -> list[nn.Module]:
    """`count` × (Linear → BatchNorm → ReLU), as in the single network's blocks."""
    layers: list[nn.Module] = []
    for i in range(count):
        layers += [StackedLinear(groups, in_dim if i == 0 else hidden, hidden)]
        layers += [StackedBatchNorm(groups, hidden), nn.ReLU()]
    return layers


class TermGroup(nn.Module):
    """G term networks with inputs of one shape: COM features (n, F) → term logits (n, G).

    `inputs` picks each term's COM columns (and, for pairs with "distances", the distances
    between the two arms' link COMs); `forward` standardises them (optionally) and runs the
    stacked DeepCollide network. Every state tensor has the term as its leading dimension,
    which is what lets `StackedBest` checkpoint each term on its own validation loss.
    """

    gather: torch.Tensor
    link_a: torch.Tensor
    link_b: torch.Tensor
    mean: torch.Tensor
    std: torch.Tensor

    def __init__(
        self,
        gather: list[list[int]],
        link_pairs: list[tuple[list[int], list[int]]] | None,
        net: DeepCollideConfig,
        standardize: bool,
    ) -> None:
        super().__init__()
        groups = len(gather)
        self.size = groups  # G, the number of terms
        self.config = net
        self.standardize = standardize
        # Derived from the config, so not part of the saved state.
        self.register_buffer("gather", torch.tensor(gather, dtype=torch.long), persistent=False)
        pairs = link_pairs or []
        self.distances = link_pairs is not None
        self.register_buffer(
            "link_a", torch.tensor([a for a, _ in pairs], dtype=torch.long), persistent=False
        )
        self.register_buffer(
            "link_b", torch.tensor([b for _, b in pairs], dtype=torch.long), persistent=False
        )
        if standardize:
            self.register_buffer("mean", torch.zeros(groups, net.in_dim))
            self.register_buffer("std", torch.ones(groups, net.in_dim))
        self.encoding = (
            FourierEncoding(net.frequencies, net.sigma) if net.uses_encoding else nn.Identity()
        )
        enc, hidden = net.encoded_dim, net.hidden
        self.block1 = nn.Sequential(*_stacked_layers(groups, enc, hidden, 3))
        self.block2 = nn.Sequential(
            *_stacked_layers(groups, enc + hidden, hidden, 2), StackedLinear(groups, hidden, 1)
        )

    def inputs(self, features: torch.Tensor) -> torch.Tensor:
        """COM features (n, F) → this group's raw inputs (n, G, in_dim), metres."""
        x = features[:, self.gather]
        if not self.distances:
            return x
        coms = features.reshape(features.shape[0], -1, 3)
        gaps = torch.linalg.vector_norm(coms[:, self.link_a] - coms[:, self.link_b], dim=-1)
        return torch.cat([x, gaps], dim=2)

    @torch.no_grad()
    def fit_standardization(self, x: torch.Tensor) -> None:
        """Per-term mean/std of the training inputs x (n, G, in_dim)."""
        std = x.std(dim=0, correction=0) if x.shape[0] > 1 else torch.ones_like(x[0])
        self.mean.copy_(x.mean(dim=0))
        self.std.copy_(torch.where(std < MIN_FEATURE_STD, torch.ones_like(std), std))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Raw inputs (n, G, in_dim) → logits (n, G)."""
        if self.standardize:
            x = (x - self.mean) / self.std
        n = x.shape[0]
        x = x.transpose(0, 1)  # (G, n, in_dim): the layout of the batched products
        e = self.encoding(x.reshape(self.size * n, -1)).reshape(self.size, n, -1)
        h = torch.cat([e, self.block1(e)], dim=2)
        return self.block2(h).squeeze(2).T


def log1mexp(s: torch.Tensor) -> torch.Tensor:
    """log(1 − exp(s)) for s ≤ 0, accurate at both ends (Mächler's switch at −log 2)."""
    near_zero = s > -math.log(2.0)
    return torch.where(near_zero, torch.log(-torch.expm1(s)), torch.log1p(-torch.exp(s)))


def or_logit(term_logits: torch.Tensor) -> torch.Tensor:
    """Logit of P = 1 − Π(1 − p_t) from term logits (n, T); −inf where every p_t is 0.

    log(1 − p_t) = logsigmoid(−z_t), so log(1 − P) = s = Σ_t logsigmoid(−z_t) and
    logit(P) = log(1 − e^s) − s, all without forming 1 − p in floating point.
    """
    s = F.logsigmoid(-term_logits).sum(dim=1)
    return log1mexp(s) - s


class CompositeHead(nn.Module):
    """COM features (n, F) → the logit of the OR over all terms (n,)."""

    constant_logits: torch.Tensor
    order: torch.Tensor

    def __init__(self, config: CompositeConfig) -> None:
        super().__init__()
        self.config = config
        self.in_dim = config.in_dim
        links = config.arm_links
        link_start = [sum(links[:r]) for r in range(len(links))]

        def columns(arm: int) -> list[int]:
            return list(range(3 * link_start[arm], 3 * (link_start[arm] + links[arm])))

        # Group the network terms by input shape, in order of first appearance.
        keyed: dict[tuple[int, ...], list[int]] = {}
        for t, term in enumerate(config.terms):
            if term.mode == "net":
                shape = (len(term.arms), *(links[a] for a in term.arms))
                keyed.setdefault(shape, []).append(t)
        groups: list[TermGroup] = []
        for members in keyed.values():
            arms = [config.terms[t].arms for t in members]
            gather = [[c for a in term_arms for c in columns(a)] for term_arms in arms]
            link_pairs = None
            if len(arms[0]) == 2 and config.pair_features == "distances":
                link_pairs = [
                    (
                        [link_start[i] + u for u in range(links[i]) for _ in range(links[j])],
                        [link_start[j] + v for _ in range(links[i]) for v in range(links[j])],
                    )
                    for i, j in arms
                ]
            in_dim = len(gather[0]) + (len(link_pairs[0][0]) if link_pairs else 0)
            net = DeepCollideConfig(
                in_dim=in_dim,
                frequencies=config.frequencies,
                sigma=config.sigma,
                hidden=config.hidden,
                output_bn=False,
            )
            groups.append(TermGroup(gather, link_pairs, net, config.standardize))
        self.groups = nn.ModuleList(groups)
        self.group_terms = list(keyed.values())
        # Logits of the constant terms; float64 first so a tiny prior keeps its precision.
        constant = [t for t, term in enumerate(config.terms) if term.mode != "net"]
        logits = [
            math.log(term.prior / (1.0 - term.prior)) if term.mode == "prior" else -math.inf
            for term in (config.terms[t] for t in constant)
        ]
        self.register_buffer(
            "constant_logits", torch.tensor(logits, dtype=torch.float32), persistent=False
        )
        # Column of every term in [group 0 outputs, group 1 outputs, ..., constants].
        position = [t for members in self.group_terms for t in members] + constant
        order = [position.index(t) for t in range(len(config.terms))]
        self.register_buffer("order", torch.tensor(order, dtype=torch.long), persistent=False)

    @property
    def term_groups(self) -> list[TermGroup]:
        """The groups, typed (a ModuleList only promises `nn.Module`)."""
        return [group for group in self.groups if isinstance(group, TermGroup)]

    def check_kinematics(self, kinematics: SceneKinematics) -> None:
        """IncompatibleModel unless the feature layout is that of `kinematics`."""
        layout = links_per_arm(kinematics)
        if layout != self.config.arm_links:
            raise IncompatibleModel(
                f"head expects {self.config.arm_links} links per arm, chain has {layout}"
            )

    def term_logits(self, features: torch.Tensor) -> torch.Tensor:
        """(n, T) logits, in `config.terms` order; "never" terms are −inf."""
        n = features.shape[0]
        parts = [group(group.inputs(features)) for group in self.term_groups]
        parts.append(self.constant_logits.to(features.dtype).expand(n, -1))
        return torch.cat(parts, dim=1)[:, self.order]

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return or_logit(self.term_logits(features))


def term_probabilities(model: CollisionModel, q: torch.Tensor) -> torch.Tensor:
    """P(term) (n, T) for joint angles q (n, dof), columns in the model's term order."""
    if not isinstance(model.head, CompositeHead):
        raise InvalidInput(f"a {model.kind!r} model has no per-term probabilities")
    return torch.sigmoid(model.head.term_logits(model.features(q)))


class StackedBest:
    """Checkpoint of stacked networks: each term keeps the epoch of its own best val loss."""

    def __init__(self, groups: int) -> None:
        self.best_loss = torch.full((groups,), math.inf, dtype=torch.float64)
        self.best_epochs = [0] * groups
        self.state: dict[str, torch.Tensor] = {}

    @property
    def best_epoch(self) -> int:
        return max(self.best_epochs)

    def offer(self, net: nn.Module, epoch: int, val_loss: torch.Tensor) -> None:
        val_loss = val_loss.detach().cpu()
        better = val_loss < self.best_loss
        if not bool(better.any()):
            return
        self.best_loss = torch.where(better, val_loss, self.best_loss)
        for g in better.nonzero().flatten().tolist():
            self.best_epochs[g] = epoch
        for name, value in net.state_dict().items():
            if name not in self.state:
                self.state[name] = value.detach().clone()
            else:
                mask = better.to(value.device)
                self.state[name][mask] = value.detach()[mask]

    def restore(self, net: nn.Module) -> None:
        net.load_state_dict(self.state)


def _check_terms(
    y: np.ndarray, terms: np.ndarray | None, term_names: Sequence[str], what: str
) -> np.ndarray:
    if terms is None:
        raise InvalidInput(f"a composite model needs the per-term labels of the {what}")
    if terms.shape != (y.shape[0], len(term_names)):
        raise InvalidInput(
            f"{what}: expected terms ({y.shape[0]}, {len(term_names)}), got {terms.shape}"
        )
    union = terms.max(axis=1) if terms.shape[1] else np.zeros_like(y)
    if not np.array_equal(union.astype(bool), y.astype(bool)):
        raise InvalidInput(f"{what}: the labels are not the OR of the term labels")
    return terms


def _rates(logits: torch.Tensor, y: torch.Tensor) -> tuple[list[float], list[float | None]]:
    """Per-column accuracy and TPR (None without positives) of logits (n, G) against y."""
    predicted = logits > 0
    truth = y > 0.5
    accuracy = (predicted == truth).float().mean(dim=0).tolist()
    positives = truth.sum(dim=0)
    caught = (predicted & truth).sum(dim=0)
    tpr = [float(c) / int(p) if int(p) else None for c, p in zip(caught, positives, strict=True)]
    return accuracy, tpr


def _train_group(
    group: TermGroup,
    data: tuple[torch.Tensor, np.ndarray, torch.Tensor, np.ndarray],
    params: CompositeParams,
    loop: EpochLoop,
    rng: np.random.Generator,
    progress: Callable[[float], None],
    device: str,
) -> tuple[int, dict[str, list[Any]], list[dict[str, Any]]]:
    """Train one group's stacked networks: COM features and its term labels (n, G) in.

    Returns (epochs run, per-epoch history, each term's best epoch and validation metrics);
    the group ends on the CPU in eval mode with each term's best weights.
    """
    from deepcollide_core import training

    x_train, terms_train, x_val, terms_val = data
    with torch.no_grad():
        g_train, g_val = group.inputs(x_train), group.inputs(x_val)
        if group.standardize:
            group.fit_standardization(g_train)
    group.to(device)
    t_train = torch.from_numpy(terms_train.astype(np.float32)).to(device)
    t_val = torch.from_numpy(terms_val.astype(np.float32)).to(device)
    pos_weight = torch.tensor(params.beta, device=device)

    def loss_fn(f: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return F.binary_cross_entropy_with_logits(f, y, pos_weight=pos_weight, reduction="sum")

    def val_loss_fn(f: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        bce = F.binary_cross_entropy_with_logits(f, y, pos_weight=pos_weight, reduction="none")
        return bce.sum(dim=0)  # one loss per term: each keeps its own checkpoint

    optimizer, scheduler = training.clean_optimizer(
        group, params.learning_rate, params.epochs, g_train.shape[0], params.batch_size
    )
    checkpoint = StackedBest(group.size)
    epochs, log = training.train_epochs(
        group,
        (g_train.to(device), t_train, g_val.to(device), t_val),
        loop=loop,
        loss_fn=loss_fn,
        val_loss_fn=val_loss_fn,
        optimizer=optimizer,
        scheduler=scheduler,
        rng=rng,
        checkpoint=checkpoint,
        progress=progress,
    )
    group.cpu().eval()
    with torch.no_grad():
        accuracy, tpr = _rates(group(g_val), t_val.cpu())
    rates = [
        {
            "best_epoch": checkpoint.best_epochs[g],
            "val_loss": float(checkpoint.best_loss[g]),
            "val_accuracy": accuracy[g],
            "val_tpr": tpr[g],
        }
        for g in range(group.size)
    ]
    return epochs, log, rates


def train_composite(
    params: CompositeParams,
    kinematics: SceneKinematics,
    q_train: np.ndarray,
    y_train: np.ndarray,
    q_val: np.ndarray,
    y_val: np.ndarray,
    *,
    terms_train: np.ndarray | None,
    terms_val: np.ndarray | None,
    term_names: Sequence[str] | None,
    progress: Callable[[float], None] | None = None,
    device: str = "cpu",
) -> FitResult:
    """Plan every term's mode, then train each group of term networks with the clean recipe."""
    # Imported here: both modules import this one's package.
    from deepcollide_core import training
    from deepcollide_core.models import CollisionModel, FitResult
    from deepcollide_core.models.features import FeatureMap

    start_time = time.perf_counter()
    if term_names is None:
        raise InvalidInput("a composite model needs the term names of the labels")
    training.check_data(kinematics, q_train, y_train, "training set")
    training.check_data(kinematics, q_val, y_val, "validation set")
    if q_train.shape[0] < 2 or q_val.shape[0] == 0:
        raise InvalidInput("need at least 2 training and 1 validation configurations")
    terms_train = _check_terms(y_train, terms_train, term_names, "training set")
    terms_val = _check_terms(y_val, terms_val, term_names, "validation set")
    config = CompositeConfig(
        arm_links=links_per_arm(kinematics),
        terms=plan_terms(kinematics, term_names, terms_train),
        frequencies=params.frequencies,
        sigma=params.sigma,
        hidden=params.hidden,
        standardize=params.standardize,
        pair_features=params.pair_features,
    )
    loop = training.EpochLoop(
        epochs=params.epochs,
        batch_size=params.batch_size,
        contiguous=False,
        schedule_per_batch=True,
        patience=training.EARLY_STOPPING_PATIENCE,
    )
    history: dict[str, Any] = {
        "seed": params.seed,
        "device": device,
        "threads": torch.get_num_threads(),
        "min_term_positives": MIN_TERM_POSITIVES,
        "reach_margin": REACH_MARGIN,
        "terms": {t.name: {"mode": t.mode, "positives": t.positives} for t in config.terms},
        "groups": [],
    }
    epochs_run = 0
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(params.seed)
        rng = np.random.default_rng(params.seed)
        features = FeatureMap(kinematics, "fk")
        head = CompositeHead(config)
        with torch.no_grad():  # the features do not learn: compute them once
            x_train = features(torch.from_numpy(q_train).float())
            x_val = features(torch.from_numpy(q_val).float())
        groups = head.term_groups
        for k, (group, members) in enumerate(zip(groups, head.group_terms, strict=True)):

            def report(fraction: float, k: int = k) -> None:
                if progress is not None:
                    progress((k + fraction) / len(groups))

            epochs, log, rates = _train_group(
                group,
                (x_train, terms_train[:, members], x_val, terms_val[:, members]),
                params,
                loop,
                rng,
                report,
                device,
            )
            for t, term_rates in zip(members, rates, strict=True):
                history["terms"][config.terms[t].name].update(term_rates)
            history["groups"].append(
                {"terms": [config.terms[t].name for t in members], "epochs_run": epochs, **log}
            )
            epochs_run = max(epochs_run, epochs)
    model = CollisionModel(
        "deepcollide-composite", features, head, params.model_dump(mode="json")
    ).eval()
    with torch.no_grad():
        f_val = model(torch.from_numpy(q_val).float())
    history["val_accuracy"] = float(((f_val > 0).numpy() == (y_val > 0)).mean())
    if progress is not None:
        progress(1.0)
    return FitResult(model, time.perf_counter() - start_time, epochs_run, history)


__all__ = [
    "MIN_TERM_POSITIVES",
    "REACH_MARGIN",
    "CompositeConfig",
    "CompositeHead",
    "StackedBest",
    "TermGroup",
    "TermSpec",
    "arm_reach",
    "arms_can_meet",
    "laplace_prior",
    "links_per_arm",
    "or_logit",
    "plan_terms",
    "term_arms",
    "term_probabilities",
    "train_composite",
]
