"""Wheel drivers behind one interface (:class:`~.base.WheelDriver`)."""

from cbfswarm.agent.runtime.drivers.base import STOP, DriveCommand, WheelDriver

__all__ = ["STOP", "DriveCommand", "WheelDriver"]
