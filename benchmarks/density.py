"""Collision density (paper Sec. VIII): 3 arms, 10-60 obstacles, close and far arrangements.

The x-axis is each environment's test collision rate (as in the paper); every environment is
a point of its own (not averaged over seeds).

    python benchmarks/density.py --quick   # O ∈ {10, 30, 60} × close/far, seed 0, 1.5k/500
    python benchmarks/density.py --full    # O ∈ {10 … 60} × close/far × seeds 0-2 = 36 envs

Full mode: 36 environments × 81 settings = 2 916 cells at 30k/5k (six sweeps per series, one
per seed and arrangement): about ten days of 2-core CPU; a worker pool's job.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np
import studies
from matplotlib.figure import Figure
from studies import NamedSweep, Study


def build(quick: bool) -> Study:
    """Collision-density study, 21 DoF."""
    if quick:
        data: dict[str, Any] = {"obstacles": [10, 30, 60], "train": [1_500], "test": 500}
        deepcollide = {"frequencies": [4, 12], "sigma": [1.0], "beta": [1.0]}
        fastron = {"gamma": [1.0, 10.0], "beta": [1.0], "max_updates": [1_500],
                   "max_support": [1_500]}  # fmt: skip
        seeds = [0]
    else:
        data = {"obstacles": [10, 20, 30, 40, 50, 60], "train": [30_000], "test": 5_000}
        deepcollide, fastron = studies.DEEPCOLLIDE_GRID, studies.FASTRON_GRID
        seeds = [0, 1, 2]
    params = studies.deepcollide_params(quick, deepcollide)
    sweeps = [
        NamedSweep(
            series,
            studies.sweep_of(kind, grid, arrangement=[arrangement], seeds=[seed], **data),
        )
        for seed in seeds
        for arrangement in ("close", "far")
        for series, kind, grid in (
            ("deepcollide", "deepcollide", params),
            ("fastron", "fastron", fastron),
        )  # fmt: skip
    ]
    return Study(
        name="density",
        title="Collision density: 3 arms, 10-60 obstacles, close and far",
        sweeps=sweeps,
        group_by=("obstacles", "arrangement", "seed"),
        plot=plot,
        notes=["Each row is one environment; `seed` is listed because seeds are not averaged."],
    )


def plot(study: Study, rows: list[dict[str, Any]]) -> list[Figure]:
    best, fixed = studies.select(rows, study.group_by)
    fig, (acc, rates) = studies.figure(2, study.title + " — test set")
    studies.scatter(
        acc,
        best,
        "test_collision_rate",
        "accuracy",
        scale=(100.0, 100.0),
        what="chosen on validation",
    )
    for row in fixed:
        color, marker = studies.style(row["series"])
        acc.scatter(row["test_collision_rate"] * 100, row["accuracy"] * 100, marker="x", c=color)
    density = np.linspace(0.0, 1.0, 101)
    acc.plot(density * 100, np.maximum(density, 1 - density) * 100, "k:", label="majority rule")
    acc.set_xlabel("test collision rate % (one point per environment)")
    acc.set_ylabel("test accuracy % (o: chosen on validation, x: fixed)")
    acc.legend(fontsize=7)
    studies.scatter(
        rates, best, "test_collision_rate", "tpr", scale=(100.0, 100.0), what="chosen on validation"
    )
    for row in best:
        color, _ = studies.style(row["series"])
        rates.scatter(row["test_collision_rate"] * 100, row["tnr"] * 100, marker="v", c=color)
    rates.set_xlabel("test collision rate %")
    rates.set_ylabel("TPR % (o/s) and TNR % (v), chosen on validation")
    return [fig]


if __name__ == "__main__":
    sys.exit(studies.main(build))
