"""The result every QP backend returns."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["QPSolution"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class QPSolution:
    """Outcome of one QP solve.

    Attributes:
        x: Primal solution (meaningful only when ``status == "solved"``).
        z: Multipliers of the ``C x <= upper`` rows, then of the box.
        status: ``"solved"``, ``"infeasible"`` or the solver's own failure name.
        iterations: Solver iterations.
    """

    x: FloatArray
    z: FloatArray
    status: str
    iterations: int
