"""Secured Zenoh profile: TLS, user/password authentication and access control.

Being split into modules; for now everything is in :mod:`.profile`.
"""

from cbfswarm.wire.security.profile import (
    COORDINATOR,
    DEFAULT_ENDPOINT,
    DEFAULT_HOSTS,
    SIMULATOR,
    SecurityProfile,
    access_control,
    agent_user,
    init_profile,
    load_profile,
    run_router,
)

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
