"""Wheel drivers behind one interface (:class:`~cbfswarm.agent.drivers.base.WheelDriver`)."""

from cbfswarm.agent.drivers.base import STOP, DriveCommand, WheelDriver

__all__ = ["STOP", "DriveCommand", "WheelDriver"]
