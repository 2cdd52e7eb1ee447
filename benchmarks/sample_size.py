"""Sample size (arXiv 2305.15376, Sec. IX): 21 DoF, train on the first N configurations, one
fixed test set.

    python benchmarks/sample_size.py --quick   # N ∈ {100, 300, 1k, 3k}, 1k test, seed 0
    python benchmarks/sample_size.py --paper   # N ∈ {100, 1k, 10k, 30k, 100k}, seeds 0-2
    python benchmarks/sample_size.py --full    # N ∈ {100 … 100 000}, 5k test, seeds 0-2

Fastron uses 50k/50k update/support caps (its sample-size grid: γ ∈ {1, 2, 5, 10},
β ∈ {1, 10, 500, 1000}). Paper mode: DeepCollide |L|=12 σ=1 β=1 (50 epochs), Fastron γ=1 β=1
with 50k/50k caps and our default model, each on the same first N rows, N log-spaced over the
paper's 10^2 … 10^5 (its 5k, 20k, 40k, 60k and 80k points are left out; 30k is the Pareto
study's cell): 3 seeds × 5 sizes × 3 = 45 cells. Full mode: 9 × 3 × (27 + 16) = 1 161 cells.
"""

from __future__ import annotations

import sys
from typing import Any

import studies
from matplotlib.figure import Figure
from studies import Mode, Study

FULL_SIZES = [100, 1_000, 5_000, 10_000, 20_000, 40_000, 60_000, 80_000, 100_000]
PAPER_SIZES = [100, 1_000, 10_000, 30_000, 100_000]


def build(mode: Mode) -> Study:
    """Sample-size study at 21 DoF."""
    caps = {"max_updates": [50_000], "max_support": [50_000]}
    if mode == "quick":
        data: dict[str, Any] = {"train": [100, 300, 1_000, 3_000], "test": 1_000}
        deepcollide = {"frequencies": [4, 12], "sigma": [1.0], "beta": [1.0]}
        fastron = {"gamma": [1.0, 10.0], "beta": [1.0, 500.0], **caps}
        seed_sets = [[0]]
    elif mode == "paper":
        data = {"train": PAPER_SIZES, "test": 5_000}
        deepcollide = studies.fixed(studies.PAPER_DEEPCOLLIDE)
        fastron = {**studies.fixed(studies.PAPER_FASTRON), **caps}
        seed_sets = [[seed] for seed in studies.PAPER_SEEDS]
    else:
        data = {"train": FULL_SIZES, "test": 5_000}
        deepcollide = studies.DEEPCOLLIDE_GRID
        fastron = {"gamma": [1.0, 2.0, 5.0, 10.0], "beta": [1.0, 10.0, 500.0, 1000.0], **caps}
        seed_sets = [[seed] for seed in studies.PAPER_SEEDS]
    sweeps = []
    for seeds in seed_sets:
        sweeps += studies.cell_sweeps(
            mode, deepcollide, fastron, default=mode == "paper", seeds=seeds, **data
        )
    return Study(
        name="sample_size",
        title="Sample size, 21 DoF (3 arms, 25 obstacles)",
        sweeps=sweeps,
        group_by=("train",),
        plot=plot_paper if mode == "paper" else plot,
        notes=[
            "The validation split is the last 5 % of the N training rows (5 rows at N = 100, "
            "as in the paper), so selection at small N is noisy."
        ],
    )


def plot_paper(study: Study, rows: list[dict[str, Any]]) -> list[tuple[str, Figure]]:
    _, fixed = studies.select(rows, study.group_by)
    fig, (acc,) = studies.claim_figure("Accuracy vs training-set size, 21 DoF, 5k test")
    studies.lines(acc, fixed, "train", "accuracy", label="")
    studies.majority(acc, fixed, "train")
    acc.scatter(30_000, 87.61, c="tab:blue", label="paper: deepcollide (30k, Pareto study)",
                **studies.PAPER_MARKER)  # fmt: skip
    acc.scatter(30_000, 80.45, c="tab:orange", label="paper: fastron (30k, Pareto study)",
                **studies.PAPER_MARKER)  # fmt: skip
    acc.set_ylabel("test accuracy % (mean of seeds)")
    fig_t, (train,) = studies.claim_figure("Training time vs training-set size, 21 DoF")
    studies.lines(train, fixed, "train", "train_seconds", label="", scale=1.0)
    train.scatter(30_000, 14.14, c="tab:blue", label="paper: deepcollide (GPU, 30k)",
                  **studies.PAPER_MARKER)  # fmt: skip
    train.scatter(30_000, 42.1, c="tab:orange", label="paper: fastron (30k/30k)",
                  **studies.PAPER_MARKER)  # fmt: skip
    train.set_yscale("log")
    train.set_ylabel("training seconds (CPU, 2 cores)")
    for ax in (acc, train):
        ax.set_xscale("log")
        ax.set_xlabel("training configurations N")
        studies.outside_legend(ax)
    return [("accuracy", fig), ("training", fig_t)]


def plot(study: Study, rows: list[dict[str, Any]]) -> list[tuple[str, Figure]]:
    best, fixed = studies.select(rows, study.group_by)
    fig, (acc, train) = studies.figure(2, study.title + " — test set")
    studies.lines(acc, best, "train", "accuracy", label="chosen on validation")
    studies.lines(acc, fixed, "train", "accuracy", label="paper's fixed config", dashed=True)
    studies.majority(acc, best, "train")
    acc.set_ylabel("test accuracy %")
    studies.lines(train, best, "train", "train_seconds", label="chosen on validation", scale=1.0)
    train.set_ylabel("train seconds (CPU)")
    for ax in (acc, train):
        ax.set_xscale("log")
        ax.set_xlabel("training configurations N")
        ax.legend(fontsize=7)
    return [("", fig)]


if __name__ == "__main__":
    sys.exit(studies.main(build))
