"""Paired timing of two configurations of one verifying stream, in one process: is B faster than A?

    python benchmarks/paired.py --dataset manhattan --policy random --outliers 10% --seed 1 \\
        --b '{"verifier_config": {"group_sample": 5}}' --rounds 3 --json out/p.json

Each round streams the same labelled stream (``outliers.py``) through a session with configuration A, then one
with B, timed and refined as ``verifier.py`` times and refines its verifying stream (``timed_stream``). ``--a``
and ``--b`` are JSON overrides: top-level keys of :class:`~backend.session.SessionConfig`, and
``verifier_config`` for :class:`~backend.verification.ConsistencyConfig`. Both default to no override.

Why paired: on a shared host the same stream's time moves by 10-25 % between runs minutes apart (manhattan's plain
stream: 8.4 s and 10.6 s), so separate runs of ``verifier.py`` cannot tell a change of a few percent. Within a
round A and B meet about the same load; the median of the rounds' ``B / A`` is the figure. Each arm's accepted
false and true closures are reported, so a faster B that decides differently shows it.

``--interleave`` feeds both arms each batch in turn (the order reversed every batch) and sums each arm's own
``Session.apply`` time, so load that moves over seconds meets both alike. Each arm then starts a batch with the
other's data in the caches, which costs both about the same time and so draws ``B / A`` towards 1: read it for the
sign and a lower bound of a difference (measured: intel's plain stream took 1.6-1.9 s alone and 2.4-3.9 s as one of
five interleaved arms). Measured on manhattan random 10 % (seed 1), two configurations of an experiment: ``B / A``
0.90 and 0.92 in two interleaved rounds, against 0.82-1.07 over six rounds of separate streams.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

from outliers import add_stream_arguments, is_false, is_true, labelled_stream  # beside this script
from report import write_json  # beside this script
from verifier import timed_stream, timed_streams  # beside this script

from backend import catalogue
from backend.session import Session, SessionConfig
from backend.verification import ConsistencyConfig, ConsistencyVerifier


def _session(name: str, overrides: dict) -> Session:
    overrides = dict(overrides)
    verifier = ConsistencyVerifier(ConsistencyConfig(**overrides.pop("verifier_config", {})))
    return Session(name, config=SessionConfig(**overrides), verifier=verifier)


def _arm(session: Session, seconds: float, cpu: float) -> dict:
    """One verifying stream's figures: its wall and CPU seconds and the closures accepted at its end."""
    accepted = [r.spec.id for r in session.records if r.candidate is not None and r.status == "accepted"]
    return {"stream_s": round(seconds, 3), "stream_cpu_s": round(cpu, 3),
            "accepted_true": sum(map(is_true, accepted)), "accepted_false": sum(map(is_false, accepted))}


def _alone(name: str, batches: list, overrides: dict) -> dict:
    session = _session(name, overrides)
    return _arm(session, *timed_stream(batches, session))


def _interleaved(name: str, batches: list, a: dict, b: dict) -> tuple[dict, dict]:
    sessions = [_session(name, a), _session(name, b)]
    times = timed_streams(batches, sessions)
    return _arm(sessions[0], *times[0]), _arm(sessions[1], *times[1])


def run(name: str, policy: str, outliers: float | int, seed: int, a: dict, b: dict, rounds: int = 3,
        interleave: bool = False) -> dict:
    graph = catalogue.load_graph(name)
    batches, info = labelled_stream(graph, policy, outliers, seed)
    done = [_interleaved(name, batches, a, b) if interleave else
            (_alone(name, batches, a), _alone(name, batches, b)) for _ in range(rounds)]
    ratios = [round(rb["stream_s"] / ra["stream_s"], 3) for ra, rb in done]
    cpu_ratios = [round(rb["stream_cpu_s"] / ra["stream_cpu_s"], 3) for ra, rb in done]
    return {"dataset": name, "policy": policy, "outliers": outliers, "seed": seed, "interleaved": interleave,
            "false_closures": info.false_closures, "a": a, "b": b, "rounds": [{"a": ra, "b": rb} for ra, rb in done],
            "b_over_a": ratios, "median_b_over_a": statistics.median(ratios),
            "cpu_b_over_a": cpu_ratios, "median_cpu_b_over_a": statistics.median(cpu_ratios)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_stream_arguments(parser)
    parser.add_argument("--a", type=json.loads, default={}, help="configuration A's overrides (JSON)")
    parser.add_argument("--b", type=json.loads, default={}, help="configuration B's overrides (JSON)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--interleave", action="store_true", help="both arms in one loop, batch by batch")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    row = run(args.dataset, args.policy, args.outliers, args.seed, args.a, args.b, args.rounds, args.interleave)
    for k, (ra, rb) in enumerate((r["a"], r["b"]) for r in row["rounds"]):
        print(f"round {k}: A {ra['stream_s']:.2f} s ({ra['accepted_false']} false, {ra['accepted_true']} true)  "
              f"B {rb['stream_s']:.2f} s ({rb['accepted_false']} false, {rb['accepted_true']} true)  "
              f"B/A {row['b_over_a'][k]:.3f}")
    print(f"median B/A {row['median_b_over_a']:.3f} (CPU {row['median_cpu_b_over_a']:.3f})")
    if args.json:
        write_json(args.json, row)
    return 0


if __name__ == "__main__":
    sys.exit(main())
