"""Sessions: create, list, get, delete, refine."""

from __future__ import annotations

from tests.api.helpers import loop_closure, make_settings, open_client, square_loop


def test_default_session_exists(client):
    assert client.get("/v1/sessions").json() == {"sessions": [{"name": "default"}]}
    info = client.get("/v1/sessions/default").json()
    assert info["name"] == "default" and info["poses"] == 0 and info["durable"] is True


def test_create_list_get_delete(client):
    created = client.post("/v1/sessions", json={"name": "warehouse", "config": {"factorization": "QR"}})
    assert created.status_code == 201, created.text
    assert created.json()["name"] == "warehouse" and created.json()["config"]["factorization"] == "QR"
    assert [s["name"] for s in client.get("/v1/sessions").json()["sessions"]] == ["default", "warehouse"]
    assert client.get("/v1/sessions/warehouse").json()["factorization"] == "QR"
    again = client.post("/v1/sessions", json={"name": "warehouse"})
    assert again.status_code == 409 and again.json()["error"]["field"] == "name"
    assert client.delete("/v1/sessions/warehouse").status_code == 204
    missing = client.get("/v1/sessions/warehouse")
    assert missing.status_code == 404 and missing.json()["error"]["code"] == "not_found"
    assert client.delete("/v1/sessions/warehouse").status_code == 404


def test_default_cannot_be_deleted(client):
    response = client.delete("/v1/sessions/default")
    assert response.status_code == 409 and response.json()["error"]["code"] == "conflict"


def test_bad_session_names(client):
    for body in ({"name": "-dash"}, {"name": "a b"}, {"name": "x" * 65}, {}, {"name": "ok", "extra": 1}):
        response = client.post("/v1/sessions", json=body)
        assert response.status_code == 422, body
        assert response.json()["error"]["field"] in ("name", "extra"), response.json()
    assert client.get("/v1/sessions/bad name").status_code == 422


def test_session_limit(tmp_path):
    with open_client(make_settings(None, max_sessions=2)) as client:
        assert client.post("/v1/sessions", json={"name": "one"}).status_code == 201
        refused = client.post("/v1/sessions", json={"name": "two"})
        assert refused.status_code == 409 and "max_sessions" in refused.json()["error"]["message"]


def test_refine(client):
    assert client.post("/v1/sessions/default/factors", json={"factors": square_loop()}).status_code == 200
    result = client.post("/v1/sessions/default/refine")
    assert result.status_code == 200, result.text
    assert set(result.json()) >= {"installed", "initial_error", "final_error", "iterations"}


def test_a_session_can_choose_the_consistency_verifier(client):
    body = {"name": "gated", "config": {"verifier": {"name": "consistency", "gate_probability": 0.999}}}
    created = client.post("/v1/sessions", json=body)
    assert created.status_code == 201, created.text
    assert created.json()["config"]["verifier"]["name"] == "consistency"
    assert client.get("/v1/sessions/gated").json()["verifier"] == "consistency"
    wrong = loop_closure("r/4", "r/1", 7.0, id="wrong")  # odometry says r/1 is 3 m behind r/4
    reply = client.post("/v1/sessions/gated/factors", json={"factors": square_loop("r", 5) + [wrong]})
    assert reply.status_code == 200, reply.text
    decisions = {d["id"]: d for d in client.get("/v1/sessions/gated/loop-closures").json()["decisions"]}
    assert decisions["wrong"]["status"] == "rejected" and "d²" in decisions["wrong"]["reason"]
    assert decisions["r-lc"]["status"] != "rejected"
    default = {d["id"]: d["status"] for d in client.get("/v1/sessions/default/loop-closures").json()["decisions"]}
    assert default == {}


def test_an_unknown_verifier_is_refused(client):
    response = client.post("/v1/sessions", json={"name": "x", "config": {"verifier": {"name": "magic"}}})
    assert response.status_code == 422
    assert response.json()["error"]["field"].startswith("config.verifier"), response.json()
    typo = client.post("/v1/sessions", json={"name": "x", "config": {"verifier": {"name": "consistency",
                                                                                   "gate": 0.9}}})
    assert typo.status_code == 422 and "gate" in typo.json()["error"]["field"], typo.json()
