"""Motion-capture relay: rigid bodies from a mocap rig -> one ``Pose`` per robot over Zenoh.

``cbfswarm mocap`` connects to a motion-capture system through the ``motioncapture``
package (libmotioncapture's Python bindings: ``vicon``, ``optitrack``, ``qualisys``,
``vrpn`` and a ``mock`` rig in the PyPI wheel), maps each tracked rigid body to a robot id
with a bodies file, projects its 3-D pose to a planar pose ``(x, y, theta)`` in the arena
frame and publishes :class:`~cbfswarm.wire.Pose` (``source="mocap"``) on
``cbfswarm/<swarm>/<robot>/pose`` once per rig frame, i.e. at the rig's rate.

Frames
------
*Rig frame*: the mocap system's world frame, as ``motioncapture`` reports it (positions in
rig units, metres for libmotioncapture's backends; orientation a unit quaternion
``(w, x, y, z)`` rotating body axes into rig axes). *Arena frame*: the frame the swarm
works in (goals, the safety distance, agents' poses): z up, x and y on the floor. The
bodies file says how to get from one to the other:

1. ``units``: multiply rig positions by the unit's size in metres (``mm`` -> 0.001).
2. ``up_axis``: the rig's vertical axis. ``"z"`` keeps the axes; ``"y"`` (a Y-up rig, e.g.
   OptiTrack Motive's default) maps rig ``(x, y, z)`` to ``(x, -z, y)``, a proper rotation
   that puts the rig's up axis on z.
3. ``origin_m``, ``yaw_rad``: the arena origin in that (metric, z-up) rig frame, and the
   angle of the arena x axis counter-clockwise from the rig x axis about z. A point
   ``p`` maps to ``Rz(yaw)^T (p - origin)``.

The heading ``theta`` is the direction of the body's x axis projected on the floor,
``atan2`` of its arena y and x components (the ZYX-Euler yaw), plus the body's
``heading_offset_rad`` (how far the robot's forward direction is turned from the body's
x axis, counter-clockwise). It is undefined when the body's x axis is vertical; such a
sample is dropped and counted.

Bodies file (TOML)::

    frame = "world"              # Pose.frame on the wire [default: world]

    [arena]
    units = "m"                  # rig position unit: m, cm or mm [default: m]
    up_axis = "z"                # rig vertical axis: z or y [default: z]
    origin_m = [0.0, 0.0]        # arena origin in the rig floor plane, m [default: 0, 0]
    yaw_rad = 0.0                # arena x axis, CCW from the rig x axis, rad [default: 0]

    [[body]]
    name = "duckie01"            # rigid-body name as the rig streams it
    robot = "db1"                # cbfswarm robot id
    heading_offset_rad = 0.0     # robot forward vs body x axis, CCW, rad [default: 0]

Bodies the rig streams that are not in the file are ignored (counted); a configured body
missing from a frame is counted and nothing is published for it that frame (agents
see its pose age grow). Samples with a non-finite position or quaternion, a zero
quaternion or a vertical x axis are dropped (counted).
"""

from cbfswarm.coordinator.mocap.config import (
    DEFAULT_FRAME,
    UNITS_IN_M,
    ArenaFrame,
    BodyMapping,
    MocapConfig,
    load_mocap_config,
    parse_mocap_config,
)
from cbfswarm.coordinator.mocap.geometry import (
    PlanarPose,
    heading_from_quaternion,
    project_to_arena,
    wrap_angle,
)
from cbfswarm.coordinator.mocap.relay import MocapRelay, RelayCounters, Rig, relay_frames
from cbfswarm.coordinator.mocap.rig import (
    INSTALL_HINT,
    KNOWN_SYSTEMS,
    MocapUnavailableError,
    RigUnreachableError,
    check_mock_options,
    connect_rig,
    probe_rig,
)

__all__ = [
    "DEFAULT_FRAME",
    "INSTALL_HINT",
    "KNOWN_SYSTEMS",
    "UNITS_IN_M",
    "ArenaFrame",
    "BodyMapping",
    "MocapConfig",
    "MocapRelay",
    "MocapUnavailableError",
    "PlanarPose",
    "RelayCounters",
    "Rig",
    "RigUnreachableError",
    "check_mock_options",
    "connect_rig",
    "heading_from_quaternion",
    "load_mocap_config",
    "parse_mocap_config",
    "probe_rig",
    "project_to_arena",
    "relay_frames",
    "wrap_angle",
]
