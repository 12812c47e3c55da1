"""The ``hard`` mix of ``cbfswarm suite`` (issue 13's families) and the run verdict.

Case ``i`` of the hard suite with seed ``s`` is drawn from
``numpy.random.default_rng([s, 13, i])``; the five families have equal weights:

- ``grid_perm``: robots on a square grid of pitch 1.3-2.5 Ds, each sent to another grid
  point (a random permutation, mostly a derangement): dense crossings everywhere;
- ``random``: random starts 1.05 Ds apart and random goals only 1.6 Ds apart (parked
  robots can wall goals in);
- ``circle``: the circle swap with start noise 0 (exact symmetry), 1 mm or 1 cm;
- ``grid_circle``: a grid of pitch 1.3-2.5 Ds to a circle at least 1.25 Ds between
  neighbours, assigned by polar angle (a formation change).

N 2-48, gamma log-uniform in 0.1-3 1/s, dt uniform in 0.01-0.05 s, single integrators.
Budget: 30 s plus 8 times the longest straight trip at full speed.

Verdicts (:func:`verdict`): ``finished`` (every robot within tolerance before the
budget), ``stuck`` (not finished, and no robot moved :data:`STUCK_MOVE_M` in the last
:data:`STUCK_WINDOW_S`) or ``out_of_time`` (still moving). A run in which no robot has
moved :data:`STUCK_MOVE_M` for :data:`STUCK_STOP_S` is stopped early (the right-hand
rule's escalation needs about 10 s; stopping at 5 s declared runs stuck that were not).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Literal

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "HARD_KINDS",
    "STUCK_MOVE_M",
    "STUCK_STOP_S",
    "STUCK_WINDOW_S",
    "Verdict",
    "draw_hard_parameters",
    "grid_circle_points",
    "grid_permutation_points",
    "parked_permutation_points",
    "stuck_stopper",
    "verdict",
]

FloatArray = NDArray[np.float64]
Verdict = Literal["finished", "stuck", "out_of_time"]

HARD_KINDS = ("grid_perm", "random", "circle", "grid_circle", "parked_perm")
HARD_MAX_AGENTS = 48
GAMMA_RANGE_PER_S = (0.1, 3.0)
LOW_GAMMA_RANGE_PER_S = (0.1, 0.3)
"""``parked_perm``'s gains (1/s): a pair closes in at most as fast as ``gamma h`` allows."""
PARKED_SHARE = 1.0 / 3.0
"""``parked_perm``: the share of robots that start on their goals."""
DT_RANGE_S = (0.01, 0.05)
PITCH_RANGE_DS = (1.3, 2.5)
HARD_GOAL_SPACING_DS = 1.6
STUCK_MOVE_M = 1e-3
STUCK_WINDOW_S = 5.0
STUCK_STOP_S = 20.0


def draw_hard_parameters(rng: np.random.Generator) -> dict[str, float | int | str]:
    """Family, N, gamma and dt of one hard case (in this order from ``rng``)."""
    kind = HARD_KINDS[int(rng.integers(len(HARD_KINDS)))]
    agents = int(rng.integers(2, HARD_MAX_AGENTS + 1))
    low, high = GAMMA_RANGE_PER_S
    gamma = float(np.exp(rng.uniform(math.log(low), math.log(high))))
    dt = float(rng.uniform(*DT_RANGE_S))
    if kind == "parked_perm":
        agents = max(agents, 3)
        low, high = LOW_GAMMA_RANGE_PER_S
        gamma = float(np.exp(rng.uniform(math.log(low), math.log(high))))
    return {"kind": kind, "agents": agents, "gamma": round(gamma, 4), "dt": round(dt, 4)}


def _grid(rng: np.random.Generator, count: int, pitch_m: float) -> FloatArray:
    side = math.ceil(math.sqrt(count))
    cells = np.array([(k % side, k // side) for k in range(side * side)], dtype=float) * pitch_m
    cells -= cells.mean(axis=0)
    return cells[np.sort(rng.choice(len(cells), count, replace=False))]


def grid_permutation_points(
    rng: np.random.Generator, count: int, pitch_m: float
) -> tuple[FloatArray, FloatArray]:
    """Starts on a square grid of ``pitch_m`` and goals a random permutation of them
    (redrawn up to 90 % of the time while some robot keeps its own point)."""
    starts = _grid(rng, count, pitch_m)
    perm = rng.permutation(count)
    while count > 1 and np.any(perm == np.arange(count)) and rng.uniform() < 0.9:
        perm = rng.permutation(count)
    return starts, starts[perm]


def parked_permutation_points(
    rng: np.random.Generator, count: int, pitch_m: float
) -> tuple[FloatArray, FloatArray]:
    """Starts on a square grid of ``pitch_m``; :data:`PARKED_SHARE` of the robots (at
    least one) keep their point, the others go to one another's points (a derangement
    of them: none keeps its own)."""
    starts = _grid(rng, count, pitch_m)
    parked = max(1, round(PARKED_SHARE * count))
    moving = np.sort(rng.choice(count, count - parked, replace=False))
    goals = starts.copy()
    if len(moving) >= 2:
        perm = rng.permutation(len(moving))
        while np.any(perm == np.arange(len(moving))):
            perm = rng.permutation(len(moving))
        goals[moving] = starts[moving[perm]]
    return starts, goals


def grid_circle_points(
    rng: np.random.Generator, count: int, pitch_m: float, safety_distance_m: float
) -> tuple[FloatArray, FloatArray]:
    """Starts on a grid, goals on a circle at least 1.25 Ds between neighbours (plus up to
    0.4 m), assigned by polar angle."""
    starts = _grid(rng, count, pitch_m)
    smallest = 1.25 * safety_distance_m / (2.0 * math.sin(math.pi / max(count, 2)))
    radius = max(0.5, smallest) + float(rng.uniform(0.0, 0.4))
    angles = 2.0 * np.pi * np.arange(count) / count + rng.uniform(0.0, 2.0 * np.pi)
    ring = radius * np.column_stack([np.cos(angles), np.sin(angles)])
    order = np.argsort(np.arctan2(starts[:, 1], starts[:, 0]))
    goals = np.empty_like(starts)
    goals[order] = ring
    return starts, goals


def verdict(finished: bool, positions: FloatArray, dt_s: float) -> Verdict:
    """The run's verdict from its positions (steps + 1, N, 2)."""
    if finished:
        return "finished"
    window = max(1, round(STUCK_WINDOW_S / dt_s))
    if len(positions) <= window:
        return "out_of_time"
    moved = np.linalg.norm(positions[-1] - positions[-1 - window], axis=1).max()
    return "stuck" if moved < STUCK_MOVE_M else "out_of_time"


def stuck_stopper(dt_s: float) -> Callable[[int, FloatArray], bool]:
    """A ``simulate(stop=...)`` callback: true once no robot has moved
    :data:`STUCK_MOVE_M` over the last :data:`STUCK_STOP_S`."""
    window = max(1, round(STUCK_STOP_S / dt_s))
    history: list[FloatArray] = []

    def stop(step: int, positions: FloatArray) -> bool:
        history.append(positions.copy())
        if len(history) > window + 1:
            history.pop(0)
            moved = np.linalg.norm(history[-1] - history[0], axis=1).max()
            return bool(moved < STUCK_MOVE_M)
        return False

    return stop
