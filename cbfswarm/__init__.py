"""cbfswarm: control-barrier-function safety layer for robot swarms.

The public API: the two filters, their results, the commander and mapper, and the
in-process simulator. Everything raised on purpose derives from :class:`CbfSwarmError`.
"""

from cbfswarm.agent.controller import PController, PDController
from cbfswarm.agent.deadlock import DeadlockConfig, DeadlockResolver
from cbfswarm.agent.local_cbf import BatchLocalResult, LocalFilter, LocalFilterResult
from cbfswarm.agent.mapper import (
    MapperConfig,
    UnicycleCommand,
    WheelCalibration,
    WheelCommand,
    algorithm1,
    near_identity,
    unicycle_to_wheels,
)
from cbfswarm.cbf import ClassK, FilterParams, FilterStatus, no_bind_radius_m, safe_sensing_radius_m
from cbfswarm.errors import (
    CbfSwarmError,
    ConfigError,
    DecodeError,
    InvalidParameterError,
    InvalidStateError,
    ProtocolError,
    SolverError,
)
from cbfswarm.sim.runner import RunMetrics, SimConfig, SimResult, simulate
from cbfswarm.sim.scenarios import Scenario, build_scenario, circle_swap, load_scenario_file
from cbfswarm.sim.trajectory import Trajectory

__version__ = "0.1.0"

_LAZY = {
    "CentralFilter": "cbfswarm.coordinator.central_cbf",
    "CentralFilterResult": "cbfswarm.coordinator.central_cbf",
}


def __getattr__(name: str) -> object:
    # The centralized filter pulls in proxsuite; agent processes never need it, and
    # every MiB of an agent's memory counts on a robot.
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'cbfswarm' has no attribute {name!r}")

__all__ = [
    "BatchLocalResult",
    "CbfSwarmError",
    "CentralFilter",
    "CentralFilterResult",
    "ClassK",
    "ConfigError",
    "DeadlockConfig",
    "DeadlockResolver",
    "DecodeError",
    "FilterParams",
    "FilterStatus",
    "InvalidParameterError",
    "InvalidStateError",
    "LocalFilter",
    "LocalFilterResult",
    "MapperConfig",
    "PController",
    "PDController",
    "ProtocolError",
    "RunMetrics",
    "Scenario",
    "SimConfig",
    "SimResult",
    "SolverError",
    "Trajectory",
    "UnicycleCommand",
    "WheelCalibration",
    "WheelCommand",
    "__version__",
    "algorithm1",
    "build_scenario",
    "circle_swap",
    "load_scenario_file",
    "near_identity",
    "no_bind_radius_m",
    "safe_sensing_radius_m",
    "simulate",
    "unicycle_to_wheels",
]
