"""The session host's durable path: the log holds exactly the acknowledged batches, whatever the session said."""

from __future__ import annotations

import time
from collections.abc import Sequence

import pytest

from backend.errors import PosegraphError
from backend.session import SessionConfig
from backend.storage import FactorLog, session_log_path
from backend.verification import Candidate, Decision, SessionView, Status, Verifier
from backend.worker import HostConfig, SessionHost

IDENTITY = {"t": [0.0, 0.0, 0.0], "q_wxyz": [1.0, 0.0, 0.0, 0.0]}
STEP = {"t": [1.0, 0.0, 0.0], "q_wxyz": [1.0, 0.0, 0.0, 0.0]}


def prior(key: str, fid: str) -> dict:
    return {"type": "prior", "key": key, "pose": IDENTITY, "sigmas": [0.01] * 6, "id": fid}


def between(a: str, b: str, fid: str) -> dict:
    return {"type": "between", "from": a, "to": b, "measured": STEP, "sigmas": [0.1] * 6, "id": fid}


def logged_batches(tmp_path) -> list[list[dict]]:
    log = FactorLog(session_log_path(tmp_path, "s"))
    try:
        return [entry.payload for entry in log.replay_plan()[1] if entry.kind == "batch"]
    finally:
        log.close()


@pytest.fixture
def host(tmp_path):
    h = SessionHost("s", tmp_path, SessionConfig(), HostConfig(idle_refine_s=0, checkpoint_every=1000))
    yield h
    h.close()


def test_acknowledged_batches_are_logged_in_order(host, tmp_path) -> None:
    host.apply([prior("r/0", "p")])
    host.apply([between("r/0", "r/1", "b1")])
    host.apply([between("r/1", "r/2", "b2")])
    assert [[f["id"] for f in batch] for batch in logged_batches(tmp_path)] == [["p"], ["b1"], ["b2"]]


def test_a_refused_batch_leaves_no_entry(host, tmp_path) -> None:
    host.apply([prior("r/0", "p")])
    with pytest.raises(PosegraphError):  # both ends unknown: nothing to initialise from
        host.apply([between("r/5", "r/6", "orphan")])
    with pytest.raises(PosegraphError):  # same id, other content
        host.apply([between("r/0", "r/1", "p")])
    host.apply([between("r/0", "r/1", "b1")])
    assert [[f["id"] for f in batch] for batch in logged_batches(tmp_path)] == [["p"], ["b1"]]


def test_a_retried_batch_is_logged_once(host, tmp_path) -> None:
    host.apply([prior("r/0", "p")])
    first = host.apply([between("r/0", "r/1", "b1")])
    again = host.apply([between("r/0", "r/1", "b1")])
    assert [f["duplicate"] for f in again["factors"]] == [True]
    assert again["latest"] == first["latest"]  # the client retrying a lost reply gets the same answer
    assert len(logged_batches(tmp_path)) == 2


def test_restart_replays_exactly_what_was_acknowledged(host, tmp_path) -> None:
    host.apply([prior("r/0", "p")])
    for i in range(1, 6):
        host.apply([between(f"r/{i - 1}", f"r/{i}", f"b{i}")])
    with pytest.raises(PosegraphError):
        host.apply([between("r/9", "r/10", "orphan")])
    expected = host.session.trajectory_arrays()["r"][1].copy()
    host.close()
    again = SessionHost("s", tmp_path, None, HostConfig(idle_refine_s=0))
    try:
        assert again.session.num_poses == 6
        assert (again.session.trajectory_arrays()["r"][1] == expected).all()
    finally:
        again.close()


def test_factor_result_dict_has_every_field() -> None:
    from dataclasses import asdict

    from backend.records import FactorResult

    result = FactorResult(3, "x", "loop_closure", "pending", "waiting for support", True)
    assert result.as_dict() == asdict(result)


def test_a_write_that_interrupts_an_idle_refinement_is_served(tmp_path) -> None:
    """The write _interrupted parks while a refinement runs must be answered, not dropped."""
    import multiprocessing
    import threading

    from backend.worker import _HostLoop

    host = SessionHost("s", None, SessionConfig(), HostConfig(idle_refine_s=0.01, durable=False))
    host.apply([prior("r/0", "p")])
    host.apply([between("r/0", "r/1", "b1")])
    ours, theirs = multiprocessing.Pipe()
    loop = _HostLoop(host, theirs, None)
    refinements = []

    def refine_until_a_request_arrives(should_stop) -> None:
        refinements.append(1)
        deadline = time.monotonic() + 10
        while not should_stop():  # what RefineJob.run does between iterations
            assert time.monotonic() < deadline
            time.sleep(0.001)
        host.refined_version = host.session.version  # nothing more to refine

    host.idle = refine_until_a_request_arrives
    thread = threading.Thread(target=loop.run, daemon=True)
    thread.start()
    assert ours.recv()["ok"]  # ready
    deadline = time.monotonic() + 10
    while not refinements:
        assert time.monotonic() < deadline, "the idle refinement never started"
        time.sleep(0.001)
    ours.send({"op": "apply", "args": {"factors": [between("r/1", "r/2", "b2")]}})
    assert ours.poll(10), "the write that interrupted the refinement was never answered"
    reply = ours.recv()
    assert reply["ok"] and reply["value"]["latest"]["r"]["key"] == "r/2"
    ours.send({"op": "stop"})
    thread.join(timeout=10)
    assert not thread.is_alive()


def test_a_checkpoint_lost_to_a_crash_is_taken_at_restart(tmp_path) -> None:
    """Killed between the batch that made a checkpoint due and the checkpoint: the restarted host checkpoints
    at the same place, so it continues bit-identically to a host that was never interrupted."""
    config = HostConfig(idle_refine_s=0, checkpoint_every=3)
    batches = [[prior("r/0", "p")]] + [[between(f"r/{i - 1}", f"r/{i}", f"b{i}")] for i in range(1, 8)]
    reference = SessionHost("s", tmp_path / "reference", SessionConfig(), config)
    for batch in batches:
        reference.apply(batch)

    crashed = SessionHost("s", tmp_path / "crashed", SessionConfig(), config)
    crashed._checkpoint = lambda: None  # the process dies before any checkpoint is written
    for batch in batches[:3]:
        crashed.apply(batch)
    crashed.close()
    restarted = SessionHost("s", tmp_path / "crashed", None, config)
    try:
        assert restarted.batches_since_checkpoint == 0
        for batch in batches[3:]:
            restarted.apply(batch)
        got = restarted.session.trajectory_arrays()["r"][1]
        assert (got == reference.session.trajectory_arrays()["r"][1]).all()
    finally:
        restarted.close()
        reference.close()


class _Later(Verifier):
    """Keeps every closure pending at its batch and accepts it at the review after."""

    name = "later"

    def __init__(self) -> None:
        self.waiting: list[Candidate] = []

    def decide(self, candidates: Sequence[Candidate], view: SessionView) -> list[Decision]:
        self.waiting += candidates
        return [Decision(c, Status.PENDING, "scripted wait") for c in candidates]

    def review(self, view: SessionView) -> list[Decision]:
        ready, self.waiting = self.waiting, []
        return [Decision(c, Status.ACCEPTED, "scripted late acceptance") for c in ready]


def closure(a: str, b: str, fid: str) -> dict:
    return {"type": "loop_closure", "from": a, "to": b, "measured": IDENTITY, "sigmas": [0.1] * 6, "id": fid}


def log_kinds(path) -> list[str]:
    log = FactorLog(session_log_path(path, "s"))
    try:
        return [entry.kind for entry in log.replay_plan()[1]]
    finally:
        log.close()


@pytest.fixture
def later_host(tmp_path, monkeypatch):
    """A durable host whose verifier accepts closures one review late (so the review waits for a batch)."""
    monkeypatch.setattr("backend.session.make_verifier", lambda config: _Later())
    h = SessionHost("s", tmp_path, SessionConfig(), HostConfig(idle_refine_s=0, checkpoint_every=1000))
    h.apply([prior("r/0", "p")] + [between(f"r/{i - 1}", f"r/{i}", f"b{i}") for i in range(1, 6)])
    h.apply([closure("r/5", "r/1", "c")])  # accepted at the review after; iSAM2 takes it with the next batch
    assert h.session.review_pending
    yield h
    h.close()


def test_a_read_that_applies_a_waiting_review_is_logged_and_replayed(later_host, tmp_path) -> None:
    """A review a read applies (one update) and one that a batch takes (in the batch's update) give other
    floats: the log says which happened, so a restart continues bit-identically."""
    first = later_host.trajectory()
    later_host.apply([between("r/5", "r/6", "b6")])
    later_host.apply([closure("r/6", "r/2", "d")])
    later_host.apply([between("r/6", "r/7", "b7")])  # takes d's review in its update
    assert first["robots"]["r"][1].shape == (6, 12)
    _assert_replays_bit_identically(later_host, tmp_path, ["batch", "batch", "review", "batch", "batch", "batch"])


def test_a_retried_or_refused_batch_that_applied_a_waiting_review_leaves_a_review_entry(later_host, tmp_path
                                                                                         ) -> None:
    """Their batch entries are taken back, so the log must say the review was applied there."""
    retry = later_host.apply([closure("r/5", "r/1", "c")])  # answered with today's poses: the review's
    assert [f["duplicate"] for f in retry["factors"]] == [True] and not later_host.session.review_pending
    later_host.apply([closure("r/5", "r/2", "d")])
    with pytest.raises(PosegraphError):  # refused (r/9 is unknown) after its verifier's read applied d's review
        later_host.apply([closure("r/9", "r/2", "e")])
    assert not later_host.session.review_pending
    later_host.apply([between("r/5", "r/6", "b6")])
    _assert_replays_bit_identically(later_host, tmp_path, ["batch", "batch", "review", "batch", "review", "batch"])


def _assert_replays_bit_identically(host: SessionHost, path, kinds: list[str]) -> None:
    """Closed, ``host``'s log holds entries of ``kinds``, and a host restarted from it has the same poses, bit for
    bit (replayed without its review entries, the first test's log gives poses 1e-15 apart)."""
    expected = host.session.trajectory_arrays()["r"][1].copy()
    host.close()
    assert log_kinds(path) == kinds
    again = SessionHost("s", path, None, HostConfig(idle_refine_s=0))
    try:
        assert (again.session.trajectory_arrays()["r"][1] == expected).all()
    finally:
        again.close()
