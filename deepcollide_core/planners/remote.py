"""The model's edge checks from a running DeepCollide service, for a planner in another process.

Each edge is one `POST /predict/segments` and each state one `POST /predict`, with an
`.npy` body (no JSON float parsing on either side) and the options as query parameters; the
joint limits come from the model's manifest (`GET /models/{id}`). Only httpx is needed, so the
planner's process does not load the model, torch's threads or PyBullet; its CPU time then
excludes the server's.
"""

from __future__ import annotations

import io
from typing import Any

import httpx
import numpy as np

from deepcollide_core.errors import DeepCollideError
from deepcollide_core.planners.edges import DEFAULT_RESOLUTION, EdgeChecker
from deepcollide_core.types import Closing

__all__ = ["RemoteEdges", "ServiceError"]

_NPY_MEDIA_TYPE = "application/x-npy"


class ServiceError(DeepCollideError):
    """The service answered 4xx/5xx; the message carries its `detail`."""


class RemoteEdges(EdgeChecker, Closing):
    """A served model at one operating point (threshold | safety | verify), over HTTP.

    `http` injects a ready `httpx.Client` (Starlette's `TestClient` for an in-process app);
    otherwise one is opened here and closed by `close()` or the context manager.
    """

    def __init__(
        self,
        url: str,
        model_id: str,
        resolution: float = DEFAULT_RESOLUTION,
        *,
        threshold: float | None = None,
        safety: float | None = None,
        verify: bool = False,
        api_key: str | None = None,
        timeout: float = 30.0,
        http: httpx.Client | None = None,
    ) -> None:
        self._url = url.rstrip("/")
        self._http = http if http is not None else httpx.Client(timeout=timeout)
        self._owns_http = http is None
        self._headers = {"X-API-Key": api_key} if api_key is not None else {}
        try:
            limits = self._call("GET", f"/models/{model_id}")["joint_limits"]
        except (httpx.HTTPError, ServiceError):
            self.close()
            raise
        super().__init__(np.array(limits["lower"]), np.array(limits["upper"]), resolution)
        self._params: dict[str, Any] = {
            "model_id": model_id,
            "resolution": resolution,
            "verify": verify,
            **({"threshold": threshold} if threshold is not None else {}),
            **({"safety": safety} if safety is not None else {}),
        }

    def _call(self, method: str, path: str, **kwargs: Any) -> dict[str, Any]:
        headers = {**self._headers, **kwargs.pop("headers", {})}
        response = self._http.request(method, self._url + path, headers=headers, **kwargs)
        if response.is_error:
            try:
                detail = response.json().get("detail", response.text)
            except ValueError:
                detail = response.text
            raise ServiceError(f"{method} {path}: HTTP {response.status_code}: {detail}")
        answer: dict[str, Any] = response.json()
        return answer

    def _post_npy(self, path: str, array: np.ndarray, params: dict[str, Any]) -> dict[str, Any]:
        buffer = io.BytesIO()
        np.save(buffer, np.asarray(array, dtype=np.float64), allow_pickle=False)
        content = buffer.getvalue()
        headers = {"Content-Type": _NPY_MEDIA_TYPE}
        return self._call("POST", path, params=params, content=content, headers=headers)

    def first_collision(
        self, start: np.ndarray, end: np.ndarray, earliest: bool = True
    ) -> float | None:
        params = {**self._params, "earliest": earliest}
        answer = self._post_npy("/predict/segments", np.array([(start, end)]), params)
        self.configurations += answer["configurations"]
        self.verified += answer["verified"]
        first: float | None = answer["first_collision"][0]
        return first

    def is_free(self, q: np.ndarray) -> bool:
        """One `/predict` row, decided as the local `ModelEdges.is_free` decides it."""
        params = {k: v for k, v in self._params.items() if k != "resolution"}
        answer = self._post_npy("/predict", np.asarray(q)[None], params)
        self.configurations += 1
        self.verified += answer["verified"]
        return not answer["collision"][0]

    def close(self) -> None:
        if self._owns_http:
            self._http.close()
