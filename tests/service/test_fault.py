"""Durability under ``kill -9``: every acknowledged factor survives and the map matches an uninterrupted run."""

from __future__ import annotations

import threading
import time

import httpx
import numpy as np
import pytest

from backend import catalogue
from backend.replay import graph_stream
from backend.worker import HostConfig, SessionHost
from posegraphd.launcher import running_server

CHECKPOINT_EVERY = 300  # small, so the kill lands after a checkpoint and the log tail is replayed onto it
KILL_AFTER_S = 2.0
SESSION = "fault"


@pytest.fixture(scope="module")
def stream():
    entry = catalogue.entry("intel")
    if not entry.available():
        pytest.skip(f"the intel pose graph is not on this machine ({entry.path}); set POSEGRAPHD_DATASETS")
    return [b.factors for b in graph_stream(catalogue.load_graph("intel"))]


def _post_until_killed(url: str, batches: list, acknowledged: list, stop: threading.Event) -> None:
    with httpx.Client(base_url=url, timeout=10.0) as client:
        for n, factors in enumerate(batches):
            if stop.is_set():
                return
            try:
                reply = client.post(f"/v1/sessions/{SESSION}/factors", json={"factors": factors})
            except httpx.HTTPError:
                return  # the server died under this request: it is not acknowledged
            if reply.status_code != 200:
                return
            acknowledged.append(n)


def _trajectory(client: httpx.Client) -> dict[str, np.ndarray]:
    reply = client.get(f"/v1/sessions/{SESSION}/trajectory", params={"robot": "r", "format": "json"})
    reply.raise_for_status()
    columns = reply.json()["robots"]["r"]
    return {f"r/{i}": np.array(t) for i, t in zip(columns["indices"], columns["t"], strict=True)}


def test_kill_9_mid_stream_loses_no_acknowledged_factor(tmp_path, stream):
    flags = ("--idle-refine-s", "0", "--checkpoint-every", str(CHECKPOINT_EVERY))
    acknowledged: list[int] = []
    with running_server(tmp_path / "data", *flags) as server:
        httpx.post(f"{server.url}/v1/sessions", json={"name": SESSION}, timeout=10).raise_for_status()
        stop = threading.Event()
        writer = threading.Thread(target=_post_until_killed, args=(server.url, stream, acknowledged, stop))
        writer.start()
        deadline = time.monotonic() + 60
        while len(acknowledged) < CHECKPOINT_EVERY + 50 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(KILL_AFTER_S * np.random.default_rng(7).random())
        server.kill()
        stop.set()
        writer.join(timeout=30)
    assert len(acknowledged) > CHECKPOINT_EVERY, "the stream never got past the first checkpoint"
    assert len(acknowledged) < len(stream), "the server was killed after the stream ended; nothing was tested"
    killed_at = len(acknowledged)

    with running_server(tmp_path / "data", *flags) as server, httpx.Client(base_url=server.url, timeout=30) as client:
        # Every acknowledged batch is there: re-sending it is a no-op answered from the log.
        for n in acknowledged[:: max(1, killed_at // 40)] + acknowledged[-3:]:
            reply = client.post(f"/v1/sessions/{SESSION}/factors", json={"factors": stream[n]})
            assert reply.status_code == 200, reply.text
            assert all(f["duplicate"] for f in reply.json()["factors"]), f"batch {n} was acknowledged but lost"
        info = client.get(f"/v1/sessions/{SESSION}").json()
        assert info["poses"] >= killed_at
        # Finish the stream (the batch in flight at the kill may or may not have landed: ids make it safe).
        for factors in stream[killed_at:]:
            client.post(f"/v1/sessions/{SESSION}/factors", json={"factors": factors}).raise_for_status()
        recovered = _trajectory(client)
        recovered_info = client.get(f"/v1/sessions/{SESSION}").json()

    uninterrupted = SessionHost("reference", tmp_path / "reference", None,
                                HostConfig(idle_refine_s=0, checkpoint_every=CHECKPOINT_EVERY))
    for factors in stream:
        uninterrupted.apply(factors)
    reference = {f"r/{i}": rows[9:12] for i, rows in zip(*uninterrupted.trajectory("r")["robots"]["r"][:2],
                                                            strict=True)}
    assert recovered.keys() == reference.keys()
    worst = max(float(np.linalg.norm(recovered[k] - reference[k])) for k in reference)
    assert worst < 1e-3, f"a pose is {worst * 1e3:.3f} mm from the uninterrupted run"
    reference_error = uninterrupted.session.error()
    assert recovered_info["error"] == pytest.approx(reference_error, rel=1e-6)
