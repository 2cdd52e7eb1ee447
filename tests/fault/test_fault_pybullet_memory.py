"""PyBullet keeps memory flat: labelling many configurations in one world, and opening and
closing many worlds, must not grow this process's resident memory.

The default run labels 200 000 configurations (about 20 s on 2 cores); `DEEPCOLLIDE_SOAK=1`
labels 10^6, the issue's figure. Both measure after a warm-up chunk, so allocator pools and
PyBullet's first contact caches are in the baseline.
"""

from __future__ import annotations

import os

import numpy as np
import psutil
import pybullet
import pytest

from deepcollide_core.simulation import CollisionWorld
from deepcollide_core.uploads import joint_limits
from tests.helpers import one_arm_scene

SOAK = os.environ.get("DEEPCOLLIDE_SOAK") == "1"
CONFIGURATIONS = 1_000_000 if SOAK else 200_000
CHUNK = 10_000
GROWTH_LIMIT_MB = 20.0
"""A leak of one small object per configuration would be ~20 MB at 200 000 (100 B each)."""

pytestmark = pytest.mark.timeout(900 if SOAK else 120)


def rss_mb() -> float:
    return psutil.Process().memory_info().rss / 1e6


@pytest.mark.slow
def test_labelling_many_configurations_keeps_memory_flat() -> None:
    scene = one_arm_scene()
    lower, upper = joint_limits(scene)
    rng = np.random.default_rng(0)
    samples = []
    with CollisionWorld(scene) as world:
        world.label(rng.uniform(lower, upper, (CHUNK, len(lower))))  # warm-up
        baseline = rss_mb()
        peak = baseline
        for _ in range(CONFIGURATIONS // CHUNK):
            labels = world.label(rng.uniform(lower, upper, (CHUNK, len(lower))))
            assert len(labels.collision) == CHUNK
            peak = max(peak, rss_mb())
            samples.append(peak)
    growth = samples[-1] - baseline
    print(
        f"PyBullet labelled {CONFIGURATIONS} configurations in one world: RSS {baseline:.0f} MB "
        f"after warm-up, {samples[-1]:.0f} MB at the end ({growth:+.1f} MB)"
    )
    assert growth < GROWTH_LIMIT_MB
    half = samples[len(samples) // 2]
    assert samples[-1] - half < GROWTH_LIMIT_MB / 2  # not creeping in the second half either


def test_opening_and_closing_worlds_leaks_neither_memory_nor_clients() -> None:
    scene = one_arm_scene()
    q = np.zeros((10, 7))
    for _ in range(5):  # warm-up
        with CollisionWorld(scene) as world:
            world.label(q)
    baseline = rss_mb()
    for _ in range(100):
        with CollisionWorld(scene) as world:
            world.label(q)
            client = world.client
    growth = rss_mb() - baseline
    print(f"100 PyBullet worlds opened and closed: RSS {growth:+.1f} MB")
    assert growth < GROWTH_LIMIT_MB
    assert not pybullet.isConnected(physicsClientId=client)
