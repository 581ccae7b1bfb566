"""A durable service comes back with the same estimate after a restart."""

from __future__ import annotations

from tests.api.helpers import between, loop_closure, make_settings, open_client, square_loop


def without_wall_time(log: dict) -> list[dict]:
    """The decisions but their wall time (a replay decides again, later)."""
    return [{k: v for k, v in d.items() if k != "wall_time"} for d in log["decisions"]]


def test_restart_gives_the_same_trajectory(tmp_path):
    settings = make_settings(tmp_path)
    with open_client(settings) as client:
        client.post("/v1/sessions", json={"name": "site"})
        assert client.post("/v1/sessions/default/factors", json={"factors": square_loop("r", 6)}).status_code == 200
        assert client.post("/v1/sessions/site/factors", json={"factors": square_loop("q", 4)}).status_code == 200
        client.post("/v1/sessions/default/factors",
                    json={"factors": [between("r/5", "r/6", id="o6"), loop_closure("r/6", "r/1", -5.0, id="lc2")]})
        client.delete("/v1/sessions/default/factors/lc2")
        before = {s: client.get(f"/v1/sessions/{s}/trajectory").json() for s in ("default", "site")}
        decisions = without_wall_time(client.get("/v1/sessions/default/loop-closures").json())
        factors = client.get("/v1/sessions/default").json()["factors"]
    with open_client(settings) as client:
        assert [s["name"] for s in client.get("/v1/sessions").json()["sessions"]] == ["default", "site"]
        after = {s: client.get(f"/v1/sessions/{s}/trajectory").json() for s in ("default", "site")}
        assert after == before
        assert without_wall_time(client.get("/v1/sessions/default/loop-closures").json()) == decisions
        assert client.get("/v1/sessions/default").json()["factors"] == factors
        again = client.post("/v1/sessions/default/factors", json={"factors": square_loop("r", 6)}).json()
        assert all(f["duplicate"] for f in again["factors"])


def test_in_memory_keeps_nothing(tmp_path):
    with open_client(make_settings(None, data_dir=tmp_path)) as client:
        client.post("/v1/sessions/default/factors", json={"factors": square_loop()})
        assert client.get("/v1/sessions/default").json()["durable"] is False
    assert not any(tmp_path.iterdir())


def test_restart_keeps_the_consistency_verifier_and_its_decisions(tmp_path):
    settings = make_settings(tmp_path)
    config = {"verifier": {"name": "consistency"}}
    wrong = loop_closure("r/5", "r/1", 9.0, id="wrong")  # odometry says r/1 is 4 m behind r/5
    with open_client(settings) as client:
        assert client.post("/v1/sessions", json={"name": "gated", "config": config}).status_code == 201
        reply = client.post("/v1/sessions/gated/factors", json={"factors": square_loop("r", 6) + [wrong]})
        assert reply.status_code == 200, reply.text
        before = client.get("/v1/sessions/gated/trajectory").json()
        decisions = without_wall_time(client.get("/v1/sessions/gated/loop-closures").json())
    assert {d["id"]: d["status"] for d in decisions}["wrong"] == "rejected"
    with open_client(settings) as client:
        info = client.get("/v1/sessions/gated").json()
        assert info["verifier"] == "consistency" and info["config"]["verifier"]["name"] == "consistency"
        assert client.get("/v1/sessions/gated/trajectory").json() == before
        assert without_wall_time(client.get("/v1/sessions/gated/loop-closures").json()) == decisions
