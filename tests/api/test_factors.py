"""POST /factors: results, atomicity, idempotency and every kind of bad input."""

from __future__ import annotations

import math

from tests.api.helpers import between, loop_closure, make_settings, open_client, prior, square_loop

FACTORS = "/v1/sessions/default/factors"


def post(client, factors):
    return client.post(FACTORS, json={"factors": factors})


def info(client, session="default"):
    return client.get(f"/v1/sessions/{session}").json()


def test_batch_returns_latest_poses_and_decisions(client):
    response = post(client, square_loop("r", 5))
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["batch"] == 1 and body["version"] >= 1
    assert body["latest"]["r"]["key"] == "r/4" and body["latest"]["r"]["stamp"] == 2.0
    assert math.isclose(body["latest"]["r"]["t"][0], 4.0, abs_tol=1e-6)
    assert body["created"] == [f"r/{i}" for i in range(5)]
    assert [f["type"] for f in body["factors"]] == ["prior"] + ["between"] * 4 + ["loop_closure"]
    assert all(f["status"] == "applied" for f in body["factors"][:5])
    closure = body["factors"][-1]
    assert closure["id"] == "r-lc" and closure["status"] in ("accepted", "rejected", "pending")
    assert closure["decision"] == closure["status"] and "decision" not in body["factors"][0]
    assert closure["reason"]
    assert info(client)["factors"] == 6


def test_idempotent_repost(client):
    first = post(client, square_loop()).json()
    again = post(client, square_loop())
    assert again.status_code == 200
    assert all(f["duplicate"] for f in again.json()["factors"])
    assert [f["index"] for f in again.json()["factors"]] == [f["index"] for f in first["factors"]]
    assert [f["status"] for f in again.json()["factors"]] == [f["status"] for f in first["factors"]]
    assert info(client)["factors"] == 6


def test_conflicting_id_is_409_and_changes_nothing(client):
    post(client, square_loop())
    before = info(client)
    response = post(client, [between("r/4", "r/5", id="fresh"), between("r/0", "r/1", dx=2.0, id="r-o1")])
    assert response.status_code == 409, response.text
    error = response.json()["error"]
    assert error["code"] == "conflict" and error["field"] == "factors[1].id"
    after = info(client)
    assert (after["factors"], after["poses"], after["version"]) == (before["factors"], before["poses"],
                                                                    before["version"])


def test_bad_quaternion_names_the_field(client):
    bad = prior(pose={"t": [0, 0, 0], "q_wxyz": [1.0, 0.1, 0.0, 0.0]})
    response = post(client, [bad])
    assert response.status_code == 422
    error = response.json()["error"]
    assert error["field"].endswith("q_wxyz") and error["field"] == "factors[0].pose.q_wxyz"
    assert "unit quaternion" in error["message"]


def test_non_spd_covariance(client):
    cov = [[1.0 if i == j else 0.0 for j in range(6)] for i in range(6)]
    cov[5][5] = -1.0
    factor = {k: v for k, v in prior().items() if k != "sigmas"} | {"covariance": cov}
    response = post(client, [factor])
    assert response.status_code == 422
    error = response.json()["error"]
    assert error["field"] == "factors[0].covariance" and "positive definite" in error["message"]
    asym = [row[:] for row in cov]
    asym[5][5], asym[0][1] = 1.0, 0.5
    response = post(client, [{k: v for k, v in factor.items()} | {"covariance": asym}])
    assert response.status_code == 422 and "symmetric" in response.json()["error"]["message"]


def test_unknown_key(client):
    post(client, square_loop())
    response = post(client, [loop_closure("r/1", "r/99", 1.0)])
    assert response.status_code == 422
    error = response.json()["error"]
    assert error["code"] in ("unknown_key", "not_anchored") and error["field"].startswith("factors[0]")


def test_batch_is_atomic(client):
    post(client, square_loop())
    before = info(client)
    response = post(client, [between("r/4", "r/5", id="ok"), loop_closure("r/1", "r/42", 1.0)])
    assert response.status_code == 422
    assert info(client)["factors"] == before["factors"]
    assert client.get("/v1/sessions/default/poses/r/5").status_code == 404


def test_schema_errors(client):
    assert post(client, []).json()["error"]["field"] == "factors"
    tag = post(client, [{"type": "teleport"}]).json()["error"]
    assert tag["field"] == "factors[0].type"
    nan = client.post(FACTORS, content=b'{"factors": [{"type": "prior", "key": "r/0", "pose": {"t": [NaN, 0, 0],'
                      b' "q_wxyz": [1, 0, 0, 0]}, "sigmas": [1, 1, 1, 1, 1, 1]}]}',
                      headers={"content-type": "application/json"})
    assert nan.status_code == 422
    bad_key = post(client, [prior(key="no-slash")]).json()["error"]
    assert bad_key["field"] == "factors[0].key"
    garbage = client.post(FACTORS, content=b"{not json", headers={"content-type": "application/json"})
    assert garbage.status_code == 422 and garbage.json()["error"]["code"] == "invalid_json"
    assert client.post("/v1/sessions/nosuch/factors", json={"factors": [prior()]}).status_code == 404


def test_too_many_factors(tmp_path):
    with open_client(make_settings(None, max_batch_factors=3)) as client:
        response = post(client, square_loop("r", 5))
        assert response.status_code == 422
        assert response.json()["error"]["field"] == "factors" and "max_batch_factors" in response.text
        assert info(client)["factors"] == 0


def test_too_large_body(tmp_path):
    with open_client(make_settings(None, max_request_bytes=4096)) as client:
        big = square_loop("r", 40)
        response = post(client, big)
        assert response.status_code == 413
        assert response.json()["error"]["code"] == "request_too_large"

        def chunks():  # no Content-Length: counted while streaming
            for _ in range(10):
                yield b" " * 1000

        streamed = client.post(FACTORS, content=chunks(), headers={"content-type": "application/json"})
        assert streamed.status_code == 413
        assert post(client, square_loop("r", 3)).status_code == 200


def test_retract(client):
    post(client, square_loop())
    response = client.delete("/v1/sessions/default/factors/r-lc")
    assert response.status_code == 200, response.text
    assert response.json()["factor"]["status"] == "retracted"
    again = client.delete("/v1/sessions/default/factors/r-lc")
    assert again.status_code == 200 and again.json()["factor"]["duplicate"] is True
    assert info(client)["factors"] == 5
    assert client.delete("/v1/sessions/default/factors/nope").status_code == 404
    orphaning = client.delete("/v1/sessions/default/factors/r-p0")
    assert orphaning.status_code == 409
