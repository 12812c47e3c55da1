"""Wheel drivers: where an agent's wheel commands go.

A small interface, in the spirit of upkie's backends: the simulator driver publishes the
command for the simulator process; a Duckiebot driver (hardware extra) sends duty cycles
to the robot. Every driver can be told to stop, which commands zero wheels.
"""

from __future__ import annotations

import abc
import time

import zenoh

from cbfswarm import protocol
from cbfswarm.faults import FaultInjector

__all__ = ["SimWheelDriver", "WheelDriver"]


class WheelDriver(abc.ABC):
    """Sends one robot's wheel commands to wherever the wheels are."""

    def __init__(self, robot: str) -> None:
        self.robot = protocol.validate_id("robot", robot)
        self.sent = 0
        """Commands sent so far."""

    @abc.abstractmethod
    def send(self, command: protocol.WheelCommand) -> None:
        """Deliver ``command`` (duty cycles in [-1, 1], and v / omega or vx / vy)."""

    def stop(self) -> None:
        """Command zero wheels (used on shutdown and whenever the robot must brake)."""
        self.send(
            protocol.WheelCommand(
                robot=self.robot,
                stamp_s=time.time(),
                left=0.0,
                right=0.0,
                v_mps=0.0,
                omega_radps=0.0,
                vx_mps=0.0,
                vy_mps=0.0,
            )
        )

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release resources (the default driver holds none)."""

    @property
    def last_error(self) -> str | None:
        """The driver's latest problem reaching the wheels (e.g. robot unreachable), or
        ``None``; reported in the agent's status."""
        return None


class SimWheelDriver(WheelDriver):
    """Publishes wheel commands on ``cbfswarm/<swarm>/<robot>/wheels`` for the simulator."""

    def __init__(
        self,
        session: zenoh.Session,
        swarm: str,
        robot: str,
        faults: FaultInjector | None = None,
    ) -> None:
        """
        Args:
            session: Open Zenoh session (the caller owns it).
            swarm: Swarm id.
            robot: This robot's id.
            faults: Optional fault injector the commands go through (testing).
        """
        super().__init__(robot)
        self._faults = faults
        # Block rather than drop under load: a lost command stalls a lockstep tick.
        self._publisher = session.declare_publisher(
            protocol.wheels_key(swarm, robot), congestion_control=zenoh.CongestionControl.BLOCK
        )

    def send(self, command: protocol.WheelCommand) -> None:
        payload = command.encode()
        if self._faults is None:
            self._publisher.put(payload)
        else:
            self._faults.put(lambda: self._publisher.put(payload))
        self.sent += 1

    def close(self) -> None:
        self._publisher.undeclare()
