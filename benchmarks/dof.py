"""DoF scaling (paper Sec. VII): 1–6 Kuka arms (7–42 DoF), 25 obstacles, default arrangement.

    python benchmarks/dof.py --quick   # 1.5k/500, seed 0, 2 DeepCollide + 2 Fastron settings
    python benchmarks/dof.py --full    # 30k/5k, seeds 0-2, 27 + 54 settings per DoF

Full mode: 6 × 3 × 81 = 1 458 cells (three sweeps per series, one per seed); at 2 cores about
5 min per DeepCollide cell at 21 DoF and more at 42, so several days: a worker pool's job.
"""

from __future__ import annotations

import sys
from typing import Any

import studies
from matplotlib.figure import Figure
from studies import NamedSweep, Study


def build(quick: bool) -> Study:
    """DoF scaling, 7-42 DoF."""
    robots = [1, 2, 3, 4, 5, 6]
    if quick:
        data: dict[str, Any] = {"robots": robots, "seeds": [0], "train": [1_500], "test": 500}
        deepcollide = {"frequencies": [4, 12], "sigma": [1.0], "beta": [1.0]}
        fastron = {"gamma": [1.0, 10.0], "beta": [1.0], "max_updates": [1_500],
                   "max_support": [1_500]}  # fmt: skip
        seed_sets = [[0]]
    else:
        data = {"robots": robots, "train": [30_000], "test": 5_000}
        deepcollide, fastron = studies.DEEPCOLLIDE_GRID, studies.FASTRON_GRID
        seed_sets = [[0], [1], [2]]
    sweeps = []
    for seeds in seed_sets:
        cell = {**data, "seeds": seeds}
        sweeps += [
            NamedSweep(
                "deepcollide",
                studies.sweep_of(
                    "deepcollide", studies.deepcollide_params(quick, deepcollide), **cell
                ),
            ),
            NamedSweep("fastron", studies.sweep_of("fastron", fastron, **cell)),
        ]
        if quick:
            composite = {"epochs": [studies.QUICK_EPOCHS]}
            sweeps.append(
                NamedSweep(
                    "composite", studies.sweep_of("deepcollide-composite", composite, **cell)
                )
            )
    return Study(
        name="dof",
        title="DoF scaling: 1-6 arms, 25 obstacles",
        sweeps=sweeps,
        group_by=("dof",),
        plot=plot,
    )


def plot(study: Study, rows: list[dict[str, Any]]) -> list[Figure]:
    best, fixed = studies.select(rows, study.group_by)
    fig, (acc, rates, speed) = studies.figure(3, study.title + " — test set")
    studies.lines(acc, best, "dof", "accuracy", label="chosen on validation")
    studies.lines(acc, fixed, "dof", "accuracy", label="paper's fixed config", dashed=True)
    studies.majority(acc, best, "dof")
    acc.set_ylabel("test accuracy %")
    acc.legend(fontsize=7)
    studies.lines(rates, best, "dof", "tpr", label="TPR")
    studies.lines(rates, best, "dof", "tnr", label="TNR", dashed=True)
    rates.set_ylabel("% (configuration chosen on validation)")
    rates.legend(fontsize=7)
    studies.lines(speed, best, "dof", "us_per_config", label="µs/config", scale=1.0)
    studies.lines(
        speed,
        [{**r, "series": "PyBullet"} for r in best if r["series"] == "deepcollide"],
        "dof",
        "pybullet_us_per_config",
        label="labelling",
        scale=1.0,
    )
    speed.set_yscale("log")
    speed.set_ylabel("µs per configuration (CPU)")
    speed.legend(fontsize=7)
    for ax in (acc, rates, speed):
        ax.set_xlabel("DoF")
    return [fig]


if __name__ == "__main__":
    sys.exit(studies.main(build))
