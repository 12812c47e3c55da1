"""Argument checks shared by the public API (raise the project's typed errors)."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cbfswarm.errors import ConfigError, InvalidParameterError, InvalidStateError


def positive(name: str, value: float) -> float:
    """Return ``value`` as float if it is finite and > 0, else raise."""
    value_f = _as_float(name, value)
    if not value_f > 0.0:
        raise InvalidParameterError(name, value, "must be > 0")
    return value_f


def non_negative(name: str, value: float) -> float:
    """Return ``value`` as float if it is finite and >= 0, else raise."""
    value_f = _as_float(name, value)
    if not value_f >= 0.0:
        raise InvalidParameterError(name, value, "must be >= 0")
    return value_f


def positive_or_inf(name: str, value: float) -> float:
    """Return ``value`` as float if it is > 0 (``inf`` allowed), else raise."""
    try:
        value_f = float(value)
    except (TypeError, ValueError):
        raise InvalidParameterError(name, value, "must be a number") from None
    if math.isnan(value_f) or not value_f > 0.0:
        raise InvalidParameterError(name, value, "must be > 0 (inf allowed)")
    return value_f


def _as_float(name: str, value: float) -> float:
    try:
        value_f = float(value)
    except (TypeError, ValueError):
        raise InvalidParameterError(name, value, "must be a number") from None
    if not math.isfinite(value_f):
        raise InvalidParameterError(name, value, "must be finite")
    return value_f


def finite_array(name: str, value: ArrayLike, shape: tuple[int | None, ...]) -> NDArray[np.float64]:
    """Return ``value`` as a float64 array of the given shape (``None`` = any size).

    Raises:
        InvalidStateError: wrong shape, or NaN / inf entries.
    """
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidStateError(name, "must be an array of numbers") from None
    got = array.shape
    if len(got) != len(shape) or any(
        want is not None and n != want for n, want in zip(got, shape, strict=True)
    ):
        expected = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise InvalidStateError(name, f"expected shape {expected}", tuple(array.shape))
    # The method, not np.all: on the agent's hot path (ten calls a step) the wrapper
    # cost more than the check.
    if not np.isfinite(array).all():
        raise InvalidStateError(name, "contains NaN or inf", tuple(array.shape))
    return array


def load_toml(path: Path, what: str) -> dict[str, Any]:
    """The table of a TOML file, or ConfigError naming the file and ``what`` it is."""
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{what} not found: {path}") from None
    except (OSError, UnicodeDecodeError) as error:
        raise ConfigError(f"{path}: cannot read the {what}: {error}") from None
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{path}: not valid TOML: {error}") from None
