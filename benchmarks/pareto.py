"""Pareto fronts at 21 DoF (arXiv 2305.15376, Fig. 3, Tables 1–2): accuracy vs µs per
configuration, accuracy vs train seconds, TPR vs TNR.

    python benchmarks/pareto.py --quick   # 3k/1k, seed 0, 8 + 16 settings, 10 epochs: minutes
    python benchmarks/pareto.py --paper   # 30k/5k, seeds 0-2, 50 epochs, the claims' grid
    python benchmarks/pareto.py --full    # 30k/5k, seeds 0-2, 27 + 54 settings, 50 epochs

Paper mode: DeepCollide |L| ∈ {4, 8, 12} × σ ∈ {0.5, 1, 2} at β = 1 (the plane of the paper's
grid that holds its whole accuracy front), Fastron FK γ ∈ {1, 10}, β = 1, 30k updates with
3k or 30k support points (the paper's best Fastron and its cheapest-to-train front point), and
our default model on the same 30k rows: 3 × (9 + 4 + 1) = 42 cells. The β > 1 half of the
paper's grid (the TPR/TNR front) is not run. Full mode: 243 cells, a worker pool's job.
"""

from __future__ import annotations

import statistics
import sys
from typing import Any

import studies
from matplotlib.figure import Figure
from studies import Mode, Study

PAPER_POINTS: dict[str, list[tuple[str, float, float, float]]] = {
    "us_per_config": [
        ("deepcollide", 45.1, 87.61, 1.33),  # CPU, |L|=12 σ=1 β=1
        ("deepcollide", 2.40, 87.43, 2.01),  # GPU, same configuration
        ("fastron", 401.0, 80.45, 2.3),  # γ=1 β=1 30k/30k, the best Fastron
        ("fastron", 85.0, 70.88, 2.15),  # γ=10 β=1 30k/3k
    ],
    "train_seconds": [
        ("deepcollide", 14.14, 87.61, 1.33),  # |L|=12 σ=1 β=1 (GPU training)
        ("deepcollide", 12.53, 87.44, 0.98),  # |L|=4 σ=2 β=1
        ("fastron", 42.1, 80.45, 2.3),
        ("fastron", 10.04, 70.88, 2.15),
    ],
}
"""(series, x, accuracy %, std): the authors' released results (github.com/gabeguo/
RobotConfigSpaceGen, `_GenerateEnvironment/pareto_charts/*.csv`; mean of seeds 0-2, 30k/5k)."""


def build(mode: Mode) -> Study:
    """Pareto fronts at 21 DoF."""
    if mode == "quick":
        data: dict[str, Any] = {"seeds": [0], "train": [3_000], "test": 1_000}
        deepcollide = {"frequencies": [4, 12], "sigma": [1.0, 2.0], "beta": [1.0, 5.0]}
        fastron = {"gamma": [1.0, 10.0], "beta": [1.0, 500.0], "max_updates": [500, 3_000],
                   "max_support": [300, 3_000]}  # fmt: skip
    elif mode == "paper":
        data = {"seeds": studies.PAPER_SEEDS, "train": [30_000], "test": 5_000}
        deepcollide = studies.PARETO_DEEPCOLLIDE_GRID
        fastron = {"gamma": [1.0, 10.0], "beta": [1.0], "max_updates": [30_000],
                   "max_support": [3_000, 30_000]}  # fmt: skip
    else:
        data = {"seeds": studies.PAPER_SEEDS, "train": [30_000], "test": 5_000}
        deepcollide, fastron = studies.DEEPCOLLIDE_GRID, studies.FASTRON_GRID
    # Quick runs put the compositional model where the others have our default one.
    quick = mode == "quick"
    sweeps = studies.cell_sweeps(
        mode, deepcollide, fastron, default=not quick, composite=quick, **data
    )
    return Study(
        name="pareto",
        title="Pareto fronts, 21 DoF (3 arms, 25 obstacles)",
        sweeps=sweeps,
        group_by=("train",),
        plot=plot_paper if mode == "paper" else plot,
        notes=[
            "Fronts are chosen on validation accuracy and drawn at test accuracy; each point is "
            "one configuration, averaged over the seeds that ran."
        ],
    )


def _front(ax: Any, configs: list[dict[str, Any]], cost: str) -> None:
    front = studies.validation_front(configs, cost)
    ax.step([r[cost] for r in front], [r["accuracy"] * 100 for r in front], where="post",
            color="black", linewidth=1, label="our front (chosen on validation)")  # fmt: skip


def _paper(ax: Any, cost: str) -> None:
    for series, x, accuracy, _ in PAPER_POINTS[cost]:
        color, _ = studies.style(series)
        ax.scatter(x, accuracy, c=color, label=f"paper: {series}", **studies.PAPER_MARKER)


def plot_paper(study: Study, rows: list[dict[str, Any]]) -> list[tuple[str, Figure]]:
    seeds = studies.complete_seeds(rows, study.group_by)  # main() plots only these rows
    configs = studies.per_config(rows, study.group_by)
    which = f"mean of {studies.seeds_label(seeds)}"
    majority = statistics.fmean(
        {r["seed"]: r["majority_accuracy"] for r in rows}.values()
    )  # one test set per seed
    out = []
    for suffix, cost, label in (
        ("inference", "us_per_config", "µs per configuration (CPU, batch 5 000, FK included)"),
        ("training", "train_seconds", "training seconds (CPU, 2 cores)"),
    ):
        what = "inference time" if cost == "us_per_config" else "training time"
        fig, (ax,) = studies.claim_figure(
            f"Accuracy vs {what}, 21 DoF, 30k train / 5k test ({which})"
        )
        studies.scatter(ax, configs, cost, "accuracy", what="one config each")
        _front(ax, configs, cost)
        _paper(ax, cost)
        ax.axhline(majority * 100, color="black", linestyle=":", label="majority rule")
        if cost == "us_per_config":
            bullet = statistics.median(r["pybullet_us_per_config"] for r in rows)
            ax.axvline(bullet, color="gray", linestyle="--", label="PyBullet (median)")
        ax.set_xscale("log")
        ax.set_xlabel(label)
        ax.set_ylabel("test accuracy %")
        studies.outside_legend(ax)
        out.append((suffix, fig))
    fig, (ax,) = studies.claim_figure(f"TPR vs TNR, 21 DoF, β = 1 only ({which})")
    studies.scatter(ax, configs, "tnr", "tpr", scale=(100.0, 100.0), what="one config")
    ax.scatter(81.9, 89.9, c="tab:blue", label="paper: deepcollide |L|=12 σ=1 β=1",
               **studies.PAPER_MARKER)  # fmt: skip
    ax.scatter(69.4, 84.8, c="tab:orange", label="paper: fastron γ=1 β=1 30k/30k",
               **studies.PAPER_MARKER)  # fmt: skip
    ax.set_xlabel("TNR % (free configurations called free)")
    ax.set_ylabel("TPR % (collisions caught)")
    studies.outside_legend(ax)
    out.append(("rates", fig))
    return out


def plot(study: Study, rows: list[dict[str, Any]]) -> list[tuple[str, Figure]]:
    best, _ = studies.select(rows, study.group_by)
    fig, (speed, train, rates) = studies.figure(3, study.title + " — test set")
    for ax, cost, label in ((speed, "us_per_config", "µs per configuration (CPU, batch 5 000"
                             " or the test size, FK included)"),
                            (train, "train_seconds", "train seconds (CPU)")):  # fmt: skip
        studies.scatter(ax, rows, cost, "accuracy", best)
        _front(ax, rows, cost)
        ax.axhline(rows[0]["majority_accuracy"] * 100, color="black", linestyle=":",
                   label="majority rule")  # fmt: skip
        ax.set_xscale("log")
        ax.set_xlabel(label)
        ax.set_ylabel("test accuracy %")
    bullet = statistics.median(r["pybullet_us_per_config"] for r in rows)
    speed.axvline(bullet, color="gray", linestyle="--", label="PyBullet (median over cells)")
    speed.legend(fontsize=7)
    studies.scatter(rates, rows, "tnr", "tpr", best, scale=(100.0, 100.0))
    rates.set_xlabel("TNR %")
    rates.set_ylabel("TPR %")
    rates.legend(fontsize=7)
    return [("", fig)]


if __name__ == "__main__":
    sys.exit(studies.main(build))
