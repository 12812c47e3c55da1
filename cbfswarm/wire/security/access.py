"""The router's access-control rules: default deny, one identity per role.

Rules (default deny, swarm ``S``):

==================  =========================================================
who                 may put (router ingress)
==================  =========================================================
coordinator         ``cbfswarm/S/*/goal``, ``cbfswarm/S/*/safe_velocity``
simulator           ``cbfswarm/S/*/pose``, ``cbfswarm/S/sim/tick``, ``cbfswarm/S/sim/cell/**``
agent of robot R    ``cbfswarm/S/R/{wheels,goal_ack,status,desired,shares}`` and the
                    liveliness token ``cbfswarm/S/R/alive``
every role          subscribe (and liveliness-subscribe/query) to ``cbfswarm/S/**``
==================  =========================================================

Everything else (deletes, queries, queryables, keys outside the swarm, wildcard puts
that are not inside an allowed key expression) is denied.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from cbfswarm import wire
from cbfswarm.wire.security.roles import COORDINATOR, SIMULATOR, agent_user, check_robots

__all__ = ["access_control"]


def access_control(swarm: str, robots: Sequence[str]) -> dict[str, Any]:
    """The router's ``access_control`` section: default deny, one identity per role.

    A subject matches a client only if its user name *and* its certificate's common name
    are the role's, over TLS.
    """
    swarm = wire.validate_id("swarm", swarm)
    robots = check_robots(robots)
    prefix = f"{wire.KEY_PREFIX}/{swarm}"
    users = [COORDINATOR, SIMULATOR, *(agent_user(r) for r in robots)]
    rules: list[dict[str, Any]] = [
        {
            "id": "subscribe",
            "messages": [
                "declare_subscriber",
                "declare_liveliness_subscriber",
                "liveliness_query",
            ],
            "flows": ["ingress", "egress"],
            "permission": "allow",
            "key_exprs": [f"{prefix}/**"],
        },
        {
            # What the router forwards to a client (it only forwards what passed ingress).
            "id": "deliver",
            "messages": ["put", "liveliness_token"],
            "flows": ["egress"],
            "permission": "allow",
            "key_exprs": [f"{prefix}/**"],
        },
        {
            "id": "publish-coordinator",
            "messages": ["put"],
            "flows": ["ingress"],
            "permission": "allow",
            "key_exprs": [
                wire.goal_key(swarm, "*"),
                wire.safe_velocity_key(swarm, "*"),
            ],
        },
        {
            "id": "publish-simulator",
            "messages": ["put"],
            "flows": ["ingress"],
            "permission": "allow",
            "key_exprs": [
                wire.pose_key(swarm, "*"),
                wire.sim_tick_key(swarm),
                # Grid-cell frames (--cell-frames): cbfswarm/S/sim/cell/<L_mm>/<i>/<j>.
                f"{wire.KEY_PREFIX}/{swarm}/{wire.SIM_NAMESPACE}/cell/**",
            ],
        },
    ]
    policies: list[dict[str, Any]] = [
        {"id": "everyone-reads", "rules": ["subscribe", "deliver"], "subjects": users},
        {"id": "coordinator", "rules": ["publish-coordinator"], "subjects": [COORDINATOR]},
        {"id": "simulator", "rules": ["publish-simulator"], "subjects": [SIMULATOR]},
    ]
    for robot in robots:
        rules.append(
            {
                "id": f"publish-{robot}",
                "messages": ["put"],
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": [
                    wire.wheels_key(swarm, robot),
                    wire.goal_ack_key(swarm, robot),
                    wire.status_key(swarm, robot),
                    wire.desired_key(swarm, robot),
                    wire.shares_key(swarm, robot),
                ],
            }
        )
        rules.append(
            {
                "id": f"alive-{robot}",
                "messages": ["liveliness_token"],
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": [wire.alive_key(swarm, robot)],
            }
        )
        policies.append(
            {
                "id": agent_user(robot),
                "rules": [f"publish-{robot}", f"alive-{robot}"],
                "subjects": [agent_user(robot)],
            }
        )
    subjects = [
        {
            "id": user,
            "usernames": [user],
            "cert_common_names": [user],
            "link_protocols": ["tls"],
        }
        for user in users
    ]
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }
