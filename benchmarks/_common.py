"""Shared helpers of the benchmarks: machine description, JSON output, timing."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

RESULTS = Path("benchmarks/results")


def machine() -> dict[str, Any]:
    """What the figures were measured on (the load matters on shared machines)."""
    try:
        load = os.getloadavg()
    except OSError:  # pragma: no cover
        load = (float("nan"),) * 3
    versions = {}
    for name in ("numpy", "numba", "proxsuite", "daqp", "cvxopt", "pyrvo"):
        try:
            module = __import__(name)
            versions[name] = getattr(module, "__version__", "installed")
        except ImportError:
            versions[name] = None
    return {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
        "load_average_1_5_15": [round(v, 2) for v in load],
        "packages": versions,
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def launch_realtime(agents: int, dt_s: float, steps: int, out: Path, *flags: str) -> dict[str, Any]:
    """Run ``cbfswarm launch --clock realtime`` (quiet, no plots) into ``out`` and return
    its ``metrics.json``; RuntimeError with the launcher's stderr tail if it fails."""
    argv = [
        sys.executable,
        "-m",
        "cbfswarm",
        "launch",
        "--agents",
        str(agents),
        "--clock",
        "realtime",
        "--dt",
        str(dt_s),
        "--max-steps",
        str(steps),
        "--no-plots",
        "--quiet",
        "--out",
        str(out),
        *flags,
    ]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=1800)
    if done.returncode != 0:
        raise RuntimeError(f"launch failed ({done.returncode}):\n{done.stderr[-2000:]}")
    metrics: dict[str, Any] = json.loads((out / "metrics.json").read_text())
    return metrics


def timed(function: Callable[..., Any], *args: Any) -> tuple[float, Any]:
    """(wall time in s, result) of one call ``function(*args)``."""
    started = time.perf_counter()
    result = function(*args)
    return time.perf_counter() - started, result


def write(name: str, figures: dict[str, Any], out: Path | None = None) -> Path:
    """Write ``figures`` (plus the machine) as JSON under benchmarks/results/."""
    path = out or RESULTS / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"benchmark": name, "machine": machine(), **figures}
    path.write_text(json.dumps(payload, indent=2, default=_plain) + "\n", encoding="utf-8")
    return path


def _plain(value: Any) -> Any:
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(type(value))


def median_ms(times_s: list[float] | np.ndarray) -> float:
    return 1e3 * float(np.median(times_s))
