"""Pareto fronts at 21 DoF (paper Fig. 3, Tables 1–2): accuracy vs µs per configuration,
accuracy vs train seconds, TPR vs TNR, over the 27 DeepCollide and 54 Fastron FK settings.

    python benchmarks/pareto.py --quick   # 3k/1k, seed 0, 8 + 16 settings, 10 epochs: minutes
    python benchmarks/pareto.py --full    # 30k/5k, seeds 0-2, 27 + 54 settings, 50 epochs

Full mode: 243 cells; extrapolated from the quick run, about 7 h of DeepCollide (paper recipe,
~5 min per 30k cell on 2 cores) plus 2-3 h of Fastron — run it on a bigger machine or a worker
pool (`POST /sweeps` with the same grids).
"""

from __future__ import annotations

import statistics
import sys
from typing import Any

import studies
from matplotlib.figure import Figure
from studies import NamedSweep, Study


def build(quick: bool) -> Study:
    """Pareto fronts at 21 DoF."""
    data = (
        {"seeds": [0], "train": [3_000], "test": 1_000}
        if quick
        else {"seeds": [0, 1, 2], "train": [30_000], "test": 5_000}
    )
    deepcollide = (
        {"frequencies": [4, 12], "sigma": [1.0, 2.0], "beta": [1.0, 5.0]}
        if quick
        else studies.DEEPCOLLIDE_GRID
    )
    fastron = (
        {"gamma": [1.0, 10.0], "beta": [1.0, 500.0], "max_updates": [500, 3_000],
         "max_support": [300, 3_000]}
        if quick
        else studies.FASTRON_GRID
    )  # fmt: skip
    composite = {"epochs": [studies.QUICK_EPOCHS]} if quick else {}
    sweeps = [
        NamedSweep(
            "deepcollide",
            studies.sweep_of("deepcollide", studies.deepcollide_params(quick, deepcollide), **data),
        ),
        NamedSweep("fastron", studies.sweep_of("fastron", fastron, **data)),
        NamedSweep("composite", studies.sweep_of("deepcollide-composite", composite, **data)),
    ]
    return Study(
        name="pareto",
        title="Pareto fronts, 21 DoF (3 arms, 25 obstacles)",
        sweeps=sweeps,
        group_by=("train",),
        plot=plot,
        notes=[
            "Fronts are chosen on validation accuracy (lines) and drawn at test accuracy; "
            "every configuration's test point is shown."
        ],
    )


def plot(study: Study, rows: list[dict[str, Any]]) -> list[Figure]:
    best, _ = studies.select(rows, study.group_by)
    fig, (speed, train, rates) = studies.figure(3, study.title + " — test set")
    for ax, cost, label in ((speed, "us_per_config", "µs per configuration (CPU, batch 5 000"
                             " or the test size, FK included)"),
                            (train, "train_seconds", "train seconds (CPU)")):  # fmt: skip
        studies.scatter(ax, rows, cost, "accuracy", best)
        front = studies.validation_front(rows, cost)
        ax.step([r[cost] for r in front], [r["accuracy"] * 100 for r in front], where="post",
                color="black", linewidth=1, label="front chosen on validation")  # fmt: skip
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
    return [fig]


if __name__ == "__main__":
    sys.exit(studies.main(build))
