"""A process on another host of the namespace bed that tries to command a secured swarm.

Run inside the bed (``python -m tests.support.netbed_probe --profile DIR``, from the
repository root, in the intruder's namespace); prints one JSON object:

- ``refused``: for each way in without the swarm's credentials (plain TCP, TLS with
  only the public CA, another CA's certificate and password), ``true`` when the router
  refused the session (so nothing could be published through it);
- ``forged_delivered``: payloads a *compromised robot* (r1's own credentials) put on r0's
  wheels and goal keys (and wildcards over every robot) that an observer received:
  must be empty;
- ``control``: the positive controls through the same router, from the same host: the
  coordinator's credentials put a goal, r0's own put r0's wheels; ``true`` when the
  observer received them.

Every "not delivered" is checked against a barrier (docs in tests/wire/test_security.py):
after its forged puts, the compromised session puts on a key it owns and the probe waits
for that; the router forwards one link's messages in order. Payloads are not valid
messages: if the rules failed, the agents and the simulator would drop them as bad input,
so the live swarm is never steered by this probe.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from cbfswarm import wire
from cbfswarm.errors import SessionError
from cbfswarm.wire.security import init_profile, load_profile
from cbfswarm.wire.session import open_session

WAIT_S = 30.0


class Seen:
    """Payloads an observer session received, by key."""

    def __init__(self) -> None:
        self.items: list[tuple[str, bytes]] = []
        self.cond = threading.Condition()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.cond:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))
            self.cond.notify_all()

    def has(self, key: str, payload: bytes) -> bool:
        with self.cond:
            return (key, payload) in self.items


def put_until_seen(session: zenoh.Session, key: str, payload: bytes, seen: Seen) -> bool:
    deadline = time.monotonic() + WAIT_S
    while not seen.has(key, payload):
        if time.monotonic() > deadline:
            return False
        session.put(key, payload)
        time.sleep(0.1)
    return True


def json5(path: Path) -> dict[str, Any]:
    text = "\n".join(line for line in path.read_text().splitlines() if not line.startswith("//"))
    return dict(json.loads(text))


def refused(config: dict[str, Any] | None, connect: str | None, scratch: Path) -> bool:
    """Whether the router refuses a session with ``config`` (or a plain client of
    ``connect``)."""
    try:
        if config is None:
            session = open_session([], [connect or ""], mode="client")
        else:
            path = scratch / f"attempt-{time.monotonic_ns()}.json5"
            path.write_text(json.dumps(config))
            session = open_session((), (), path)
    except SessionError:
        return True
    session.close()
    return False


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--profile", type=Path, required=True)
    args = parser.parse_args()
    profile = load_profile(args.profile)
    swarm = profile.swarm
    result: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as scratch_dir:
        scratch = Path(scratch_dir)
        # ---- without the swarm's credentials
        plain = profile.endpoint.replace("tls/", "tcp/")
        ca_only = json5(profile.agent_config("r1"))
        tls = ca_only["transport"]["link"]["tls"]
        del tls["connect_certificate_base64"], tls["connect_private_key_base64"]
        tls["enable_mtls"] = False
        del ca_only["transport"]["auth"]
        foreign = init_profile(
            scratch / "foreign", profile.robots, swarm=swarm, endpoint=profile.endpoint
        )
        other_ca = json5(foreign.agent_config("r1"))
        # It trusts the swarm's router (public CA) but presents its own key and password.
        other_ca["transport"]["link"]["tls"]["root_ca_certificate_base64"] = json5(
            profile.agent_config("r1")
        )["transport"]["link"]["tls"]["root_ca_certificate_base64"]
        result["refused"] = {
            "plain TCP": refused(None, plain, scratch),
            "TLS with only the public CA": refused(ca_only, None, scratch),
            "certificate and password of another CA": refused(other_ca, None, scratch),
        }
        # ---- a compromised robot, and the positive controls
        observer = open_session((), (), profile.simulator_config)
        compromised = open_session((), (), profile.agent_config("r1"))
        coordinator = open_session((), (), profile.coordinator_config)
        owner = open_session((), (), profile.agent_config("r0"))
        try:
            seen = Seen()
            subscriber = observer.declare_subscriber(f"{wire.KEY_PREFIX}/{swarm}/**", seen)
            barrier_key = wire.desired_key(swarm, "r1")  # r1's own; unused by this swarm
            ready = put_until_seen(compromised, barrier_key, b"probe-ready", seen)
            forged = {
                wire.wheels_key(swarm, "r0"): b"probe-forged-wheels",
                wire.goal_key(swarm, "r0"): b"probe-forged-goal",
                wire.wheels_key(swarm, "*"): b"probe-forged-wild-wheels",
                wire.goal_key(swarm, "*"): b"probe-forged-wild-goal",
            }
            for key, payload in forged.items():
                compromised.put(key, payload)
            barrier = put_until_seen(compromised, barrier_key, b"probe-barrier", seen)
            with seen.cond:
                delivered = sorted(
                    p.decode() for _, p in seen.items if p.startswith(b"probe-forged")
                )
            result["compromised_robot"] = {"ready": ready, "barrier": barrier}
            result["forged_delivered"] = delivered
            result["control"] = {
                "coordinator puts a goal": put_until_seen(
                    coordinator, wire.goal_key(swarm, "probe"), b"probe-control-goal", seen
                ),
                "r0 puts its own wheels": put_until_seen(
                    owner, wire.wheels_key(swarm, "r0"), b"probe-control-wheels", seen
                ),
            }
            subscriber.undeclare()
        finally:
            for session in (owner, coordinator, compromised, observer):
                session.close()
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
