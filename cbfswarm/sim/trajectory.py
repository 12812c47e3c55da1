"""A recorded run: every robot's pose, desired and safe command at every step."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["Trajectory"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Trajectory:
    """Full record of a run with T steps and N robots.

    Attributes:
        times_s: (T + 1,) time of each recorded state (s).
        positions: (T + 1, N, 2) positions in the world frame (m).
        headings_rad: (T + 1, N) headings (rad); constant for single-integrator robots.
        desired: (T, N, 2) desired velocities from the commander (m/s).
        safe: (T, N, 2) velocities after the filter (m/s).
        goals: (N, 2) goal positions (m).
        robot_ids: N robot names.
        safety_distance_m: Ds of the run (m).
        config: The run's settings (JSON-serializable).
    """

    times_s: FloatArray
    positions: FloatArray
    headings_rad: FloatArray
    desired: FloatArray
    safe: FloatArray
    goals: FloatArray
    robot_ids: tuple[str, ...]
    safety_distance_m: float
    config: dict[str, Any]

    @property
    def steps(self) -> int:
        """Number of control steps T."""
        return len(self.desired)

    def min_pair_distance_per_step(self) -> FloatArray:
        """(T + 1,) smallest centre-to-centre distance at each recorded state (m)."""
        count = self.positions.shape[1]
        if count < 2:
            return np.full(len(self.times_s), np.inf)
        first, second = np.triu_indices(count, k=1)
        gaps = self.positions[:, first] - self.positions[:, second]
        return np.sqrt(np.einsum("tpk,tpk->tp", gaps, gaps)).min(axis=1)

    def save(self, path: str | Path) -> None:
        """Write the trajectory as a compressed ``.npz``."""
        np.savez_compressed(
            path,
            times_s=self.times_s,
            positions=self.positions,
            headings_rad=self.headings_rad,
            desired=self.desired,
            safe=self.safe,
            goals=self.goals,
            robot_ids=np.array(self.robot_ids),
            safety_distance_m=np.float64(self.safety_distance_m),
            config=np.array(json.dumps(self.config)),
        )

    @classmethod
    def load(cls, path: str | Path) -> Trajectory:
        """Read a trajectory written by :meth:`save`."""
        with np.load(path, allow_pickle=False) as data:
            return cls(
                times_s=data["times_s"],
                positions=data["positions"],
                headings_rad=data["headings_rad"],
                desired=data["desired"],
                safe=data["safe"],
                goals=data["goals"],
                robot_ids=tuple(str(r) for r in data["robot_ids"]),
                safety_distance_m=float(data["safety_distance_m"]),
                config=json.loads(str(data["config"])),
            )
