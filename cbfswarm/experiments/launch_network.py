"""How a launched swarm's processes reach each other: the :class:`Network` of
``cbfswarm launch`` (:mod:`cbfswarm.experiments.launch`), from its flags.

``mesh`` (default)
    The launcher's session listens on a free 127.0.0.1 port and every child connects to
    it (and listens itself, so that the peers form a mesh).
``router`` (``--topology router``)
    The launcher's session is a router on that port; every child is its client.
``external`` (``--router ENDPOINT``)
    Someone else's router (``cbfswarm router`` on a base station): the launcher and
    every child are its clients.
``secured`` (``--secure``, ``--profile DIR``)
    A secured profile (TLS, passwords, access control; :mod:`cbfswarm.wire.security`):
    every process is a client of the profile's router with its own role's config.
    ``--secure`` generates a throw-away profile in a temporary folder (removed at the
    end) and runs its router as one more child; ``--profile`` uses an existing one whose
    router runs elsewhere (``cbfswarm security router``).
"""

from __future__ import annotations

import argparse
import contextlib
import shutil
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cbfswarm.errors import CbfSwarmError
from cbfswarm.wire.session import free_tcp_port, open_session

__all__ = ["Network", "network_for"]


@dataclass(frozen=True)
class Network:
    """How the launcher and its children reach each other (see the module doc).

    Attributes:
        kind: ``mesh``, ``router`` (the launcher routes), ``external`` (someone else's
            router at ``endpoint``) or ``secured`` (the clients of ``profile``'s router).
        endpoint: What the children connect to (for ``secured``: the profile's).
        profile: The secured profile, for ``secured``.
        own_router: ``secured`` only: the launcher runs the profile's router as a child.
    """

    kind: str
    endpoint: str
    profile: Any = None
    own_router: bool = False

    def flags(self, role: str) -> list[str]:
        """The Zenoh flags of a child of ``role`` (``simulator``, ``coordinator`` or a
        robot id)."""
        if self.profile is not None:
            return ["--zenoh-config", str(self.config_of(role))]
        if self.kind == "mesh":
            return ["--connect", self.endpoint]
        return ["--connect", self.endpoint, "--mode", "client"]

    def config_of(self, role: str) -> Path:
        profile = self.profile
        assert profile is not None
        if role == "simulator":
            return Path(profile.simulator_config)
        if role == "coordinator":
            return Path(profile.coordinator_config)
        return Path(profile.agent_config(role))

    def open_launcher_session(self, lease_ms: int | None) -> Any:
        """The launcher's own session (telemetry; for mesh and router, the hub)."""
        if self.profile is not None:
            # Reading statuses is every role's right; the coordinator's is the operator's.
            return open_session((), (), self.profile.coordinator_config, lease_ms)
        if self.kind == "external":
            return open_session([], [self.endpoint], None, lease_ms, "client")
        mode = "router" if self.kind == "router" else "peer"
        return open_session([self.endpoint], (), None, lease_ms, mode)

    def attach_hint(self) -> str:
        if self.profile is not None:
            return f"attach with --zenoh-config {self.profile.coordinator_config}"
        if self.kind == "mesh":
            return f"attach with --connect {self.endpoint}"
        return f"attach with --connect {self.endpoint} --mode client"


@contextlib.contextmanager
def network_for(args: argparse.Namespace, swarm: str, robots: tuple[str, ...]) -> Iterator[Network]:
    """The :class:`Network` the flags ask for; a ``--secure`` profile's folder is removed
    afterwards."""
    from cbfswarm.wire.security import init_profile, load_profile

    if getattr(args, "secure", False):
        folder = Path(tempfile.mkdtemp(prefix="cbfswarm-secure-"))
        try:
            endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
            profile = init_profile(folder, robots, swarm=swarm, endpoint=endpoint, days=1)
            yield Network("secured", endpoint, profile, own_router=True)
        finally:
            shutil.rmtree(folder, ignore_errors=True)
        return
    profile_dir = getattr(args, "profile", None)
    if profile_dir is not None:
        # Absolute: the agents' command lines (agent_commands.json) name their files.
        profile = load_profile(Path(profile_dir).resolve())
        if profile.swarm != swarm:
            raise CbfSwarmError(
                f"--profile {profile_dir} is for swarm {profile.swarm!r}, not {swarm!r}"
            )
        missing = [robot for robot in robots if robot not in profile.robots]
        if missing:
            raise CbfSwarmError(
                f"--profile {profile_dir} has no identity for {', '.join(missing)}: run "
                "`cbfswarm security init` with every robot"
            )
        yield Network("secured", profile.endpoint, profile)
        return
    router = getattr(args, "router", None)
    if router is not None:
        yield Network("external", router)
        return
    kind = "router" if getattr(args, "topology", None) == "router" else "mesh"
    yield Network(kind, f"tcp/127.0.0.1:{free_tcp_port()}")
