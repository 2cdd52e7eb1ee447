"""The body limit (413 JSON answers, whether the size is declared or only counted) and the
concurrency limit (503 + Retry-After past it)."""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Iterable, Iterator

import httpx
import numpy as np
from fastapi.testclient import TestClient

from service.app import create_app
from tests.helpers import (
    NPY_MEDIA_TYPE,
    TinyModel,
    asgi_client,
    held_body,
    npy,
    serve,
    settings_for,
)


def post_npy(client: TestClient, model_id: str, content: bytes | Iterable[bytes]) -> httpx.Response:
    """A binary `/predict` request: `content` as bytes (Content-Length sent) or as chunks."""
    return client.post(
        "/predict",
        content=content,
        params={"model_id": model_id},
        headers={"content-type": NPY_MEDIA_TYPE},
    )


def test_bodies_over_the_limit_are_413_with_and_without_content_length(
    tiny_model: TinyModel, model_id: str
) -> None:
    limit = 64 * 1024
    with serve(settings_for(tiny_model.root, max_body_bytes=limit)) as client:
        big = npy(np.zeros((limit // 56 + 10, 7)))
        sized = post_npy(client, model_id, big)
        assert sized.status_code == 413
        assert "detail" in sized.json()

        def chunks() -> Iterator[bytes]:
            for start in range(0, len(big), 8192):
                yield big[start : start + 8192]

        chunked = post_npy(client, model_id, chunks())
        assert chunked.status_code == 413
        assert "detail" in chunked.json()
        scenes = client.post(
            "/scenes",
            content=b"{" + b" " * limit + b"}",
            headers={"content-type": "application/json"},
        )
        assert scenes.status_code == 413
        small = npy(np.zeros((4, 7)))
        ok = post_npy(client, model_id, small)
        assert ok.status_code == 200


def test_requests_past_the_concurrency_limit_are_503_at_once_probes_excepted(
    tiny_model: TinyModel, model_id: str
) -> None:
    """Two predict requests are held mid-body (their bodies wait on an event); a third is
    refused with Retry-After without waiting, probes still answer, and the held two finish."""
    app = create_app(settings_for(tiny_model.root, max_concurrent_requests=2))
    body = json.dumps({"model_id": model_id, "configurations": [[0.0] * 7]}).encode()
    release = asyncio.Event()

    async def main() -> None:
        async with asgi_client(app) as http:
            headers = {"content-type": "application/json"}
            held = [
                asyncio.create_task(
                    http.post("/predict", content=held_body(body, release), headers=headers)
                )
                for _ in range(2)
            ]
            await asyncio.sleep(0.2)  # both are inside the app, reading their bodies
            started = time.perf_counter()
            refused = await http.post("/predict", content=body, headers=headers)
            refused_s = time.perf_counter() - started
            assert refused.status_code == 503
            assert refused.headers["retry-after"] == "1"
            assert "2 requests in progress" in refused.json()["detail"]
            assert refused_s < 5.0  # answered, not queued behind the held requests
            for probe in ("/healthz", "/readyz", "/metrics"):
                assert (await http.get(probe)).status_code == 200, probe
            release.set()
            assert [r.status_code for r in await asyncio.gather(*held)] == [200, 200]
            again = await http.post("/predict", content=body, headers=headers)
            assert again.status_code == 200

    asyncio.run(main())
