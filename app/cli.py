"""The ``ropecpd`` command.

::

    ropecpd serve [--host 127.0.0.1] [--port 8000] [--recordings DIR]
    ropecpd track INPUT.mcap [--topic T] [-o OUT.mcap] [--nodes 50]
    ropecpd console [--host 127.0.0.1] [--port 8080] [--task NAME]
    ropecpd repeat --task NAME --trials K [--seed S] [--json] [--inject-failures]

The composition root, at the top of the layers (``app`` -> ``server`` -> ``ropecpd``): ``serve``
and ``track`` run the service and its offline tracker; ``console`` runs ``app.console.run(args)``
and ``repeat`` runs ``app.repeat.run(args)``, each returning an exit code. Each subcommand imports
what it needs when it runs, so ``ropecpd --help`` stays quick.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path


def _serve(args: argparse.Namespace) -> int:
    import uvicorn

    from server.app import create_app
    from server.settings import TOKEN_ENV, Settings

    try:
        settings = Settings.from_env(host=args.host, port=args.port, recordings_dir=args.recordings)
    except ValueError as exc:
        print(f"ropecpd serve: {exc}", file=sys.stderr)
        return 2
    app = create_app(settings)
    token = f", token from ${TOKEN_ENV} required" if settings.token else ""
    print(
        f"ropecpd service on http://{settings.host}:{settings.port} (docs at /docs{token}); "
        f"recordings in {settings.recordings_dir}",
        file=sys.stderr,
        flush=True,
    )
    uvicorn.run(app, host=settings.host, port=settings.port, log_level=args.log_level, ws="websockets-sansio")
    return 0


def _track(args: argparse.Namespace) -> int:
    from server.offline import TrackError, track_file

    try:
        report = track_file(
            Path(args.input),
            topic=args.topic,
            output=None if args.output is None else Path(args.output),
            n_nodes=args.nodes,
            progress=not args.quiet,
        )
    except TrackError as exc:
        print(f"ropecpd track: {exc}", file=sys.stderr)
        return 1 if exc.no_data else 2
    print(report.summary(), file=sys.stderr)
    return 0


def _console(args: argparse.Namespace) -> int:
    from app import console

    return int(console.run(args) or 0)


def _repeat(args: argparse.Namespace) -> int:
    from app import repeat

    return int(repeat.run(args) or 0)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ropecpd",
        description="Teach robots rope manipulation by demonstration, on nonrigid coherent point drift.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("serve", help="run the backend service (REST + WebSocket, OpenAPI at /docs)")
    p.add_argument(
        "--host", default="127.0.0.1", help="address to bind (another than loopback needs $ROPECPD_TOKEN)"
    )
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--recordings", type=Path, default=None, help="recordings folder (default: recordings/)")
    p.add_argument(
        "--log-level", default="warning", choices=["critical", "error", "warning", "info", "debug"]
    )
    p.set_defaults(run=_serve)

    p = sub.add_parser("track", help="track the clouds of a recording offline (MCAP, ROS 2 bags)")
    p.add_argument("input", metavar="INPUT.mcap")
    p.add_argument("--topic", help="the cloud topic (foxglove.PointCloud or sensor_msgs/msg/PointCloud2)")
    p.add_argument("-o", "--output", metavar="OUT.mcap", help="default: INPUT.tracked.mcap beside the input")
    p.add_argument("--nodes", type=int, default=50, help="nodes along the rope")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=_track)

    p = sub.add_parser("console", help="the operator console: cell + service + browser UI")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--task", default=None)
    p.set_defaults(run=_console)

    p = sub.add_parser("repeat", help="repeat a taught task headless and print the success rate")
    p.add_argument("--task", required=True)
    p.add_argument("--trials", type=int, required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    p.add_argument("--inject-failures", action="store_true")
    p.set_defaults(run=_repeat)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.run(args))


if __name__ == "__main__":
    sys.exit(main())
