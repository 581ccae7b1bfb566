"""Where a verifying stream's time goes, beside the plain stream's: what the bar (``verifier.py``'s ``time_ratio``)
has to absorb.

    python benchmarks/time_split.py --dataset manhattan --policy random --outliers 10% --seed 1 --json out/split.json

Streams the plain stream (no outliers, the default verifier) and then the verifying one (``verifier.py``'s
labelled stream through the consistency verifier), each timed as ``verifier.py`` times it (``timed_stream``), and
splits each stream's wall time by what ran:

- ``batch updates``: iSAM2 updates that bring new poses (a batch), ``review updates``: those without (a review's
  closures, a retraction), ``relinearising updates``: settling (``Session._relinearize``);
- ``re-seeds``: a fresh smoother after GTSAM failed, its Levenberg-Marquardt solve included;
- ``solves from dead reckoning``: those a verifier asks for (``Session._resolve``), the solve and its install;
- ``estimate reads``: ``latest_pose``, ``pose_estimate``, ``pose`` and ``estimate``; the first read after an
  update pays the back-substitution that update left (iSAM2 solves lazily);
- ``marginals``: the marginal and joint marginal covariances a verifier asks for;
- ``the rest``: everything else, i.e. the verifier's and the session's own Python (validation, decide, review).

``garbage collection`` is reported beside them (it falls inside the other parts), and the batch solve each stream
ends with (``refine_s``), which ``timed_stream`` leaves out of the stream's time, apart. Each part is timed around the
outermost call only (a re-seed's own update is the re-seed's). Measured on manhattan random 10 % (seed 1, nothing
else running): iSAM2's updates and re-seeds took 5.2 s of the plain stream's 7.7 and 6.1 s of the verifying
stream's 14.7 (3.0 s of them its 1,200 review updates), the reads 1.9 and 2.5 s, and the rest 0.6 and 6.1 s: the
time the bar has to absorb is the verifier's own. Beside other jobs the split moves (the plain stream took 11.8 s
once, 7.9 s twelve minutes later). The wrappers cost a few per cent: read the parts against each other, and the
times of record in ``verifier.py``.
"""

from __future__ import annotations

import argparse
import gc
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from outliers import add_stream_arguments, labelled_stream  # beside this script
from report import markdown_table, write_json  # beside this script
from verifier import timed_stream  # beside this script

from backend import catalogue
from backend.records import Update
from backend.replay import graph_stream
from backend.session import Session
from backend.verification import ConsistencyVerifier

READS = ("latest_pose", "pose_estimate", "pose", "estimate")
MARGINALS = ("marginal_covariance", "pose_marginal_covariance", "joint_marginal_covariance")
PARTS = ("batch updates", "review updates", "relinearising updates", "re-seeds", "solves from dead reckoning",
         "estimate reads", "marginals")
REFINE = "refine at the end"  # outside the stream's time


class Split:
    """Seconds and calls per part of one stream; a part is charged only for the outermost call being timed."""

    def __init__(self) -> None:
        self.seconds = dict.fromkeys((*PARTS, REFINE), 0.0)
        self.calls = dict.fromkeys((*PARTS, REFINE), 0)
        self.gc_s = 0.0
        self._depth = 0

    def timed(self, method: Callable, part: Callable[..., str] | str) -> Callable:
        def wrapper(*args, **kwargs):
            if self._depth:
                return method(*args, **kwargs)
            name = part(*args, **kwargs) if callable(part) else part
            self._depth += 1
            start = time.perf_counter()
            try:
                return method(*args, **kwargs)
            finally:
                self.seconds[name] += time.perf_counter() - start
                self.calls[name] += 1
                self._depth -= 1
        return wrapper

    def row(self, wall_s: float) -> dict:
        parts = {name: {"s": round(self.seconds[name], 3), "calls": self.calls[name]} for name in PARTS}
        inside = sum(self.seconds[name] for name in PARTS)
        return {"stream_s": round(wall_s, 3), "parts": parts, "rest_s": round(wall_s - inside, 3),
                "gc_s": round(self.gc_s, 3), "refine_s": round(self.seconds[REFINE], 3)}


def _update_kind(session: Session, update: Update, constrained=None) -> str:
    del session, constrained
    if update.relinearize:
        return "relinearising updates"
    return "review updates" if update.values.empty() else "batch updates"


@contextmanager
def splitting() -> Iterator[Split]:
    """Times the parts of every ``Session`` while the block runs, and restores the class after."""
    split = Split()
    patched = {"_isam_update": _update_kind, "_reseed": "re-seeds", "_resolve": "solves from dead reckoning",
               "refine": REFINE,
               **dict.fromkeys(READS, "estimate reads"), **dict.fromkeys(MARGINALS, "marginals")}
    originals = {name: getattr(Session, name) for name in patched}
    started: list[float] = []

    def collected(phase: str, info: dict) -> None:
        del info
        if phase == "start":
            started.append(time.perf_counter())
        elif started:
            split.gc_s += time.perf_counter() - started.pop()

    for name, part in patched.items():
        setattr(Session, name, split.timed(originals[name], part))
    gc.callbacks.append(collected)
    try:
        yield split
    finally:
        gc.callbacks.remove(collected)
        for name, method in originals.items():
            setattr(Session, name, method)


def run(name: str, policy: str, outliers: float | int, seed: int = 0) -> dict:
    graph = catalogue.load_graph(name)
    batches, info = labelled_stream(graph, policy, outliers, seed)
    out = {"dataset": name, "policy": policy, "outliers": outliers, "seed": seed, "batches": len(batches),
           "false_closures": info.false_closures}
    for stream, stream_batches, make in (
            ("plain", list(graph_stream(graph)), lambda: Session(name)),
            ("verifying", batches, lambda: Session(name, verifier=ConsistencyVerifier()))):
        session = make()
        with splitting() as split:
            wall_s, _ = timed_stream(stream_batches, session)
        out[stream] = split.row(wall_s)
    return out


def table(row: dict) -> str:
    streams = ("plain", "verifying")

    def line(part: str, cells: list[str]) -> dict:
        return {"part": part, "plain stream": cells[0], "verifying stream": cells[1]}

    rows = [line(part, [f"{row[s]['parts'][part]['s']:.2f} s ({row[s]['parts'][part]['calls']:,})" for s in streams])
            for part in PARTS]
    rows.append(line("the rest", [f"{row[s]['rest_s']:.2f} s" for s in streams]))
    rows.append(line("the whole stream", [f"{row[s]['stream_s']:.2f} s" for s in streams]))
    rows.append(line("(garbage collection, within the above)", [f"{row[s]['gc_s']:.2f} s" for s in streams]))
    return markdown_table(rows, ["part", "plain stream", "verifying stream"])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_stream_arguments(parser)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    row = run(args.dataset, args.policy, args.outliers, args.seed)
    print(table(row))
    if args.json:
        write_json(args.json, row)
    return 0


if __name__ == "__main__":
    sys.exit(main())
