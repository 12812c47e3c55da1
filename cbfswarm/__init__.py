"""cbfswarm: control-barrier-function safety layer for robot swarms.

The public API: the two filters and their results, the commander and mapper, the swarm
configuration and the in-process simulator. Everything raised on purpose derives from
:class:`CbfSwarmError`.

Names are loaded on first use (PEP 562), so ``import cbfswarm.agent.runtime`` in an
agent process does not pull in the simulator, the centralized QP solver or the plots.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

__version__ = "0.2.0"

_EXPORTS = {
    "AdaptiveBatchResult": "cbfswarm.agent.adaptive_batch",
    "AdaptiveLocalFilter": "cbfswarm.agent.adaptive_batch",
    "AgentShares": "cbfswarm.agent.shares",
    "ShareConfig": "cbfswarm.agent.shares",
    "PController": "cbfswarm.agent.controller",
    "PDController": "cbfswarm.agent.controller",
    "DeadlockConfig": "cbfswarm.agent.deadlock",
    "DeadlockResolver": "cbfswarm.agent.deadlock",
    "BatchLocalResult": "cbfswarm.agent.local_cbf",
    "LocalFilter": "cbfswarm.agent.local_cbf",
    "LocalFilterResult": "cbfswarm.agent.local_cbf",
    "RobotRows": "cbfswarm.agent.rows",
    "RowTerms": "cbfswarm.agent.rows",
    "DutyCycles": "cbfswarm.agent.mapper",
    "UnicycleCommand": "cbfswarm.agent.mapper",
    "WheelCalibration": "cbfswarm.agent.mapper",
    "algorithm1": "cbfswarm.agent.mapper",
    "near_identity": "cbfswarm.agent.mapper",
    "unicycle_to_wheels": "cbfswarm.agent.mapper",
    "ClassK": "cbfswarm.cbf",
    "FilterParams": "cbfswarm.cbf",
    "FilterStatus": "cbfswarm.cbf",
    "SpeedLimit": "cbfswarm.cbf",
    "no_bind_radius_m": "cbfswarm.cbf",
    "safe_sensing_radius_m": "cbfswarm.cbf",
    "MapperConfig": "cbfswarm.config",
    "SwarmConfig": "cbfswarm.config",
    "CentralFilter": "cbfswarm.coordinator.central_cbf",
    "CentralFilterResult": "cbfswarm.coordinator.central_cbf",
    "CbfSwarmError": "cbfswarm.errors",
    "ConfigError": "cbfswarm.errors",
    "DecodeError": "cbfswarm.errors",
    "InvalidParameterError": "cbfswarm.errors",
    "InvalidStateError": "cbfswarm.errors",
    "ProtocolError": "cbfswarm.errors",
    "SessionError": "cbfswarm.errors",
    "SolverError": "cbfswarm.errors",
    "RunMetrics": "cbfswarm.sim.runner",
    "SimConfig": "cbfswarm.sim.runner",
    "SimResult": "cbfswarm.sim.runner",
    "simulate": "cbfswarm.sim.runner",
    "Scenario": "cbfswarm.sim.scenarios",
    "build_scenario": "cbfswarm.sim.scenarios",
    "circle_swap": "cbfswarm.sim.scenarios",
    "load_scenario_file": "cbfswarm.sim.scenarios",
    "Trajectory": "cbfswarm.sim.trajectory",
}

__all__ = [
    "AdaptiveBatchResult",
    "AdaptiveLocalFilter",
    "AgentShares",
    "BatchLocalResult",
    "CbfSwarmError",
    "CentralFilter",
    "CentralFilterResult",
    "ClassK",
    "ConfigError",
    "DeadlockConfig",
    "DeadlockResolver",
    "DecodeError",
    "DutyCycles",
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
    "RobotRows",
    "RowTerms",
    "RunMetrics",
    "Scenario",
    "SessionError",
    "ShareConfig",
    "SimConfig",
    "SimResult",
    "SolverError",
    "SpeedLimit",
    "SwarmConfig",
    "Trajectory",
    "UnicycleCommand",
    "WheelCalibration",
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


def __getattr__(name: str) -> object:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'cbfswarm' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return __all__


if TYPE_CHECKING:  # what type checkers and IDEs see
    from cbfswarm.agent.adaptive_batch import AdaptiveBatchResult, AdaptiveLocalFilter
    from cbfswarm.agent.controller import PController, PDController
    from cbfswarm.agent.deadlock import DeadlockConfig, DeadlockResolver
    from cbfswarm.agent.local_cbf import BatchLocalResult, LocalFilter, LocalFilterResult
    from cbfswarm.agent.mapper import (
        DutyCycles,
        UnicycleCommand,
        WheelCalibration,
        algorithm1,
        near_identity,
        unicycle_to_wheels,
    )
    from cbfswarm.agent.shares import AgentShares, ShareConfig
    from cbfswarm.cbf import (
        ClassK,
        FilterParams,
        FilterStatus,
        SpeedLimit,
        no_bind_radius_m,
        safe_sensing_radius_m,
    )
    from cbfswarm.config import MapperConfig, SwarmConfig
    from cbfswarm.coordinator.central_cbf import CentralFilter, CentralFilterResult
    from cbfswarm.errors import (
        CbfSwarmError,
        ConfigError,
        DecodeError,
        InvalidParameterError,
        InvalidStateError,
        ProtocolError,
        SessionError,
        SolverError,
    )
    from cbfswarm.sim.runner import RunMetrics, SimConfig, SimResult, simulate
    from cbfswarm.sim.scenarios import Scenario, build_scenario, circle_swap, load_scenario_file
    from cbfswarm.sim.trajectory import Trajectory
