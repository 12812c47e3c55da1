"""``cbfswarm view``: a live swarm, or a recording, in the browser."""

from __future__ import annotations

import argparse
import sys
import threading
from pathlib import Path
from typing import Any

from cbfswarm.cli import options

HELP = "watch a live swarm in the browser, or replay a recording"
DESCRIPTION = (
    "Serves a page on http://127.0.0.1:PORT/ that draws the swarm: robots with their Ds "
    "discs (radius Ds/2), headings, goals and trails, the pairs whose CBF rows bind, each "
    "robot coloured by its status (ok, modified, braking, stale data, deadlock rule, "
    "idle), the smallest pair distance over time, the tick rate and the pose-to-command "
    "latency. Live: `cbfswarm view --swarm S --connect ENDPOINT`. Replay: `cbfswarm view "
    "run.mcap` (a time slider and play/pause; needs the record extra too). Needs the view "
    "extra: pip install 'cbfswarm[view]'."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from cbfswarm.sim.runner import SimConfig

    parser.add_argument(
        "recording",
        type=Path,
        nargs="?",
        default=None,
        help="an MCAP recording to replay [default: watch the live swarm]",
    )
    group = parser.add_argument_group("view")
    options.add_swarm_option(group)
    group.add_argument(
        "--port",
        type=int,
        default=8765,
        metavar="PORT",
        help="TCP port of the page on 127.0.0.1; 0 picks a free one [default: 8765]",
    )
    group.add_argument(
        "--allow-truncated",
        action="store_true",
        help="replay a recording that was not closed (recorder killed)",
    )
    options.add_config_options(parser, SimConfig)
    options.add_zenoh_options(parser)


def run(args: argparse.Namespace) -> int:
    from cbfswarm.errors import ConfigError
    from cbfswarm.experiments.view.server import require_websockets

    require_websockets()
    if not 0 <= args.port <= 65535:
        raise ConfigError(f"--port must be in [0, 65535], got {args.port}")
    if args.recording is not None:
        return replay(args)
    return options.in_session(args, lambda session: live(args, session))


def _settings(args: argparse.Namespace, stored: Any = None) -> Any:
    from cbfswarm.experiments.report import run_config
    from cbfswarm.experiments.view.model import ViewSettings
    from cbfswarm.sim.runner import SimConfig

    overrides = {name: getattr(args, name, None) for name in options.config_fields(SimConfig)}
    config = run_config(stored, overrides) if stored is not None else None
    if config is None:
        config = options.config_from_args(args, SimConfig)
    return ViewSettings(config.filter_params(), central=config.filter == "central")


def _serve(server: Any, what: str) -> int:
    def ready(served: Any) -> None:
        print(f"cbfswarm view: {what} at {served.url} (Ctrl-C stops)", flush=True)

    try:
        server.run(on_ready=ready)
    except KeyboardInterrupt:
        pass
    except OSError as error:
        from cbfswarm.errors import ConfigError

        raise ConfigError(f"cannot serve on 127.0.0.1:{server.requested_port}: {error}") from None
    return 0


def replay(args: argparse.Namespace) -> int:
    """Serve a recording's frames."""
    from cbfswarm.experiments.recording import open_recording
    from cbfswarm.experiments.view.server import ViewServer, replay_frames

    recording = open_recording(args.recording, allow_truncated=args.allow_truncated)
    frames = replay_frames(recording, _settings(args, recording))
    server = ViewServer(args.port, frames=frames, title=f"{args.recording.name} (recording)")
    return _serve(server, f"replaying {args.recording} ({len(frames)} frames)")


def live(args: argparse.Namespace, session: Any) -> int:
    """Serve the live swarm seen on ``session``."""
    from cbfswarm.experiments.signals import sigterm_interrupts
    from cbfswarm.experiments.view.model import SwarmModel
    from cbfswarm.experiments.view.server import ViewServer, subscribe_model

    model = SwarmModel(_settings(args))
    subscribers = subscribe_model(session, args.swarm, model)
    previous = sigterm_interrupts([])
    try:
        server = ViewServer(args.port, model=model, title=f"swarm {args.swarm} (live)")
        return _serve(server, f"swarm '{args.swarm}' live")
    finally:
        for subscriber in subscribers:
            subscriber.undeclare()
        if previous is not None and threading.current_thread() is threading.main_thread():
            import signal

            signal.signal(signal.SIGTERM, previous)
        sys.stdout.flush()
