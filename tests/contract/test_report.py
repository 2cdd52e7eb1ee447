"""benchmarks/report.py writes docs/PERFORMANCE.md's tables from the benchmarks' results files:
a table rendered from a small results file, only the marked regions replaced, and the page's
own regions all known to it. No benchmark runs here."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Any

import pytest
import report

ROOT = Path(__file__).resolve().parents[2]


def latency_results() -> dict[str, Any]:
    """A latency.json as benchmarks/latency.py writes it, cut down to the default kind."""
    library = [
        {
            "kind": "deepcollide-links",
            "contention": busy,
            "batch": batch,
            "us_per_call": per_config * batch,
            "us_per_config": per_config,
            "pybullet_us_per_config": 150.0,
            "speedup": 150.0 / per_config,
            "threads": 2,
        }
        for batch, idle in ((1, 300.0), (20, 30.0))
        for busy, per_config in ((False, idle), (True, 2 * idle))
    ]
    return {
        "command": "python benchmarks/latency.py --registry benchmarks/out/registry",
        "machine": {"cpu": "Test CPU", "vector_units": ["avx2"], "cores": 2, "torch_threads": 2},
        "library": library,
        "verified": {
            "pybullet_us_per_config": 150.0,
            "us_per_config_batch20": 10.0,
            "us_per_config_batch5000": 5.0,
            "agreement": 0.9999,
            "fraction_verified": 0.04,
        },
        "http": {"json_batch1_p50_ms": 0.8, "npy_batch20000_configs_per_s": 100_000.0},
        "train_30k_s": 50.0,
    }


PAGE = """# Where the time goes

Prose before, with a number that is not ours to touch: 42 µs.

<!-- report:latency -->
| stale | table |
|---|---|
<!-- /report:latency -->

Prose between.

<!-- report:serving -->
kept as it is: no serving.json in this results directory
<!-- /report:serving -->

Prose after.
"""


def test_renders_the_latency_table_from_a_results_file(tmp_path: Path) -> None:
    (tmp_path / "latency.json").write_text(json.dumps(latency_results()))
    text, used = report.render(tmp_path, PAGE)
    assert used == ["latency.json"]
    assert "| deepcollide-links (default) | 1 | 300 | 300.0 | 0.5× | 600.0 | 2.0× |" in text
    assert "| deepcollide-links (default) | 20 | 600 | 30.0 | 5.0× | 60.0 | 2.0× |" in text
    assert "`python benchmarks/latency.py --registry benchmarks/out/registry`" in text
    assert "Test CPU (avx2), 2 cores" in text
    assert "150 µs/config on the same rows in the same run" in text
    assert "| stale | table |" not in text


def test_replaces_only_the_marked_regions(tmp_path: Path) -> None:
    (tmp_path / "latency.json").write_text(json.dumps(latency_results()))
    text, _ = report.render(tmp_path, PAGE)
    before, _, rest = PAGE.partition("<!-- report:latency -->\n")
    assert text.startswith(before + "<!-- report:latency -->\n")
    after = rest[rest.index("<!-- /report:latency -->") :]
    assert text.endswith(after)  # the closing marker, the serving region and the prose after
    assert text.count("<!-- report:") == PAGE.count("<!-- report:")
    again, _ = report.render(tmp_path, text)
    assert again == text  # rendering twice changes nothing


def test_targets_say_met_or_missed_by_how_much(tmp_path: Path) -> None:
    (tmp_path / "latency.json").write_text(json.dumps(latency_results()))
    page = "<!-- report:targets -->\n<!-- /report:targets -->\n"
    text, _ = report.render(tmp_path, page)
    assert "| library call, batch 1 | ≤ 100 µs | 300 µs | missed (3.0×) |" in text
    assert "| HTTP JSON, batch 1, one client, p50 | ≤ 1.0 ms | 0.8 ms | met |" in text
    assert "verified mode vs PyBullet, batch 20 | ≥ 10.0× | 15.0× (10.0 vs PyBullet's 150" in text
    assert "default job" not in text  # not in this run: no row, no placeholder


def test_a_region_without_its_closing_marker_is_an_error(tmp_path: Path) -> None:
    (tmp_path / "latency.json").write_text(json.dumps(latency_results()))
    with pytest.raises(ValueError, match="without a closing marker: latency"):
        report.render(tmp_path, "<!-- report:latency -->\nthe rest of the page\n")
    with pytest.raises(ValueError, match="no renderer"):
        report.render(tmp_path, "<!-- report:nonsense -->\n<!-- /report:nonsense -->\n")


def test_the_main_writes_the_page_and_keeps_the_files_it_used(tmp_path: Path) -> None:
    results, keep, page = tmp_path / "out", tmp_path / "keep", tmp_path / "PERFORMANCE.md"
    results.mkdir()
    (results / "latency.json").write_text(json.dumps(latency_results()))
    page.write_text(PAGE)
    assert report.main(["--results", str(results), "--doc", str(page), "--keep", str(keep)]) == 0
    assert (keep / "latency.json").read_text() == (results / "latency.json").read_text()
    assert "| deepcollide-links (default) | 20 |" in page.read_text()
    assert "kept as it is: no serving.json" in page.read_text()


def test_performance_md_is_what_report_renders_from_the_kept_files() -> None:
    """Every region of docs/PERFORMANCE.md has a renderer, and the tables there are exactly
    what report.py writes from docs/results/bench (no hand edits inside the markers)."""
    page = (ROOT / "docs" / "PERFORMANCE.md").read_text()
    names = report.OPENING.findall(page)
    assert names and set(names) <= set(report.SECTIONS)
    text, used = report.render(report.KEEP, page, report.KEEP.relative_to(ROOT))
    assert used, "no results file in docs/results/bench"
    assert text == page


def test_make_bench_renders_the_page_last() -> None:
    commands = subprocess.run(
        ["make", "--no-print-directory", "-n", "bench"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    ).stdout.splitlines()
    assert "benchmarks/report.py" in commands[-1]
