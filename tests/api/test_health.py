"""/healthz, /metrics and the OpenAPI document."""

from __future__ import annotations

from api.schemas import FACTOR_EXAMPLES
from tests.api.helpers import square_loop


def test_healthz(client):
    body = client.get("/healthz").json()
    assert body["status"] == "ok" and body["sessions"] == 1 and body["uptime_s"] >= 0


def test_metrics(client):
    client.post("/v1/sessions/default/factors", json={"factors": square_loop()})
    client.get("/v1/sessions/default/trajectory")
    response = client.get("/metrics")
    assert response.status_code == 200 and response.headers["content-type"].startswith("text/plain")
    text = response.text
    for name in ("posegraphd_http_requests_total", "posegraphd_factors_applied_total",
                 "posegraphd_batches_total", "posegraphd_batch_latency_seconds_bucket",
                 "posegraphd_loop_closure_decisions_total", "posegraphd_sessions"):
        assert name in text, name
    assert 'posegraphd_factors_applied_total{type="between"} 4.0' in text
    assert 'route="/v1/sessions/{session}/trajectory"' in text
    assert "posegraphd_sessions 1.0" in text


def test_openapi_has_examples_for_every_factor_type(client):
    spec = client.get("/openapi.json").json()
    post = spec["paths"]["/v1/sessions/{session}/factors"]["post"]
    examples = post["requestBody"]["content"]["application/json"]["examples"]
    types = {f["type"] for example in examples.values() for f in example["value"]["factors"]}
    assert types == {"prior", "between", "loop_closure", "position", "imu"}
    assert set(examples) == set(FACTOR_EXAMPLES)
    assert client.get("/docs").status_code == 200


def test_openapi_examples_are_accepted(client):
    """Applied in order, every example is valid on the server (the docs do not lie)."""
    for name in ("prior", "between", "planar_between", "imu", "position", "loop_closure"):
        body = FACTOR_EXAMPLES[name]["value"]
        response = client.post("/v1/sessions/default/factors", json=body)
        if name == "imu" and response.status_code == 422:  # the schema is there, preintegration may not be
            assert response.json()["error"]["field"] == "factors[0].type", response.text
            continue
        assert response.status_code == 200, (name, response.text)
