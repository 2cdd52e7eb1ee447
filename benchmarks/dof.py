"""DoF scaling (arXiv 2305.15376, Sec. VII): 1–6 Kuka arms (7–42 DoF), 25 obstacles, default
arrangement.

    python benchmarks/dof.py --quick   # 1.5k/500, seed 0, 2 DeepCollide + 2 Fastron settings
    python benchmarks/dof.py --paper   # 30k/5k, seeds 0-2, the fixed configurations, 50 epochs
    python benchmarks/dof.py --full    # 30k/5k, seeds 0-2, 27 + 54 settings per DoF

Paper mode: DeepCollide |L|=12 σ=1 β=1, Fastron γ=1 β=1 with 30k/30k caps (the paper's best
Fastron at 21 DoF) and our default model on the same 30k rows, per DoF and seed: 6 × 3 × 3 =
54 cells. The claim (DeepCollide degrades slowly with DoF, Fastron fast; DeepCollide's
inference time flat, Fastron's growing) is about how each model scales, which the fixed
configurations test; the paper's per-DoF best over its grids was picked on the test set.
Full mode: 6 × 3 × 81 = 1 458 cells, days on this machine.
"""

from __future__ import annotations

import sys
from typing import Any

import studies
from matplotlib.figure import Figure
from studies import Mode, Study

PAPER_21_DOF = {"deepcollide": 87.61, "fastron": 80.45}
"""The only per-DoF accuracies the authors released: their 21-DoF Pareto results (%)."""


def build(mode: Mode) -> Study:
    """DoF scaling, 7-42 DoF."""
    robots = [1, 2, 3, 4, 5, 6]
    if mode == "quick":
        data: dict[str, Any] = {"robots": robots, "train": [1_500], "test": 500}
        deepcollide = {"frequencies": [4, 12], "sigma": [1.0], "beta": [1.0]}
        fastron = {"gamma": [1.0, 10.0], "beta": [1.0], "max_updates": [1_500],
                   "max_support": [1_500]}  # fmt: skip
        seed_sets = [[0]]
    elif mode == "paper":
        data = {"robots": robots, "train": [30_000], "test": 5_000}
        deepcollide = studies.fixed(studies.PAPER_DEEPCOLLIDE)
        fastron = {**studies.fixed(studies.PAPER_FASTRON), "max_updates": [30_000],
                   "max_support": [30_000]}  # fmt: skip
        seed_sets = [[seed] for seed in studies.PAPER_SEEDS]
    else:
        data = {"robots": robots, "train": [30_000], "test": 5_000}
        deepcollide, fastron = studies.DEEPCOLLIDE_GRID, studies.FASTRON_GRID
        seed_sets = [[seed] for seed in studies.PAPER_SEEDS]
    sweeps = []
    for seeds in seed_sets:
        cell = {**data, "seeds": seeds}
        sweeps += studies.cell_sweeps(
            mode, deepcollide, fastron, default=mode == "paper", composite=mode == "quick", **cell
        )
    return Study(
        name="dof",
        title="DoF scaling: 1-6 arms, 25 obstacles",
        sweeps=sweeps,
        group_by=("dof",),
        plot=plot_paper if mode == "paper" else plot,
    )


def plot_paper(study: Study, rows: list[dict[str, Any]]) -> list[tuple[str, Figure]]:
    _, fixed = studies.select(rows, study.group_by)
    fig, (acc, balanced) = studies.claim_figure(
        "Accuracy vs DoF (25 obstacles, 30k train / 5k test, mean of seeds)", 2, width=12.0
    )
    studies.lines(acc, fixed, "dof", "accuracy", label="")
    studies.majority(acc, fixed, "dof")
    for series, accuracy in PAPER_21_DOF.items():
        color, _ = studies.style(series)
        acc.scatter(21, accuracy, c=color, label=f"paper: {series} (21 DoF)",
                    **studies.PAPER_MARKER)  # fmt: skip
    acc.set_ylabel("test accuracy %")
    studies.lines(balanced, fixed, "dof", "balanced_accuracy", label="")
    balanced.axhline(50, color="black", linestyle=":", label="majority rule")
    balanced.set_ylabel("test balanced accuracy % ((TPR + TNR) / 2)")
    for ax in (acc, balanced):
        ax.set_xlabel("DoF (7 per arm)")
        ax.set_xticks([7, 14, 21, 28, 35, 42])
    studies.outside_legend(balanced)
    fig_t, (speed,) = studies.claim_figure("Inference time vs DoF (CPU, batch 5 000)")
    studies.lines(speed, fixed, "dof", "us_per_config", label="", scale=1.0)
    pybullet = [{**r, "series": "PyBullet"} for r in fixed if r["series"] == "deepcollide"]
    studies.lines(speed, pybullet, "dof", "pybullet_us_per_config", label="labelling", scale=1.0)
    speed.scatter(21, 45.1, c="tab:blue", label="paper: deepcollide CPU (21 DoF)",
                  **studies.PAPER_MARKER)  # fmt: skip
    speed.scatter(21, 401.0, c="tab:orange", label="paper: fastron (21 DoF)",
                  **studies.PAPER_MARKER)  # fmt: skip
    speed.set_yscale("log")
    speed.set_xlabel("DoF (7 per arm)")
    speed.set_xticks([7, 14, 21, 28, 35, 42])
    speed.set_ylabel("µs per configuration")
    studies.outside_legend(speed)
    return [("accuracy", fig), ("inference", fig_t)]


def plot(study: Study, rows: list[dict[str, Any]]) -> list[tuple[str, Figure]]:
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
    return [("", fig)]


if __name__ == "__main__":
    sys.exit(studies.main(build))
