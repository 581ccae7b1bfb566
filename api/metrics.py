"""Prometheus metrics of one app (a registry of its own, so several apps can live in one process)."""

from __future__ import annotations

from collections.abc import Callable

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

_LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)


class Metrics:
    """``posegraphd_*`` metrics: requests, factors, batches, batch latency, closure decisions, sessions."""

    def __init__(self, session_count: Callable[[], int]) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        self.requests = Counter(
            "posegraphd_http_requests", "HTTP requests by route template, method and status.",
            ["route", "method", "status"], registry=self.registry)
        self.request_seconds = Histogram(
            "posegraphd_http_request_duration_seconds", "HTTP request duration by route template, seconds.",
            ["route"], buckets=_LATENCY_BUCKETS, registry=self.registry)
        self.factors = Counter(
            "posegraphd_factors_applied", "Factors applied (duplicates of earlier ids excluded), by type.",
            ["type"], registry=self.registry)
        self.batches = Counter("posegraphd_batches", "Factor batches applied.", registry=self.registry)
        self.batch_seconds = Histogram(
            "posegraphd_batch_latency_seconds", "POST .../factors latency as the API sees it, seconds.",
            buckets=_LATENCY_BUCKETS, registry=self.registry)
        self.decisions = Counter(
            "posegraphd_loop_closure_decisions", "Loop-closure decisions returned by POSTs, by status.",
            ["status"], registry=self.registry)
        self.sessions = Gauge("posegraphd_sessions", "Sessions the service holds.", registry=self.registry)
        self.sessions.set_function(session_count)

    def observe_batch(self, result: dict, seconds: float) -> None:
        self.batches.inc()
        self.batch_seconds.observe(seconds)
        for factor in result.get("factors", ()):
            if factor.get("duplicate"):
                continue
            self.factors.labels(factor.get("type", "unknown")).inc()
            if factor.get("type") == "loop_closure":
                self.decisions.labels(factor.get("status", "unknown")).inc()
