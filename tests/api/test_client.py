"""frontends.client against a real uvicorn server on 127.0.0.1: every call, retries, batching."""

from __future__ import annotations

import threading
import time

import pytest
import urllib3
from urllib3.exceptions import NewConnectionError, ReadTimeoutError

from frontends.client import ClientError, FactorBatcher, PosegraphClient
from tests.api.helpers import between, square_loop


class Flaky(urllib3.HTTPConnectionPool):
    """Forwards to the server, but fails the chosen attempts: ``"lost"`` (the request reaches the server,
    the reply is lost: a read timeout), ``"refused"`` (it never reaches it) or an HTTP status."""

    def __init__(self, url: str, failures: list[str | int]) -> None:
        parsed = urllib3.util.parse_url(url)
        super().__init__(parsed.host, parsed.port, retries=False)
        self.failures = list(failures)
        self.attempts = 0

    def urlopen(self, method, url, *args, **kwargs):
        self.attempts += 1
        failure = self.failures.pop(0) if self.failures else None
        if failure == "refused":
            raise NewConnectionError(None, "connection refused")
        if isinstance(failure, int):
            return urllib3.HTTPResponse(body=b"", status=failure, headers={"retry-after": "0"})
        response = super().urlopen(method, url, *args, **kwargs)
        if failure == "lost":
            raise ReadTimeoutError(self, url, "timed out")
        return response


@pytest.fixture
def api(live_server):
    with PosegraphClient(live_server.url, timeout=10.0) as client:
        yield client


def test_sessions(api):
    assert api.health()["status"] == "ok"
    created = api.create_session("c-sessions", config={"factorization": "QR"})
    assert created["config"]["factorization"] == "QR"
    with pytest.raises(ClientError) as error:
        api.create_session("c-sessions")
    assert error.value.status == 409 and error.value.code == "conflict" and error.value.field == "name"
    assert api.create_session("c-sessions", exist_ok=True)["name"] == "c-sessions"
    assert "c-sessions" in api.list_sessions()
    assert api.session("c-sessions")["poses"] == 0
    api.delete_session("c-sessions")
    with pytest.raises(ClientError) as error:
        api.session("c-sessions")
    assert error.value.status == 404


def test_factors_and_estimates(api):
    api.create_session("c-estimates")
    result = api.post_factors("c-estimates", square_loop("r", 5))
    assert result["latest"]["r"]["key"] == "r/4"
    unnamed = api.post_factors("c-estimates", [between("r/4", "r/5")])
    (factor,) = unnamed["factors"]
    assert factor["id"] and factor["id"].endswith("-0")
    traj = api.trajectory("c-estimates")
    assert traj["robots"]["r"]["indices"] == list(range(6))
    tum = api.trajectory("c-estimates", robot="r", format="tum")
    assert isinstance(tum, str) and len(tum.splitlines()) == 6
    assert len(api.trajectory("c-estimates", format="g2o").splitlines()) > 6
    pose = api.pose("c-estimates", "r/2")
    assert len(pose["covariance"]) == 6 and len(pose["covariance_ros"]) == 6
    log = api.loop_closures("c-estimates")
    assert log["next"] == 1 and log["decisions"][0]["id"] == "r-lc"
    assert api.loop_closures("c-estimates", since=1)["decisions"] == []
    assert api.retract("c-estimates", "r-lc")["factor"]["status"] == "retracted"
    assert "installed" in api.refine("c-estimates")
    with pytest.raises(ClientError) as error:
        api.post_factors("c-estimates", [between("r/0", "r/1", id="r-o1", dx=3.0)])
    assert error.value.status == 409 and error.value.field == "factors[0].id"
    with pytest.raises(ClientError):
        api.pose("c-estimates", "no-index")


def test_retry_after_a_lost_reply_applies_once(live_server):
    flaky = Flaky(live_server.url, ["lost"])
    with PosegraphClient(live_server.url, timeout=10.0, backoff_s=0.01, pool=flaky) as client:
        assert client.create_session("c-lost")["name"] == "c-lost"  # the retry's 409 is its own doing
        assert flaky.attempts == 3  # lost create, its retry (409), GET the session
        flaky.attempts, flaky.failures = 0, ["lost", "lost"]
        factors = [{k: v for k, v in f.items() if k != "id"} for f in square_loop("r", 4)]
        result = client.post_factors("c-lost", factors)
        assert flaky.attempts == 3  # 2 lost + the one that got through
        assert all(f["duplicate"] for f in result["factors"])  # the first attempt applied them
        assert len({f["id"] for f in result["factors"]}) == len(factors)
        assert client.session("c-lost")["factors"] == len(factors)
        assert "id" not in factors[0]  # the caller's dicts are left alone


def test_retries_on_503_and_refused_but_not_on_4xx(live_server):
    flaky = Flaky(live_server.url, [503, "refused", 502])
    with PosegraphClient(live_server.url, backoff_s=0.01, pool=flaky) as client:
        assert client.health()["status"] == "ok" and flaky.attempts == 4
        flaky.attempts = 0
        with pytest.raises(ClientError) as error:
            client.post_factors("default", [{"type": "prior", "key": "bad key"}])
        assert flaky.attempts == 1 and error.value.status == 422 and error.value.field == "factors[0].key"
        flaky.attempts, flaky.failures = 0, [503] * 10
        with pytest.raises(ClientError) as error:
            client.health()
        assert error.value.status == 503 and flaky.attempts == 4  # retries=3


def test_unreachable_server():
    started = time.monotonic()
    with PosegraphClient("http://127.0.0.1:9", timeout=1.0, retries=2, backoff_s=0.01) as client:
        with pytest.raises(ClientError) as error:
            client.health()
    assert error.value.status == 0 and error.value.code == "unreachable"
    assert time.monotonic() - started < 10


def test_batcher(api):
    api.create_session("c-batch")
    factors = square_loop("r", 12)
    with FactorBatcher(api, "c-batch", max_factors=5) as batcher:
        for factor in factors:
            batcher.add({k: v for k, v in factor.items() if k != "id"})
    assert [len(r["factors"]) for r in batcher.results] == [5, 5, 3]
    assert batcher.sent == 13 and batcher.pending == []
    assert batcher.latest["r"]["key"] == "r/11"
    assert api.session("c-batch")["factors"] == 13


def test_events(api, live_server):
    api.create_session("c-events")
    received = []

    def listen() -> None:
        received.extend(api.events("c-events", max_events=2))

    listener = threading.Thread(target=listen, daemon=True)
    listener.start()
    handle = live_server.app.state.manager.handle("c-events")
    deadline = time.monotonic() + 10
    while not handle.subscribers and time.monotonic() < deadline:
        time.sleep(0.01)
    api.post_factors("c-events", square_loop("r", 3))
    api.post_factors("c-events", [between("r/2", "r/3")])
    listener.join(timeout=15)
    assert not listener.is_alive()
    assert [e["latest"]["r"]["key"] for e in received] == ["r/2", "r/3"]
