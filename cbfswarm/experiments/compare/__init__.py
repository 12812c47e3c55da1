"""``cbfswarm compare``: the decentralized filter measured against the centralized one.

A suite of runs (:class:`RunSpec`) is simulated under the filters ``none``, ``central``
and ``local`` (in-process), plus a ``local-mp`` subset through ``cbfswarm launch`` (one
process per robot, lockstep clock). For every local run, every step, two analyses run on
the state the robots were in (the simulator's observer hook, or the recorded trajectory
of a multi-process run):

- **Feasibility for the central problem.** The local solution (each robot's own
  half-shared QP) is checked against every centralized pair row
  ``-2dᵀu_i + 2dᵀu_j <= gamma * kappa(h_ij)`` and the box. Whenever the sensing radius
  is at least :func:`cbfswarm.cbf.no_bind_radius_m`, every row must hold (both halves
  are obeyed, or the pair is so far apart that the row is implied by the box); a
  violation raises :class:`LocalFeasibilityError`. With a smaller radius, rows of pairs
  beyond the radius ("far rows") may be exceeded; how often and by how much is reported.
- **Optimality gap.** The centralized optimum for the same positions and desired
  velocities is solved with :class:`~cbfswarm.coordinator.central_cbf.CentralFilter`
  and its cost ``sum_i ||u_i - û_i||^2`` compared with the local solution's. At large N
  this solve is the expensive part, so it runs every ``gap_every``-th step (reported).

Outputs in ``--out``: ``compare.json`` (suite, machine, every metric of every run, power
law fits), ``compare.csv`` (one row per run), ``report.md`` and its figures. How to read
them: ``docs/compare.md``.

Modules, each importing only those above it: :mod:`.suite` (what to run),
:mod:`.analysis` (row checks, optimality gap, stalls, power-law fits), :mod:`.figures`
and :mod:`.report` (what the outputs show), :mod:`.runs` (running the suite and writing
the outputs). This package re-exports their public names.
"""

from cbfswarm.experiments.compare.analysis import (
    BOX_TOLERANCE_MPS,
    ROW_TOLERANCE,
    STALL_WINDOW_S,
    LocalFeasibilityError,
    RowCheck,
    check_central_rows,
    fit_power_laws,
)
from cbfswarm.experiments.compare.report import format_table, markdown_table
from cbfswarm.experiments.compare.runs import MP_TIMEOUT_S, CompareError, machine_info, run_suite
from cbfswarm.experiments.compare.suite import (
    CIRCLE_RADIUS_M,
    GAP_TARGET_PAIRS,
    SMALL_SENSING_RADIUS_M,
    RunSpec,
    default_suite,
    quick_suite,
)

__all__ = [
    "BOX_TOLERANCE_MPS",
    "CIRCLE_RADIUS_M",
    "GAP_TARGET_PAIRS",
    "MP_TIMEOUT_S",
    "ROW_TOLERANCE",
    "SMALL_SENSING_RADIUS_M",
    "STALL_WINDOW_S",
    "CompareError",
    "LocalFeasibilityError",
    "RowCheck",
    "RunSpec",
    "check_central_rows",
    "default_suite",
    "fit_power_laws",
    "format_table",
    "machine_info",
    "markdown_table",
    "quick_suite",
    "run_suite",
]
