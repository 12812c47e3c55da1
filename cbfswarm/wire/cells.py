"""Spatial scoping of pose traffic: a square grid of cells over the world frame.

Cell (i, j) is the square ``[i L, (i + 1) L) x [j L, (j + 1) L)`` (L the cell size, m).
The simulator (or a motion-capture relay) publishes, for every cell, one frame with the
poses of every robot within ``L`` of that cell's square, on
:func:`cbfswarm.wire.sim_cell_key`. An agent subscribes to the frame of the cell it
is in, so it hears about every robot within ``L`` of itself with one message per tick,
whatever the size of the swarm: the fan-in per agent depends on the local density, not
on N.

Safety needs every robot within the sensing radius r to be in that frame. A robot that
just crossed into a new cell keeps using the old cell's frame until the new
subscription delivers; it is then at most ``CELL_SWITCH_MARGIN_M`` past the old square
(fast subscriptions take a few ms, a robot moves 0.28 m/s at most), so the old frame
still covers r whenever ``L >= r + CELL_SWITCH_MARGIN_M``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from cbfswarm import _validation

__all__ = [
    "CELL_SWITCH_MARGIN_M",
    "cell_distance_m",
    "cell_of",
    "cells_covering",
    "default_cell_size_m",
]

CELL_SWITCH_MARGIN_M = 0.2
"""How far past its old cell a robot may get before its new cell's frames arrive (m)."""

Cell = tuple[int, int]


def default_cell_size_m(sensing_radius_m: float) -> float:
    """The smallest safe cell size for a sensing radius (m)."""
    _validation.positive("sensing_radius_m", sensing_radius_m)
    return sensing_radius_m + CELL_SWITCH_MARGIN_M


def cell_of(position_in_world: NDArray[np.float64], cell_size_m: float) -> Cell:
    """The cell containing a (2,) position (m)."""
    return (
        math.floor(float(position_in_world[0]) / cell_size_m),
        math.floor(float(position_in_world[1]) / cell_size_m),
    )


def cell_distance_m(
    position_in_world: NDArray[np.float64], cell: Cell, cell_size_m: float
) -> float:
    """Distance from a (2,) position to a cell's square (m; 0 inside)."""
    low = np.array(cell, dtype=np.float64) * cell_size_m
    gap = np.maximum(
        np.maximum(low - position_in_world, position_in_world - (low + cell_size_m)), 0.0
    )
    return float(math.hypot(gap[0], gap[1]))


def cells_covering(positions: NDArray[np.float64], cell_size_m: float) -> dict[Cell, list[int]]:
    """For each cell, the indices of the robots within ``cell_size_m`` of its square.

    Args:
        positions: (N, 2) robot positions in the world frame (m).
        cell_size_m: L (m).
    """
    size = _validation.positive("cell_size_m", cell_size_m)
    home = np.floor(positions / size).astype(np.int64)
    covering: dict[Cell, list[int]] = {}
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            cells = home + np.array([dx, dy])
            low = cells * size
            # Distance from each robot to that cell's square.
            gap = np.maximum(np.maximum(low - positions, positions - (low + size)), 0.0)
            near = np.flatnonzero(np.einsum("nk,nk->n", gap, gap) <= size * size)
            for i in near:
                covering.setdefault((int(cells[i, 0]), int(cells[i, 1])), []).append(int(i))
    for members in covering.values():
        members.sort()
    return covering
