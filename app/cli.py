"""The ``ropecpd`` command.

::

    ropecpd serve [--host 127.0.0.1] [--port 8000] [--recordings DIR] [--foxglove [PORT]]
    ropecpd track INPUT.mcap [--topic T] [-o OUT.mcap] [--nodes 50] [--camera X,Y,Z | --camera-frame F]
    ropecpd console [--host 127.0.0.1] [--port 8080] [--task NAME] [--foxglove [PORT]]
    ropecpd repeat --task NAME --trials K [--seed S] [--json] [--inject-failures]

The composition root, at the top of the layers (``app`` -> ``server`` -> ``ropecpd``): ``serve``
and ``track`` run the service and its offline tracker; ``console`` runs ``app.console.run(args)``
and ``repeat`` runs ``app.repeat.run(args)``, each returning an exit code. Each subcommand imports
what it needs when it runs, so ``ropecpd --help`` stays quick.

``--foxglove [PORT]`` (default 8765) streams the session topics live to Foxglove
(``server.live``), on 127.0.0.1 only whatever ``--host`` says: Foxglove's WebSocket protocol has
no authentication, so remote viewers come through an SSH tunnel. ``--foxglove-frame`` names the
world frame; the console's ``--foxglove-clock`` stamps messages with the wall clock or the
cell's own.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path


def _serve(args: argparse.Namespace) -> int:
    import uvicorn

    from server.app import create_app
    from server.service import Service
    from server.settings import TOKEN_ENV, Settings

    try:
        settings = Settings.from_env(host=args.host, port=args.port, recordings_dir=args.recordings)
    except ValueError as exc:
        print(f"ropecpd serve: {exc}", file=sys.stderr)
        return 2
    live = None
    if args.foxglove is not None:
        from server.live import LiveStream

        try:
            live = LiveStream(args.foxglove, frame=args.foxglove_frame)
        except RuntimeError as exc:
            print(
                f"ropecpd serve: the Foxglove stream could not start on port {args.foxglove}: {exc}",
                file=sys.stderr,
            )
            return 2
    app = create_app(settings, Service.start(settings, live=live))
    token = f", token from ${TOKEN_ENV} required" if settings.token else ""
    streaming = "" if live is None else f"; Foxglove live at {live.url}"
    print(
        f"ropecpd service on http://{settings.host}:{settings.port} (docs at /docs{token}); "
        f"recordings in {settings.recordings_dir}{streaming}",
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
            tracker_options={} if args.radius is None else {"radius": args.radius},
            camera=args.camera,
            camera_frame=args.camera_frame,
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


DEFAULT = "default"
"""``--foxglove`` without a port: ``server.live.DEFAULT_PORT``."""


def foxglove_port(args: argparse.Namespace) -> int | None:
    """The live stream's port asked for by ``--foxglove [PORT]``; None without the option."""
    if args.foxglove == DEFAULT:
        from server.live import DEFAULT_PORT

        return DEFAULT_PORT
    return args.foxglove


def _point(text: str) -> tuple[float, float, float]:
    try:
        x, y, z = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not X,Y,Z (three numbers, metres)") from None
    if not all(map(math.isfinite, (x, y, z))):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite point")
    return x, y, z


def _port(text: str) -> int:
    port = int(text)
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"{port} is not a port (0 to 65535; 0: any free one)")
    return port


def _add_foxglove(p: argparse.ArgumentParser, *, clock: bool) -> None:
    p.add_argument(
        "--foxglove",
        nargs="?",
        const=DEFAULT,
        type=_port,
        metavar="PORT",
        help="stream live to Foxglove on ws://127.0.0.1:PORT (default 8765, Foxglove's usual port); "
        "loopback only, whatever --host says (tunnel it over SSH to watch from elsewhere)",
    )
    p.add_argument(
        "--foxglove-frame", default="world", metavar="NAME", help="the world frame's name (default world)"
    )
    if clock:
        p.add_argument(
            "--foxglove-clock",
            choices=["wall", "cell"],
            default="wall",
            help="stamp messages with the wall clock (default) or the cell's simulated time",
        )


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
    _add_foxglove(p, clock=False)
    p.set_defaults(run=_serve)

    p = sub.add_parser("track", help="track the clouds of a recording offline (MCAP, ROS 2 bags)")
    p.add_argument("input", metavar="INPUT.mcap")
    p.add_argument("--topic", help="the cloud topic (foxglove.PointCloud or sensor_msgs/msg/PointCloud2)")
    p.add_argument("-o", "--output", metavar="OUT.mcap", help="default: INPUT.tracked.mcap beside the input")
    p.add_argument("--nodes", type=int, default=50, help="nodes along the rope")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--camera",
        type=_point,
        metavar="X,Y,Z",
        help="the camera's centre in the clouds' frame, m (default: from the recording's transforms)",
    )
    p.add_argument("--camera-frame", metavar="NAME", help="the camera's frame in the recording's transforms")
    p.add_argument("--radius", type=float, help="the rope's radius, m (default: read off the clouds)")
    p.set_defaults(run=_track)

    p = sub.add_parser("console", help="the operator console: cell + service + browser UI")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--task", default=None)
    _add_foxglove(p, clock=True)
    p.set_defaults(run=_console)

    p = sub.add_parser("repeat", help="repeat a taught task headless and print the success rate")
    p.add_argument("--task", required=True)
    p.add_argument("--trials", type=int, required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    p.add_argument("--inject-failures", action="store_true")
    p.add_argument(
        "--jobs",
        type=int,
        default=None,
        help="worker processes (default: the machine's cores; 1 with --inject-failures, whose "
        "trials learn from one another in order)",
    )
    p.set_defaults(run=_repeat)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.run(args))


if __name__ == "__main__":
    sys.exit(main())
