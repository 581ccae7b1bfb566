"""The HTTP half of ``benchmarks/ingest.py --http``: the same stream through a live ``posegraphd serve``.

One request per pose through the typed client against a server subprocess on 127.0.0.1 (durable SQLite log,
idle refinement off so the stream is what is timed), then the full-trajectory GET (JSON) and a restart: the
server is stopped and started again on the same data dir, and ``restart_s`` is the time until it answers the
trajectory of the rebuilt session.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

from backend import catalogue
from backend.replay import graph_stream
from frontends.client import PosegraphClient
from posegraphd.launcher import running_server

GET_REPEATS = 7


def run_http(name: str, row: dict) -> dict:
    graph = catalogue.load_graph(name)
    batches = [b.factors for b in graph_stream(graph)]
    with tempfile.TemporaryDirectory(prefix="posegraphd-bench-") as tmp:
        data_dir = Path(tmp) / "data"
        flags = ("--idle-refine-s", "0")
        with running_server(data_dir, *flags) as server, PosegraphClient(server.url, timeout=120) as client:
            client.create_session(name)
            request_ms = []
            start = time.perf_counter()
            for factors in batches:
                t0 = time.perf_counter()
                client.post_factors(name, factors)
                request_ms.append((time.perf_counter() - t0) * 1e3)
            http_stream_s = time.perf_counter() - start
            get_ms = []
            with httpx.Client(base_url=server.url, timeout=60) as reader:  # one kept-alive connection, as clients do
                for _ in range(GET_REPEATS):
                    t0 = time.perf_counter()
                    response = reader.get(f"/v1/sessions/{name}/trajectory", params={"format": "json"})
                    response.raise_for_status()
                    get_ms.append((time.perf_counter() - t0) * 1e3)
            server.stop()
        start = time.perf_counter()
        with running_server(data_dir, *flags) as server:
            httpx.get(f"{server.url}/v1/sessions/{name}/trajectory", timeout=600).raise_for_status()
            restart_s = time.perf_counter() - start
    return {
        "http_stream_s": round(http_stream_s, 3),
        "http_ratio": round(http_stream_s / row["session_stream_s"], 4),
        "http_ratio_vs_session_with_parse": round(http_stream_s / (row["session_stream_s"] + row["parse_s"]), 4),
        "http_p50_ms": round(float(np.percentile(request_ms, 50)), 3),
        "http_p99_ms": round(float(np.percentile(request_ms, 99)), 3),
        "get_trajectory_ms": round(statistics.median(get_ms[1:]), 2),  # the published estimate, cached
        "get_trajectory_min_ms": round(min(get_ms[1:]), 2),
        "get_trajectory_first_ms": round(get_ms[0], 2),  # includes the host building its arrays
        "restart_s": round(restart_s, 3),
        "restart_vs_session_stream": round(restart_s / row["session_stream_s"], 4),
    }
