"""``posegraphd``: serve the API, replay recorded graphs, export a session, list the dataset catalogue.

Known errors (``PosegraphError``) become a one-line message and exit code 1; anything else is a bug and
shows its traceback.
"""

from __future__ import annotations

import json
import logging
import sys
from dataclasses import asdict
from enum import StrEnum
from pathlib import Path
from typing import Annotated

import typer

from backend.errors import PosegraphError

app = typer.Typer(add_completion=False, no_args_is_help=True, help=__doc__.split("\n")[0])
log = logging.getLogger("posegraphd")


class ExportFormat(StrEnum):
    json = "json"
    tum = "tum"
    kitti = "kitti"
    g2o = "g2o"


@app.command()
def serve(
    host: Annotated[str, typer.Option(help="Address to bind; anything but loopback needs a token.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="TCP port.")] = 8000,
    data_dir: Annotated[Path, typer.Option(help="Where the SQLite factor logs live.")] = Path("var/posegraphd"),
    token: Annotated[list[str] | None, typer.Option(help="Bearer token clients must present (repeatable).")] = None,
    token_file: Annotated[Path | None, typer.Option(help="File of tokens: 'TOKEN [session,...]' per line.")] = None,
    in_memory: Annotated[bool, typer.Option(help="Keep nothing on disk (tests, demos).")] = False,
    idle_refine_s: Annotated[float, typer.Option(help="Refine a map after this long without requests; 0 = never.")]
    = 0.5,
    checkpoint_every: Annotated[int, typer.Option(help="Checkpoint a session after this many logged batches.")]
    = 2000,
    log_level: Annotated[str, typer.Option(help="debug, info, warning or error.")] = "info",
) -> None:
    """Start the HTTP service (embedded SQLite storage under --data-dir)."""
    import uvicorn

    from api.config import Settings, require_token_for_host
    from api.main import create_app, uvicorn_options

    overrides = {"host": host, "port": port, "data_dir": data_dir, "in_memory": in_memory,
                 "idle_refine_s": idle_refine_s, "checkpoint_every": checkpoint_every}
    if token:
        overrides["tokens"] = token
    if token_file is not None:
        overrides["token_file"] = token_file
    settings = Settings(**overrides)
    require_token_for_host(settings)
    logging.basicConfig(level=log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    where = "in memory" if in_memory else f"data in {data_dir.resolve()}"
    typer.echo(f"posegraphd serving on http://{host}:{port} ({where}); API docs at http://{host}:{port}/docs")
    uvicorn.run(create_app(settings), **{**uvicorn_options(settings), "log_level": log_level.lower()})


@app.command()
def replay(
    graph: Annotated[str, typer.Argument(help="A catalogue name (see `posegraphd datasets`), a g2o/TORO file, or "
                                         "a CARMEN laser log (.clf, .clf.bz2) for the laser front-end.")],
    server: Annotated[str | None, typer.Option(help="Stream through a running service at this URL.")] = None,
    token: Annotated[str | None, typer.Option(help="Bearer token for --server.")] = None,
    session: Annotated[str | None, typer.Option(help="Session to stream into (default: the graph's name).")] = None,
    robot: Annotated[str, typer.Option(help="Robot name for the graph's poses.")] = "r",
    out: Annotated[Path, typer.Option(help="Folder for trajectory.tum, trajectory.g2o (map.png for a laser "
                                        "log), summary.json.")]
    = Path("out/replay"),
    refine: Annotated[bool, typer.Option(help="Batch-refine after streaming.")] = True,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
) -> None:
    """Stream a recorded pose graph one pose at a time, then write the optimised trajectory and a summary.

    A CARMEN log instead runs the laser front-end (scan matching, loop closures) into the service given by
    --server, or into one started here in memory, and also writes the occupancy map as map.png."""
    from frontends.laser.replay import is_carmen_log

    if is_carmen_log(graph):
        _replay_laser_log(Path(graph), server, token, session, robot, out, refine)
        return
    from tqdm import tqdm

    from backend import catalogue
    from backend.replay import replay_in_process
    from backend.session import Session

    pose_graph = catalogue.load_graph(graph)
    truth = catalogue.ground_truth_poses(graph) if graph in catalogue.entries() else None
    with tqdm(total=len(pose_graph), unit="pose", disable=not progress, desc=pose_graph.name) as bar:
        if server is None:
            live = Session(session or pose_graph.name)
            report = replay_in_process(pose_graph, live, robot, refine, bar.update, truth)
            estimate = live.estimate()
            from backend.conventions import PoseKey

            poses = {i: estimate.atPose3(live.codec.pose(PoseKey(robot, i))) for i in pose_graph.indices}
        else:
            from frontends.replay_http import replay_over_http

            report, poses = replay_over_http(pose_graph, server, token, session or pose_graph.name, robot,
                                             refine, bar.update, truth)
    _write_replay(out, pose_graph, poses, report)
    typer.echo(json.dumps(asdict(report), indent=2))


def _replay_laser_log(log_path: Path, server: str | None, token: str | None, session: str | None, robot: str,
                      out: Path, refine: bool) -> None:
    """``replay LOG.clf``: the laser front-end through ``server``, or through a loopback one started here."""
    from contextlib import ExitStack
    from tempfile import TemporaryDirectory

    from frontends.client import PosegraphClient
    from frontends.laser.replay import replay_log

    name = session or log_path.name.split(".")[0]
    with ExitStack() as stack:
        if server is None:
            from posegraphd.launcher import running_server

            data_dir = Path(stack.enter_context(TemporaryDirectory()))
            server = stack.enter_context(running_server(data_dir, "--in-memory", "--idle-refine-s", "0")).url
        client = stack.enter_context(PosegraphClient(server, token=token, timeout=120.0))
        result = replay_log(log_path, client, name, robot, out=out, refine=refine)
    summary = {**asdict(result.report), "refine_s": result.refine_s, "map_png": str(result.map_png)}
    summary["extra"] = {k: v for k, v in summary["extra"].items() if k != "config"}
    typer.echo(json.dumps(summary, indent=2))


def _write_replay(out: Path, pose_graph, poses: dict, report) -> None:
    import numpy as np

    from backend.io.graphs import format_g2o
    from backend.io.trajectory import Trajectory, write_tum

    out.mkdir(parents=True, exist_ok=True)
    indices = sorted(poses)
    trajectory = Trajectory.from_matrices(np.array([poses[i].matrix() for i in indices]),
                                          stamps=np.asarray(indices, dtype=float))
    write_tum(trajectory, out / "trajectory.tum")
    (out / "trajectory.g2o").write_text(format_g2o(poses, pose_graph.edges), encoding="utf-8")
    (out / "summary.json").write_text(json.dumps(asdict(report), indent=2), encoding="utf-8")


@app.command()
def export(
    session: Annotated[str, typer.Argument(help="Session name.")],
    format: Annotated[ExportFormat, typer.Option("--format", help="Trajectory format.")] = ExportFormat.tum,
    server: Annotated[str, typer.Option(help="URL of the running service.")] = "http://127.0.0.1:8000",
    token: Annotated[str | None, typer.Option(help="Bearer token.")] = None,
    robot: Annotated[str | None, typer.Option(help="Only this robot.")] = None,
    output: Annotated[Path | None, typer.Option("--output", "-o", help="File to write (default: stdout).")]
    = None,
) -> None:
    """Fetch a session's optimised trajectory from a running service."""
    from frontends.client import PosegraphClient

    with PosegraphClient(server, token=token) as client:
        data = client.trajectory(session, robot=robot, format=format.value)
    text = json.dumps(data, indent=2) if isinstance(data, dict) else data
    if output is None:
        sys.stdout.write(text)
    else:
        output.write_text(text, encoding="utf-8")


@app.command()
def datasets() -> None:
    """List the dataset catalogue and whether each dataset is on this machine."""
    from backend import catalogue

    for name, e in catalogue.entries().items():
        mark = "available" if e.available() else "missing  "
        typer.echo(f"{name:16s} {e.kind:10s} {mark} {e.description}")


def main() -> None:
    try:
        app(standalone_mode=False)
    except PosegraphError as exc:
        field = f" (field {exc.field})" if exc.field else ""
        typer.echo(f"posegraphd: {exc.message}{field}", err=True)
        sys.exit(1)
    except (typer.Exit, typer.Abort) as exc:
        sys.exit(getattr(exc, "exit_code", 1))
    except Exception as exc:  # click's own usage errors
        import click

        if isinstance(exc, click.ClickException):
            exc.show()
            sys.exit(exc.exit_code)
        raise


if __name__ == "__main__":
    main()
