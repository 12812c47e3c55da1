"""The simulator's wheel driver: publishes each command for the simulator process."""

from __future__ import annotations

import time

import zenoh

from cbfswarm import wire
from cbfswarm.agent.mapper import WheelCalibration
from cbfswarm.agent.runtime.drivers.base import DriveCommand, WheelDriver
from cbfswarm.wire.faults import FaultConfig, FaultInjector

__all__ = ["SimWheelDriver"]


class SimWheelDriver(WheelDriver):
    """Publishes :class:`~cbfswarm.wire.WheelCommand` on ``cbfswarm/<swarm>/<robot>/wheels``.

    Args:
        session: Open Zenoh session (the caller owns it).
        swarm: Swarm id.
        robot: This robot's id.
        faults: Faults injected into the commands it publishes (testing), or ``None``.
        calibration: Wheel calibration for the duty cycles the message carries.
    """

    def __init__(
        self,
        session: zenoh.Session,
        swarm: str,
        robot: str,
        faults: FaultConfig | None = None,
        calibration: WheelCalibration | None = None,
    ) -> None:
        super().__init__(robot, calibration)
        self._faults = None if faults is None else FaultInjector(faults)
        # Block rather than drop under load: a lost command stalls a lockstep tick.
        self._publisher = session.declare_publisher(
            wire.wheels_key(swarm, robot), congestion_control=zenoh.CongestionControl.BLOCK
        )

    def send(self, command: DriveCommand) -> None:
        left, right = self.duty_cycles(command.v_mps, command.omega_radps)
        planar = command.velocity_in_world_mps
        payload = wire.WheelCommand(
            robot=self.robot,
            stamp_s=time.time(),
            left=left,
            right=right,
            v_mps=command.v_mps,
            omega_radps=command.omega_radps,
            tick=command.tick,
            vx_mps=None if planar is None else planar[0],
            vy_mps=None if planar is None else planar[1],
            pose_stamp_s=command.pose_stamp_s,
            valid_until_s=command.valid_until_s,
        ).encode()
        if self._faults is None:
            self._publisher.put(payload)
        else:
            self._faults.put(lambda: self._publisher.put(payload))
        self.sent += 1
        self.last_duty = (left, right)

    def close(self) -> None:
        self._publisher.undeclare()
        if self._faults is not None:
            self._faults.close()
