"""Compile-on-first-use registry for the numba kernels of the decentralized filter.

numba is optional and costs ~0.3 s to import (and ~140 MB per process): a kernel module
registers its functions here and they stay plain Python until :meth:`Kernels.compile`
replaces each, in the module's own namespace, by its compiled version (callees before
callers, in registration order). One registry per kernel module, because numba binds a
kernel's callees by the globals of the module it is defined in.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

__all__ = ["Kernels"]

F = TypeVar("F", bound=Callable[..., Any])


class Kernels:
    """The kernels of one module.

    Args:
        namespace: The module's ``globals()``.
        after: Registries whose kernels these call (compiled first).
    """

    def __init__(self, namespace: dict[str, Any], after: tuple[Kernels, ...] = ()) -> None:
        self._namespace = namespace
        self._after = after
        self._names: list[str] = []
        self.compiled = False

    def __call__(self, function: F) -> F:
        """Register ``function`` (a decorator); it stays plain Python until compiled."""
        self._names.append(function.__name__)
        return function

    def adopt(self, function: F) -> F:
        """Register a function written elsewhere (a formula shared with the numpy path,
        e.g. :func:`cbfswarm.cbf.pair_bound`) under its name in this module."""
        self._namespace[function.__name__] = function
        return self(function)

    def compile(self) -> None:
        """Compile every registered kernel (once)."""
        if self.compiled:
            return
        for other in self._after:
            other.compile()
        import numba

        for name in self._names:
            self._namespace[name] = numba.njit(cache=True, nogil=True)(self._namespace[name])
        self.compiled = True
