"""Secured Zenoh profile: TLS, user/password authentication and access control.

``cbfswarm security init --out DIR --robots r0,r1`` writes one Zenoh JSON5 config per
role, which every cbfswarm process takes with ``--zenoh-config``:

- ``router.json5``: the enforcement point, run with ``cbfswarm security router``. It
  listens on TLS only, requires mutual TLS (a client certificate signed by the
  profile's CA) *and* a user name and password from ``credentials.txt``, and applies the
  access-control rules of :mod:`.access` to every message it receives from a client.
- ``coordinator.json5``, ``simulator.json5``, ``agent-<robot>.json5``: Zenoh *clients*
  of the router, each with its own certificate, private key and password embedded
  (base64), verifying the router's certificate against the CA and its name.

Design (why a router): Zenoh applies access control in the node that receives or
forwards a message, against the identity of the link it came on; a user name is only
known to the side that *accepted* the connection. With clients that only ever connect
to one router, every message between two processes crosses the router, which knows who
sent it (user name and certificate common name, both required to match), and drops what
that role may not publish. Clients do not listen, so nobody can bypass the router by
connecting to a robot directly. Measured with eclipse-zenoh 1.10.2: the Python package
runs a router (``mode: "router"``) with TLS, mTLS, ``usrpwd`` and ACL.

The rules (:mod:`.access`): default deny; each role may put only on its own keys,
every role may subscribe to the swarm's. The CA private key is never written to disk:
to add a robot or rotate keys, run ``init`` again (``--force``) and redistribute every
config.

Modules: :mod:`.roles` (role names, user names, argument checks), :mod:`.access` (the
router's rules), :mod:`.authority` (the in-memory CA), :mod:`.profile` (the files
``init`` writes and ``load_profile`` reads), :mod:`.router` (running the router). This
package re-exports their public API.
"""

from cbfswarm.wire.security.access import access_control
from cbfswarm.wire.security.profile import (
    DEFAULT_ENDPOINT,
    DEFAULT_HOSTS,
    SecurityProfile,
    init_profile,
    load_profile,
)
from cbfswarm.wire.security.roles import COORDINATOR, SIMULATOR, agent_user
from cbfswarm.wire.security.router import run_router

__all__ = [
    "COORDINATOR",
    "DEFAULT_ENDPOINT",
    "DEFAULT_HOSTS",
    "SIMULATOR",
    "SecurityProfile",
    "access_control",
    "agent_user",
    "init_profile",
    "load_profile",
    "run_router",
]
