"""Property-based fuzzing of the API against its own OpenAPI document (schemathesis, bounded and seeded).

Every operation but the event stream gets ``max_examples`` generated requests (plus the documented
examples), all aimed at the ``default`` session so that they reach the backend. No reply may be a 5xx;
afterwards the session must still answer, hold a consistent estimate and restart to the same one.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, example, given, settings
from hypothesis import strategies as st
from schemathesis.generation import GenerationMode
from schemathesis.generation.hypothesis.examples import generate_one

from api.main import create_app
from tests.api.helpers import LiveServer, make_settings, open_client, square_loop

MAX_EXAMPLES = 25
MAX_EXAMPLES_BY_PATH = {"/v1/sessions/{session}/factors": 150}  # the endpoint that changes the map
SPEC = create_app(make_settings(None)).openapi()  # no lifespan needed for the document
STREAMING = {("GET", "/v1/sessions/{session}/events")}  # an endless stream; covered by test_events.py
OPERATIONS = sorted((method.upper(), path) for path, item in SPEC["paths"].items() for method in item
                    if (method.upper(), path) not in STREAMING)


@pytest.fixture(scope="module")
def fuzz_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    data_dir = tmp_path_factory.mktemp("fuzz")
    server = LiveServer(make_settings(data_dir, max_batch_factors=200)).start()
    server.data_dir = data_dir
    response = httpx.post(f"{server.url}/v1/sessions/default/factors",
                          json={"factors": square_loop("robot1", 4)}, timeout=10)
    assert response.status_code == 200, response.text  # the fuzzed session starts with a small map
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture(scope="module")
def fuzz_schema():
    return schemathesis.openapi.from_dict(SPEC)


@pytest.mark.parametrize(("method", "path"), OPERATIONS, ids=[f"{m} {p}" for m, p in OPERATIONS])
def test_no_server_errors(fuzz_server: LiveServer, fuzz_schema, method: str, path: str):
    operation = fuzz_schema[path][method]
    strategy = st.one_of(operation.as_strategy(generation_mode=GenerationMode.POSITIVE),
                         operation.as_strategy(generation_mode=GenerationMode.NEGATIVE))

    @settings(max_examples=MAX_EXAMPLES_BY_PATH.get(path, MAX_EXAMPLES), deadline=None, derandomize=True, database=None,
              phases=[Phase.explicit, Phase.generate], suppress_health_check=list(HealthCheck))
    @given(case=strategy)
    def check(case) -> None:
        if case.path_parameters and "session" in case.path_parameters:
            case.path_parameters["session"] = "default"  # reach the backend, not a 404
        response = case.call(base_url=fuzz_server.url, timeout=15)
        assert response.status_code < 500, (
            f"{case.method} {case.formatted_path} -> {response.status_code}: {response.text[:500]}\n"
            f"{case.as_curl_command()}")

    for documented in operation.get_strategies_from_examples():  # the OpenAPI examples, every one of them
        check = example(case=generate_one(documented))(check)
    check()


def test_session_intact_after_fuzzing(fuzz_server: LiveServer):
    with httpx.Client(base_url=fuzz_server.url, timeout=15) as http:
        info = http.get("/v1/sessions/default").json()
        traj = http.get("/v1/sessions/default/trajectory")
        assert traj.status_code == 200
        body = traj.json()
        poses = sum(len(r["indices"]) for r in body["robots"].values())
        assert poses == info["poses"] and info["factors"] >= poses  # every pose has a factor of its own
        for robot in body["robots"].values():
            for row in robot["t"] + robot["q_wxyz"]:
                assert all(math.isfinite(v) for v in row)
        names = [s["name"] for s in http.get("/v1/sessions").json()["sessions"]]
        for name in names:
            assert http.get(f"/v1/sessions/{name}/trajectory").status_code == 200
        before = {name: http.get(f"/v1/sessions/{name}/trajectory").json() for name in names}
        factors = {name: http.get(f"/v1/sessions/{name}").json()["factors"] for name in names}
    fuzz_server.stop()
    with open_client(make_settings(fuzz_server.data_dir)) as client:  # a restart replays the same maps
        for name in names:
            assert client.get(f"/v1/sessions/{name}").json()["factors"] == factors[name]
            after = client.get(f"/v1/sessions/{name}/trajectory").json()
            assert after["robots"].keys() == before[name]["robots"].keys()
            for robot, data in after["robots"].items():
                old = before[name]["robots"][robot]
                assert data["indices"] == old["indices"]
                for a, b in zip(data["t"], old["t"], strict=True):
                    assert all(math.isclose(x, y, abs_tol=1e-6) for x, y in zip(a, b, strict=True))
