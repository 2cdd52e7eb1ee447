"""The app as a whole: its OpenAPI document and what it is built from."""

from __future__ import annotations

import re

from fastapi.testclient import TestClient

from tests.helpers import NPY_MEDIA_TYPE


def test_openapi_documents_both_predict_bodies(client: TestClient) -> None:
    schema = client.get("/openapi.json").json()
    body = schema["paths"]["/predict"]["post"]["requestBody"]["content"]
    assert set(body) == {"application/json", NPY_MEDIA_TYPE}
    for path in ("/scenes", "/jobs/{job_id}", "/models/{model_id}/metrics", "/readyz"):
        assert path in schema["paths"]


def test_openapi_lists_the_query_parameters_of_the_binary_bodies(client: TestClient) -> None:
    paths = client.get("/openapi.json").json()["paths"]
    expected = {
        "/predict": {"model_id", "device", "threshold", "safety", "verify", "return_probabilities"},
        "/predict/segments": {
            "model_id",
            "device",
            "threshold",
            "safety",
            "verify",
            "resolution",
            "earliest",
        },
    }
    for path, names in expected.items():
        operation = paths[path]["post"]
        query = {p["name"]: p for p in operation["parameters"] if p["in"] == "query"}
        assert set(query) == names, path
        assert "required there" in query["model_id"]["description"]
        assert NPY_MEDIA_TYPE in operation["requestBody"]["content"]
    gradient = paths["/predict"]["post"]["requestBody"]["content"]["application/json"]
    assert "return_gradient" in gradient["schema"]["properties"]


def test_the_predict_routes_document_the_read_key_they_check_themselves(
    client: TestClient,
) -> None:
    """The predict routes check the read key without FastAPI's dependency (see
    `deps.reader_state`); their OpenAPI entries still say they need it, as other reads do."""
    paths = client.get("/openapi.json").json()["paths"]
    guarded = paths["/models"]["get"]["security"]
    assert guarded
    for path in ("/predict", "/predict/segments"):
        assert paths[path]["post"]["security"] == guarded, path
        assert "401" in paths[path]["post"]["responses"], path


def test_the_docs_pages_load_their_assets_from_this_server(client: TestClient) -> None:
    """Swagger UI and ReDoc work offline: no page refers to another host, and every script
    and stylesheet it names is served here."""
    for page in ("/docs", "/redoc"):
        html = client.get(page)
        assert html.status_code == 200
        assert "https://" not in html.text and "http://" not in html.text, page
        assets = re.findall(r'(?:src|href)="(/[^"]+\.(?:js|css))"', html.text)
        assert assets, page
        for asset in assets:
            served = client.get(asset)
            assert served.status_code == 200, asset
            assert len(served.content) > 10_000, asset
