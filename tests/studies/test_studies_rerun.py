"""`benchmarks/studies.py`: a rerun of a study reuses its cached labels and trained models
(the promise every `--paper` section of docs/RESULTS.md makes)."""

from __future__ import annotations

from pathlib import Path

import studies
from studies import NamedSweep, RunStats

from deepcollide_core.registry import Registry

FASTRON = {"gamma": [1.0, 5.0], "max_updates": [200], "max_support": [200]}


def _tiny_study() -> list[NamedSweep]:
    """Two Fastron cells on one small scene: they share one labelling."""
    sweep = studies.sweep_of("fastron", FASTRON, robots=[1], obstacles=[4], train=[120], test=40)
    return [NamedSweep("fastron", sweep)]


def test_a_rerun_trains_nothing_and_a_new_registry_relabels_nothing(tmp_path: Path) -> None:
    labels = tmp_path / "labels"
    first = RunStats()
    rows = studies.run_sweeps(_tiny_study(), Registry(tmp_path / "a"), stats=first, labels=labels)
    assert (first.trained, first.reused) == (2, 0)
    assert first.labelling_seconds > 0 and len(list(labels.glob("*.json"))) == 1

    again = RunStats()
    rerun = studies.run_sweeps(_tiny_study(), Registry(tmp_path / "a"), stats=again, labels=labels)
    assert (again.trained, again.reused, again.labelling_seconds) == (0, 2, 0.0)
    assert [r["model_id"] for r in rerun] == [r["model_id"] for r in rows]

    fresh = RunStats()  # models gone, labels kept: trained again from the stored rows
    retrained = studies.run_sweeps(
        _tiny_study(), Registry(tmp_path / "b"), stats=fresh, labels=labels
    )
    assert (fresh.trained, fresh.labelling_seconds) == (2, 0.0)
    assert [r["accuracy"] for r in retrained] == [r["accuracy"] for r in rows]
