"""Idle refinement: a quiet session is solved in batch, and readers see the result without another write."""

from __future__ import annotations

import time

import pytest

from backend import catalogue
from backend.replay import graph_stream
from tests.api.helpers import make_settings, open_client


@pytest.fixture(scope="module")
def intel_batches():
    if not catalogue.entry("intel").available():
        pytest.skip("the intel pose graph is not on this machine; set POSEGRAPHD_DATASETS")
    return [b.factors for b in graph_stream(catalogue.load_graph("intel"))][:400]


def test_idle_refinement_is_published_to_readers_and_events(tmp_path, intel_batches):
    with open_client(make_settings(tmp_path, idle_refine_s=0.2)) as client:
        for factors in intel_batches:
            assert client.post("/v1/sessions/default/factors", json={"factors": factors}).status_code == 200
        written = client.get("/v1/sessions/default").json()
        deadline = time.monotonic() + 30
        info = written
        while info["version"] == written["version"] and time.monotonic() < deadline:
            time.sleep(0.1)
            info = client.get("/v1/sessions/default").json()
        assert info["version"] > written["version"], "the idle session was never refined"
        assert info["error"] < written["error"], "refinement did not lower the graph error"
        trajectory = client.get("/v1/sessions/default/trajectory", params={"format": "json"}).json()
        assert trajectory["version"] == info["version"], "readers still get the estimate from before refinement"
