"""A model hot swap under load: no request fails.

8 client threads post to "the current model" of a real `python -m service`, back to back.
Meanwhile an operator swaps it twice: a new version is published into the shared registry
(as a worker does), traffic moves to it, and after a drain of in-flight requests the old one
is deleted through the API; then the deleted id is re-published and traffic moves back. The
new version is cold when traffic reaches it, so its load happens under load. Every request
must be answered 200 with exactly the probabilities its model gives, and name that model.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from deepcollide_core.predictor import Predictor
from deepcollide_core.registry import Registry
from tests.fault.processes import registry_copy, service
from tests.helpers import API_KEY, TinyModel

pytestmark = [pytest.mark.timeout(240), pytest.mark.slow]

CLIENTS = 8
PHASE_S = 2.0
"""Traffic time on each version between swaps."""
DRAIN_S = 0.5
"""Between moving traffic and deleting the old version: requests already sent finish."""
NEW_VERSION = "m-00000000000000b2"


def test_delete_and_republish_under_load_fails_no_request(
    tiny_model: TinyModel, tiny_predictor: Predictor, tmp_path: Path
) -> None:
    root = registry_copy(tiny_model.root, tmp_path / "registry")
    registry = Registry(root)
    tensors, manifest = registry.load_model(tiny_model.model_id)
    old = tiny_model.model_id
    q = np.random.default_rng(8).uniform(tiny_predictor.lower, tiny_predictor.upper, (16, 7))
    expected = tiny_predictor.predict_proba(q)
    current = [old]
    stop = threading.Event()
    results: list[list[tuple[int, str, str, bool]]] = [[] for _ in range(CLIENTS)]
    env = {"DEEPCOLLIDE_API_KEY": API_KEY}

    with service(root, tmp_path / "logs", env) as api:

        def client(mine: list[tuple[int, str, str, bool]]) -> None:
            with httpx.Client(base_url=api.url, timeout=10.0) as http:
                while not stop.is_set():
                    model_id = current[0]
                    body = {
                        "model_id": model_id,
                        "configurations": q.tolist(),
                        "return_probabilities": True,
                    }
                    answer = http.post("/predict", json=body)
                    ok = answer.status_code == 200 and bool(
                        np.allclose(answer.json()["probability"], expected, atol=1e-6, rtol=0)
                    )
                    named = answer.json().get("model_id", "") if ok else answer.text[:200]
                    mine.append((answer.status_code, model_id, named, ok))

        threads = [threading.Thread(target=client, args=(r,)) for r in results]
        for thread in threads:
            thread.start()
        admin = httpx.Client(base_url=api.url, headers={"X-API-Key": API_KEY}, timeout=10.0)
        try:
            time.sleep(PHASE_S)
            for retired, fresh in ((old, NEW_VERSION), (NEW_VERSION, old)):
                # publish the new version (a worker writing the shared registry) ...
                published = manifest.model_copy(update={"model_id": fresh})
                registry.publish_model(fresh, tensors, published)
                current[0] = fresh  # ... move traffic to it, drain, delete the old one
                time.sleep(DRAIN_S)
                assert admin.delete(f"/models/{retired}").status_code == 200
                assert admin.get(f"/models/{retired}").status_code == 404
                time.sleep(PHASE_S)
        finally:
            stop.set()
            for thread in threads:
                thread.join(30)
            admin.close()

    records = [record for mine in results for record in mine]
    by_model = {model: sum(r[1] == model for r in records) for model in (old, NEW_VERSION)}
    print(f"hot swap under load: {len(records)} requests {by_model}, swaps at 2 s and 4.5 s")
    assert all(not thread.is_alive() for thread in threads)
    failed = [r for r in records if not r[3]]
    assert failed == [], failed[:5]
    assert all(named == model for _, model, named, _ in records)
    assert min(by_model.values()) > CLIENTS  # both versions served real traffic
