"""Sample size (paper Sec. IX): 21 DoF, train on the first N configurations, one fixed test set.

    python benchmarks/sample_size.py --quick   # N ∈ {100, 300, 1k, 3k}, 1k test, seed 0
    python benchmarks/sample_size.py --full    # N ∈ {100 … 100 000}, 5k test, seeds 0-2

Fastron uses 50k/50k update/support caps (its sample-size grid: γ ∈ {1, 2, 5, 10},
β ∈ {1, 10, 500, 1000}). Full mode: 9 × 3 × (27 + 16) = 1 161 cells; the 100k DeepCollide
cells alone take ~15 min each on 2 cores (50 epochs), so expect days on this machine.
"""

from __future__ import annotations

import sys
from typing import Any

import studies
from matplotlib.figure import Figure
from studies import NamedSweep, Study

FULL_SIZES = [100, 1_000, 5_000, 10_000, 20_000, 40_000, 60_000, 80_000, 100_000]


def build(quick: bool) -> Study:
    """Sample-size study at 21 DoF."""
    caps = {"max_updates": [50_000], "max_support": [50_000]}
    if quick:
        data: dict[str, Any] = {"train": [100, 300, 1_000, 3_000], "test": 1_000}
        deepcollide = {"frequencies": [4, 12], "sigma": [1.0], "beta": [1.0]}
        fastron = {"gamma": [1.0, 10.0], "beta": [1.0, 500.0], **caps}
        seed_sets = [[0]]
    else:
        data = {"train": FULL_SIZES, "test": 5_000}
        deepcollide = studies.DEEPCOLLIDE_GRID
        fastron = {"gamma": [1.0, 2.0, 5.0, 10.0], "beta": [1.0, 10.0, 500.0, 1000.0], **caps}
        seed_sets = [[0], [1], [2]]
    sweeps = []
    for seeds in seed_sets:
        params = studies.deepcollide_params(quick, deepcollide)
        sweeps += [
            NamedSweep("deepcollide", studies.sweep_of("deepcollide", params, seeds=seeds, **data)),
            NamedSweep("fastron", studies.sweep_of("fastron", fastron, seeds=seeds, **data)),
        ]
    return Study(
        name="sample_size",
        title="Sample size, 21 DoF (3 arms, 25 obstacles)",
        sweeps=sweeps,
        group_by=("train",),
        plot=plot,
        notes=[
            "The validation split is the last 5 % of the N training rows (5 rows at N = 100, "
            "as in the paper), so selection at small N is noisy."
        ],
    )


def plot(study: Study, rows: list[dict[str, Any]]) -> list[Figure]:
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
    return [fig]


if __name__ == "__main__":
    sys.exit(studies.main(build))
