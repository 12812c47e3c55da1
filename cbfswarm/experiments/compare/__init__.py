"""``cbfswarm compare``: the decentralized filter measured against the centralized one.

Being split into modules; for now everything is in :mod:`.report`.
"""

from cbfswarm.experiments.compare.report import (
    GAP_TARGET_PAIRS,
    CompareError,
    LocalFeasibilityError,
    RowCheck,
    RunSpec,
    check_central_rows,
    default_suite,
    fit_power_laws,
    format_table,
    markdown_table,
    quick_suite,
    run_suite,
)

__all__ = [
    "GAP_TARGET_PAIRS",
    "CompareError",
    "LocalFeasibilityError",
    "RowCheck",
    "RunSpec",
    "check_central_rows",
    "default_suite",
    "fit_power_laws",
    "format_table",
    "markdown_table",
    "quick_suite",
    "run_suite",
]
