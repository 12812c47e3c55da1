"""The agent process side: one robot's control loop over Zenoh and its I/O.

The filter math lives one folder up (:mod:`cbfswarm.agent`: rows, 2-D QP, shares,
certificate, staleness, deadlock rule, mapper, the control step) and imports nothing
from here or from Zenoh; this package feeds it poses and goals and sends its commands:
:mod:`.agent` (the :class:`Agent` loop), :mod:`.goals` (goal intake), :mod:`.intake`
(poses, liveliness and the trust in each neighbour), :mod:`.pose_sources`,
:mod:`.share_link`, :mod:`.central_client`, :mod:`.status`, :mod:`.options`,
:mod:`.bad_input` and the wheel :mod:`.drivers`.
"""

from cbfswarm.agent.runtime.agent import Agent, receiver_limits
from cbfswarm.agent.runtime.options import AgentOptions, AgentReport

__all__ = ["Agent", "AgentOptions", "AgentReport", "receiver_limits"]
