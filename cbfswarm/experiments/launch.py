"""``cbfswarm launch``: a whole swarm on one machine, one process per robot.

Starts the simulator, the coordinator and one agent per robot as separate processes. It
collects the agents' telemetry, writes the same outputs as ``cbfswarm sim``, and stops
every process it started: at the end, on Ctrl-C, and when any child fails.

The run ends when every robot is at its *current* goal (the simulator follows live goal
changes), or, with ``--hold``, only when stopped (Ctrl-C / SIGTERM). However it ends
(done, Ctrl-C, SIGTERM, ``--timeout``, a child failing) the outputs of the run so far are
written (``metrics.json``'s ``stopped`` says why a run was cut short); the exit status
says how it ended (0 done or a held swarm stopped, 1 timeout or failure, 130 Ctrl-C, 143
SIGTERM). The agents' arena is twice the scenario's
extent (at least its extent plus :data:`ARENA_MARGIN_M`) unless ``--arena`` says
otherwise. Once the simulator's ``cbfswarm/<swarm>/sim/ready`` token appears, a line says
the swarm is ready.

How the processes reach each other (mesh by default, ``--topology router``, ``--router
ENDPOINT``, ``--secure`` / ``--profile DIR``): :class:`Network`, in
:mod:`~cbfswarm.experiments.launch_network`. The children's command lines, starting and
stopping them: :mod:`~cbfswarm.experiments.launch_children`. What the launcher gathers
and writes (telemetry, ``progress.json``, ``metrics.json``, the summary):
:mod:`~cbfswarm.experiments.launch_outputs`. This module runs a launch with them.

With ``--remote-agents`` the launcher starts no agent: it writes the command line of
each robot's agent to ``agent_commands.json`` and waits for them to join from other
machines (or network namespaces: :mod:`cbfswarm.experiments.netbed`).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import sys
import time
from pathlib import Path
from typing import Any

from cbfswarm import wire
from cbfswarm.experiments.launch_children import (
    ARENA_MARGIN_M,
    ChildFlags,
    ChildProcess,
    LaunchError,
    arena_of,
    await_router,
    child_processes,
    stop_all,
    stop_simulator,
    write_pids,
)
from cbfswarm.experiments.launch_network import Network, network_for
from cbfswarm.experiments.launch_outputs import (
    ReadyLine,
    Telemetry,
    make_recorder,
    robots_at_goal,
    write_atomically,
    write_progress,
    write_results,
    written_since,
)
from cbfswarm.experiments.reporting import progress_bar
from cbfswarm.experiments.signals import sigterm_interrupts
from cbfswarm.sim.runner import SimConfig
from cbfswarm.sim.scenarios import Scenario

__all__ = [
    "ARENA_MARGIN_M",
    "ChildFlags",
    "ChildProcess",
    "LaunchError",
    "Network",
    "arena_of",
    "launch",
]

MAX_RESTARTS = 3  # per agent with --restart-agents: more means a crash loop, give up
AGENT_COMMANDS = "agent_commands.json"


class _TimedOutError(Exception):
    """The launch's --timeout passed."""


def launch(
    args: argparse.Namespace, scenario: Scenario, config: SimConfig, flags: ChildFlags
) -> int:
    """Run the multi-process swarm described by ``args``; returns the exit status."""
    out: Path = args.out
    (out / "logs").mkdir(parents=True, exist_ok=True)
    swarm = wire.validate_id("swarm", args.swarm)
    with network_for(args, swarm, scenario.robot_ids) as network:
        return _launch(args, scenario, config, flags, network)


def _launch(
    args: argparse.Namespace,
    scenario: Scenario,
    config: SimConfig,
    flags: ChildFlags,
    network: Network,
) -> int:
    out: Path = args.out
    swarm = wire.validate_id("swarm", args.swarm)
    remote = bool(getattr(args, "remote_agents", False))
    hold = bool(getattr(args, "hold", False))
    children, commands = child_processes(args, scenario, flags, network, swarm)
    if remote:
        write_atomically(out / AGENT_COMMANDS, json.dumps(commands, indent=2) + "\n")
    telemetry = Telemetry(scenario.robot_ids)
    lease_ms = getattr(args, "lease_ms", None)
    interrupted = False
    timed_out = False
    terminated: list[bool] = []
    previous_sigterm = sigterm_interrupts(terminated)
    failure: str | None = None
    started = time.monotonic()
    began_s = time.time()
    session = None
    declared: list[Any] = []
    recorder = None
    try:
        if network.own_router:
            router = children[0]
            router.start()
            write_pids(out, children)
            failure = await_router(router)
        if failure is None:
            session = network.open_launcher_session(lease_ms)
            declared.append(
                session.declare_subscriber(wire.status_key(swarm, "*"), telemetry.on_status)
            )
            declared.append(
                session.liveliness().declare_subscriber(
                    wire.sim_ready_key(swarm), ReadyLine(swarm, scenario.count), history=True
                )
            )
            if getattr(args, "record", None) is not None:
                # Subscribed before any child starts: the recording misses nothing.
                recorder = make_recorder(session, args, scenario, config, network).start()
            secured = " (secured: TLS, passwords, access control)" if network.profile else ""
            print(
                f"cbfswarm launch: swarm '{swarm}', {scenario.count} agents, clock "
                f"{args.clock}; Zenoh endpoint {network.endpoint}{secured} "
                f"({network.attach_hint()})",
                flush=True,
            )
            if remote:
                example = " ".join(["cbfswarm", *commands[scenario.robot_ids[0]]])
                print(
                    f"cbfswarm launch: waiting for {scenario.count} agents started elsewhere; "
                    f"their command lines are in {out / AGENT_COMMANDS}, e.g. {example}",
                    flush=True,
                )
            for child in children:
                if child.process is None:
                    child.start()
            write_pids(out, children)
            failure = _supervise(children, telemetry, scenario, config, args, out)
    except KeyboardInterrupt:
        interrupted = True
    except _TimedOutError:
        timed_out = True
    finally:
        write_pids(out, children)  # also when interrupted while starting them
        # However the run stops (Ctrl-C, SIGTERM, --timeout, a child failing), the
        # simulator writes what it has first; the launcher writes the rest from it.
        if interrupted or timed_out or failure is not None:
            stop_simulator(children)
        written = written_since(out / "trajectory.npz", began_s) and written_since(
            out / "sim_report.json", began_s
        )
        stop_all(children)
        if recorder is not None:
            record_report = recorder.stop()
            if not args.quiet or record_report.error or record_report.dropped:
                print(f"cbfswarm launch: {record_report.summary()}", file=sys.stderr)
        for entity in declared:
            with contextlib.suppress(Exception):
                entity.undeclare()
        if session is not None:
            session.close()
        if previous_sigterm is not None:
            signal.signal(signal.SIGTERM, previous_sigterm)
    what = "terminated" if terminated else "interrupted"
    stopped = (
        what
        if interrupted and not hold
        else "timeout"
        if timed_out
        else "child_failed"
        if failure is not None
        else None
    )
    code = 0
    if written:
        code = write_results(
            args, out, children, telemetry, scenario, config, started, network, stopped
        )
    kept = f"outputs so far written to {out}" if written else "no outputs (the swarm never ran)"
    if interrupted and not hold:
        print(f"cbfswarm launch: {what}; {kept}; every process stopped", file=sys.stderr)
        return 128 + signal.SIGTERM if terminated else 130
    if timed_out:
        print(
            f"cbfswarm launch: timed out after {args.timeout} s; {kept}; every process stopped",
            file=sys.stderr,
        )
        return 1
    if failure is not None:
        print(f"cbfswarm launch: {failure}; {kept}; every process stopped", file=sys.stderr)
        return 1
    if interrupted:
        if not written:
            print(f"cbfswarm launch: held swarm stopped; {kept}", file=sys.stderr)
            return 1
        print(f"cbfswarm launch: held swarm stopped; outputs written to {out}", file=sys.stderr)
    return code


def _supervise(
    children: list[ChildProcess],
    telemetry: Telemetry,
    scenario: Any,
    config: Any,
    args: argparse.Namespace,
    out: Path,
) -> str | None:
    """Wait for the simulator to finish; return a failure message if a child dies first
    (with ``--restart-agents``, a dead agent is started again instead, up to
    ``MAX_RESTARTS`` times)."""
    simulator = next(c for c in children if c.name == "simulator")
    started = time.monotonic()
    update, close = progress_bar(scenario.count, "robots at goal", args.quiet, unit="robot")
    last_rss = 0.0
    deadline = None if args.timeout is None else time.monotonic() + args.timeout
    try:
        while True:
            code = simulator.poll()
            if code is not None:
                return (
                    None
                    if code == 0
                    else f"the simulator exited with status {code}:\n{simulator.log_tail()}"
                )
            for child in children:
                if child is simulator:
                    continue
                code = child.poll()
                is_agent = child.name.startswith("agent-")
                if (
                    code is not None
                    and is_agent
                    and getattr(args, "restart_agents", False)
                    and child.restarts < MAX_RESTARTS
                ):
                    child.restarts += 1
                    print(
                        f"cbfswarm launch: {child.name} (pid {child.pid}) exited with status "
                        f"{code}; restarting it ({child.restarts}/{MAX_RESTARTS})",
                        file=sys.stderr,
                        flush=True,
                    )
                    child.start()
                    write_pids(out, children)
                    continue
                if code is not None and (code != 0 or is_agent):
                    return (
                        f"{child.name} (pid {child.pid}) exited with status {code}:\n"
                        f"{child.log_tail()}"
                    )
            if deadline is not None and time.monotonic() > deadline:
                raise _TimedOutError
            if time.monotonic() - last_rss > 1.0:
                for child in children:
                    child.sample_rss()
                last_rss = time.monotonic()
                write_progress(out, telemetry, config.goal_tolerance_m, started)
            if update is not None:
                update(robots_at_goal(telemetry, config.goal_tolerance_m))
            time.sleep(0.1)
    finally:
        for child in children:
            child.sample_rss()
        close()
