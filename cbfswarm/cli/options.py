"""Options several commands share, declared once: the swarm configuration's flags (read
from :mod:`cbfswarm.config`, defaults included), the scenario, Zenoh, fault injection and
output folders; and the messages users see when a value is wrong.

Heavy layers (the simulator, Zenoh) are imported only inside the functions that need
them, so ``cbfswarm agent`` does not load the simulator just to parse its flags.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from cbfswarm.config import SwarmConfig, flag_of
from cbfswarm.errors import ConfigError, InvalidParameterError
from cbfswarm.wire.keys import DEFAULT_SWARM

if TYPE_CHECKING:
    import zenoh

    from cbfswarm.sim.scenarios import Scenario
    from cbfswarm.wire.faults import FaultConfig

__all__ = [
    "DEFAULT_SWARM",
    "add_config_options",
    "add_fault_options",
    "add_output_options",
    "add_scenario_options",
    "add_swarm_option",
    "add_zenoh_options",
    "close_session",
    "config_fields",
    "config_from_args",
    "default_text",
    "faults_from_args",
    "finite_float",
    "in_session",
    "non_negative_float",
    "positive_float",
    "positive_int",
    "scenario_and_config",
    "session_from_args",
    "user_message",
]


C = TypeVar("C", bound=SwarmConfig)


# ------------------------------------------------------------------ value types
def _number(text: str, kind: Callable[[str], Any], what: str) -> Any:
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not {what}: {text!r}") from None
    if isinstance(value, float) and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return value


def finite_float(text: str) -> float:
    """argparse type: a finite number."""
    return float(_number(text, float, "a number"))


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    value = finite_float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return value


def non_negative_float(text: str) -> float:
    """argparse type: a finite number >= 0."""
    value = finite_float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """argparse type: an integer > 0."""
    value = int(_number(text, int, "an integer"))
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return value


def default_text(value: Any) -> str:
    """A default as ``--help`` shows it."""
    if value is None:
        return "none"
    if isinstance(value, float):
        return "pi/2" if value == math.pi / 2 else f"{value:g}"
    return str(value)


# ------------------------------------------------------------------ configuration
def _flag_fields(config_type: type[SwarmConfig]) -> list[dataclasses.Field[Any]]:
    return [f for f in dataclasses.fields(config_type) if f.metadata.get("flag")]


def config_fields(config_type: type[SwarmConfig]) -> list[str]:
    """The fields of ``config_type`` that have a flag (their values in parsed args are
    ``None`` unless given)."""
    return [f.name for f in _flag_fields(config_type)]


def _value_type(f: dataclasses.Field[Any]) -> Callable[[str], Any]:
    annotation = str(f.type)
    if "int" in annotation and "float" not in annotation:
        return int
    if "float" in annotation:
        return float
    return str


def add_config_options(parser: argparse.ArgumentParser, config_type: type[SwarmConfig]) -> None:
    """One flag per field of ``config_type`` that declares one (see
    :func:`cbfswarm.config.setting`), with the field's default in its help. Values stay
    ``None`` unless given, so a scenario file's options can fill the rest."""
    group = parser.add_argument_group("filter, robots and controller")
    for f in _flag_fields(config_type):
        meta = f.metadata
        shown = meta.get("shown_default") or default_text(f.default)
        group.add_argument(
            meta["flag"],
            dest=f.name,
            type=_value_type(f),
            choices=meta.get("choices"),
            metavar=meta.get("metavar"),
            default=None,
            help=f"{meta['help']} [default: {shown}]",
        )


def config_from_args(
    args: argparse.Namespace,
    config_type: type[C],
    file_options: dict[str, Any] | None = None,
) -> C:
    """``config_type`` from parsed flags over ``file_options`` (a scenario file's
    ``[options]``: field or flag names), flags winning.

    Raises:
        ConfigError: an option the configuration does not know.
        InvalidParameterError: a value out of range (named by the field; see
            :func:`user_message`).
    """
    known = {f.name: f for f in dataclasses.fields(config_type)}
    by_flag = {
        f.metadata["flag"].lstrip("-").replace("-", "_"): f.name for f in _flag_fields(config_type)
    }
    options: dict[str, Any] = {}
    for key, value in (file_options or {}).items():
        name = key if key in known else by_flag.get(key)
        if name is None:
            flags = sorted(f.metadata["flag"].lstrip("-") for f in _flag_fields(config_type))
            raise ConfigError(f"unknown option {key!r} in the scenario file; known: {flags}")
        options[name] = value
    for f in _flag_fields(config_type):
        value = getattr(args, f.name, None)
        if value is not None:
            options[f.name] = value
    return config_type(**options)


def add_scenario_options(parser: argparse.ArgumentParser) -> None:
    """The scenario: a named one (``--scenario``, ``--agents``, ...) or a TOML file."""
    from cbfswarm.sim.scenarios import SCENARIOS  # light: numpy only

    group = parser.add_argument_group("scenario")
    group.add_argument(
        "--scenario",
        default="circle",
        choices=SCENARIOS,
        help="circle (swap to antipodes, the seed's experiment), swaps (random pairwise "
        "swaps), crossing (two groups at right angles) or head_on (two robots on a line) "
        "[default: circle]",
    )
    group.add_argument(
        "--scenario-file",
        type=Path,
        default=None,
        metavar="FILE",
        help="TOML file with [[robot]] start/goal entries and an optional [options] table "
        "of the flags below (flags given here win); replaces --scenario",
    )
    group.add_argument(
        "--agents", type=positive_int, default=8, help="number of robots [default: 8]"
    )
    group.add_argument(
        "--radius",
        type=positive_float,
        default=1.0,
        metavar="M",
        help="circle radius in m (head_on: half the distance) [default: 1]",
    )
    group.add_argument(
        "--noise",
        type=non_negative_float,
        default=0.001,
        metavar="M",
        help="std of the start perturbation in m; 0 keeps perfect symmetry [default: 0.001]",
    )
    group.add_argument("--seed", type=int, default=0, help="random seed [default: 0]")


def scenario_and_config(args: argparse.Namespace, config_type: type[C]) -> tuple[Scenario, C]:
    """The scenario and the configuration from parsed flags (file options < flags)."""
    from cbfswarm.sim.scenarios import build_scenario, load_scenario_file

    if args.scenario_file is not None:
        scenario = load_scenario_file(args.scenario_file)
    else:
        scenario = build_scenario(
            args.scenario, args.agents, seed=args.seed, noise_m=args.noise, radius_m=args.radius
        )
    return scenario, config_from_args(args, config_type, scenario.options)


def scenario_flags(args: argparse.Namespace) -> list[str]:
    """The scenario flags of ``args`` again, for a child process."""
    flags: list[str] = []
    for flag, dest in (
        ("--scenario", "scenario"),
        ("--scenario-file", "scenario_file"),
        ("--agents", "agents"),
        ("--radius", "radius"),
        ("--noise", "noise"),
        ("--seed", "seed"),
    ):
        value = getattr(args, dest)
        if value is not None:
            flags += [flag, str(value)]
    return flags


def add_swarm_option(parser: argparse.ArgumentParser | Any) -> None:
    """``--swarm`` (the key namespace)."""
    parser.add_argument(
        "--swarm",
        default=DEFAULT_SWARM,
        help=f"swarm id: the key namespace cbfswarm/<swarm>/... [default: {DEFAULT_SWARM}]",
    )


# ------------------------------------------------------------------ zenoh
def add_zenoh_options(parser: argparse.ArgumentParser) -> None:
    """How this process joins the swarm's Zenoh network."""
    group = parser.add_argument_group("zenoh")
    group.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    group.add_argument(
        "--listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="endpoint to listen on (repeatable) [default: tcp/127.0.0.1:0, any free "
        "loopback port]",
    )
    group.add_argument(
        "--zenoh-config",
        type=Path,
        default=None,
        metavar="FILE",
        help="Zenoh JSON5 config file (multi-machine, router, TLS); --connect and --listen "
        "still apply on top of it",
    )
    group.add_argument(
        "--lease-ms",
        type=positive_int,
        default=None,
        metavar="MS",
        help="Zenoh transport lease in ms: how soon a frozen peer counts as gone "
        "[default: Zenoh's 10000]",
    )
    group.add_argument(
        "--mode",
        choices=("peer", "client"),
        default="peer",
        help="peer: join a mesh (every process links to every other); client: link only to "
        "the router given with --connect (scales to many processes) [default: peer]",
    )


def session_from_args(args: argparse.Namespace) -> zenoh.Session:
    """A Zenoh session from the flags (SessionError / ConfigError in one line)."""
    from cbfswarm.wire.session import LOOPBACK_LISTEN, open_session

    mode = getattr(args, "mode", "peer")
    default_listen = [] if args.zenoh_config or mode == "client" else [LOOPBACK_LISTEN]
    listen = args.listen if args.listen is not None else default_listen
    return open_session(listen, args.connect, args.zenoh_config, args.lease_ms, mode)


def close_session(session: Any) -> None:
    """Close a session; a close that times out (an overloaded peer mesh) is reported,
    not turned into a failure of the work already done."""
    try:
        session.close()
    except Exception as error:  # zenoh.ZError: "close operation timed out"
        print(f"cbfswarm: closing the Zenoh session failed: {error}", file=sys.stderr)


def in_session(args: argparse.Namespace, run: Callable[[Any], int]) -> int:
    """``run(session)`` with a session from the flags, closed afterwards (an open session
    keeps the process alive)."""
    session = session_from_args(args)
    try:
        return int(run(session))
    finally:
        close_session(session)


# ------------------------------------------------------------------ faults
def add_fault_options(parser: argparse.ArgumentParser) -> None:
    """``--drop``, ``--delay-ms``, ``--jitter-ms``, ``--fault-seed``."""
    group = parser.add_argument_group(
        "fault injection (testing: applied to what this process publishes)"
    )
    group.add_argument(
        "--drop",
        type=non_negative_float,
        default=0.0,
        metavar="P",
        help="probability a message is lost [default: 0]",
    )
    group.add_argument(
        "--delay-ms",
        type=non_negative_float,
        default=0.0,
        metavar="MS",
        help="delay added to messages [default: 0]",
    )
    group.add_argument(
        "--jitter-ms",
        type=non_negative_float,
        default=0.0,
        metavar="MS",
        help="extra uniform random delay in [0, MS); late messages can overtake [default: 0]",
    )
    group.add_argument(
        "--fault-seed", type=int, default=None, metavar="N", help="seed of the fault draws"
    )


def faults_from_args(args: argparse.Namespace) -> FaultConfig | None:
    """The configured faults, or ``None`` when none was asked for."""
    from cbfswarm.wire.faults import FaultConfig

    config = FaultConfig(
        drop=getattr(args, "drop", 0.0),
        delay_ms=getattr(args, "delay_ms", 0.0),
        jitter_ms=getattr(args, "jitter_ms", 0.0),
        seed=getattr(args, "fault_seed", None),
    )
    return config if config.active else None


def fault_flags(args: argparse.Namespace) -> list[str]:
    """The fault flags of ``args`` again, for a child process."""
    faults = faults_from_args(args)
    if faults is None:
        return []
    flags = ["--drop", str(faults.drop), "--delay-ms", str(faults.delay_ms)]
    flags += ["--jitter-ms", str(faults.jitter_ms)]
    return flags + ([] if faults.seed is None else ["--fault-seed", str(faults.seed)])


def add_share_fault_options(parser: argparse.ArgumentParser) -> None:
    """``--share-drop``, ``--share-delay-ms``, ``--share-jitter-ms``, ``--share-wait``."""
    group = parser.add_argument_group(
        "adaptive responsibility messages (testing: faults on the share messages an agent "
        "publishes; seed --fault-seed)"
    )
    group.add_argument(
        "--share-drop",
        type=non_negative_float,
        default=0.0,
        metavar="P",
        help="probability a share message is lost [default: 0]",
    )
    group.add_argument(
        "--share-delay-ms",
        type=non_negative_float,
        default=0.0,
        metavar="MS",
        help="delay added to share messages [default: 0]",
    )
    group.add_argument(
        "--share-jitter-ms",
        type=non_negative_float,
        default=0.0,
        metavar="MS",
        help="extra uniform random delay of share messages in [0, MS) [default: 0]",
    )
    group.add_argument(
        "--share-wait",
        type=positive_float,
        default=1.0,
        metavar="S",
        help="lockstep: how long a step waits for the neighbours' share messages of the "
        "previous tick before it falls back without them [default: 1]",
    )


def share_faults_from_args(args: argparse.Namespace) -> FaultConfig | None:
    """The configured share-message faults, or ``None``."""
    from cbfswarm.wire.faults import FaultConfig

    config = FaultConfig(
        drop=getattr(args, "share_drop", 0.0),
        delay_ms=getattr(args, "share_delay_ms", 0.0),
        jitter_ms=getattr(args, "share_jitter_ms", 0.0),
        seed=getattr(args, "fault_seed", None),
    )
    return config if config.active else None


def share_fault_flags(args: argparse.Namespace) -> list[str]:
    """The share-fault flags of ``args`` again, for an agent process."""
    flags = ["--share-wait", repr(getattr(args, "share_wait", 1.0))]
    faults = share_faults_from_args(args)
    if faults is None:
        return flags
    flags += ["--share-drop", str(faults.drop), "--share-delay-ms", str(faults.delay_ms)]
    flags += ["--share-jitter-ms", str(faults.jitter_ms)]
    if faults.seed is not None and not fault_flags(args):
        flags += ["--fault-seed", str(faults.seed)]
    return flags


# ------------------------------------------------------------------ outputs
def add_output_options(
    parser: argparse.ArgumentParser, default_out: str, *, plots: bool = True
) -> None:
    """``--out`` (and the plot switches, ``--quiet``)."""
    group = parser.add_argument_group("output")
    group.add_argument(
        "--out",
        type=Path,
        default=Path(default_out),
        metavar="DIR",
        help=f"output directory [default: {default_out}]",
    )
    if plots:
        group.add_argument("--no-plots", action="store_true", help="skip the PNG plots and the GIF")
        group.add_argument("--no-gif", action="store_true", help="skip the animated GIF")
    group.add_argument("--quiet", action="store_true", help="no progress bar, no summary")


# ------------------------------------------------------------------ messages
_FLAGS_BY_NAME: dict[str, str] = {
    # Argument names of the public API that are not configuration fields.
    "fail_below": "--fail-below",
    "drop": "--drop",
    "delay_ms": "--delay-ms",
    "jitter_ms": "--jitter-ms",
    "agents": "--agents",
    "scenario": "--scenario",
}


def user_message(error: BaseException, config_type: type[SwarmConfig] | None = None) -> str:
    """The one-line message for an error, naming the flag the user typed instead of the
    internal field (``invalid --gamma=-1.0: must be > 0``)."""
    if isinstance(error, InvalidParameterError):
        flag = flag_of(error.name, config_type) or _FLAGS_BY_NAME.get(error.name)
        if flag is None and config_type is None:
            from cbfswarm.sim.runner import SimConfig

            flag = flag_of(error.name, SimConfig)
        if flag is not None:
            return f"invalid {flag} {error.value!r}: {error.reason}"
    return str(error)


def run_command(
    name: str, handler: Callable[[argparse.Namespace], int], args: argparse.Namespace
) -> int:
    """Run a command's handler: one-line errors (exit 2), Ctrl-C (exit 130)."""
    from cbfswarm.errors import CbfSwarmError

    try:
        return int(handler(args))
    except CbfSwarmError as error:
        print(f"cbfswarm {name}: error: {user_message(error)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"cbfswarm {name}: interrupted", file=sys.stderr)
        return 130


Handler = Callable[[argparse.Namespace], int]
Register = Callable[[argparse.ArgumentParser], Handler]
Commands = Sequence[tuple[str, str, str]]
