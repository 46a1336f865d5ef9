"""Array back-ends, so that the model is written once for torch, NumPy and CasADi.

:func:`ops_for` picks the back-end from the type of an array. Components lie on the *last*
axis for torch and NumPy (``state[..., 0]`` is x) and in the rows of a column for CasADi.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import casadi
import numpy as np
import torch


class Ops(NamedTuple):
    """The operations the model needs from one array library."""

    sin: Callable[[Any], Any]
    cos: Callable[[Any], Any]
    sqrt: Callable[[Any], Any]
    atan2: Callable[[Any, Any], Any]
    floor: Callable[[Any], Any]
    abs: Callable[[Any], Any]
    where: Callable[[Any, Any, Any], Any]
    unstack: Callable[[Any, int], list[Any]]
    """Split the last axis (torch/NumPy) or the rows (CasADi) into ``n`` components."""
    stack: Callable[[Sequence[Any]], Any]
    """Inverse of ``unstack``."""


def _unstack_last(a: Any, n: int) -> list[Any]:
    a = a if isinstance(a, torch.Tensor) else np.asarray(a)
    if a.shape[-1] != n:
        raise ValueError(f"expected a last axis of size {n}, got shape {tuple(a.shape)}")
    return [a[..., i] for i in range(n)]


def _casadi_unstack(a: Any, n: int) -> list[Any]:
    if a.shape[0] != n:
        raise ValueError(f"expected {n} rows, got shape {a.shape}")
    return [a[i] for i in range(n)]


def _numpy_stack(parts: Sequence[Any]) -> Any:
    return np.stack(np.broadcast_arrays(*parts), axis=-1)


def _torch_stack(parts: Sequence[Any]) -> Any:
    return torch.stack(torch.broadcast_tensors(*parts), dim=-1)


def _casadi_stack(parts: Sequence[Any]) -> Any:
    return casadi.vertcat(*parts)


def _backend(lib: Any, unstack: Callable, stack: Callable, **names: str) -> Ops:
    """Ops from a library's functions; ``names`` maps an op to the library's name for it."""
    elementwise = ("sin", "cos", "sqrt", "atan2", "floor", "abs", "where")
    return Ops(*(getattr(lib, names.get(op, op)) for op in elementwise), unstack, stack)


_NUMPY = _backend(np, _unstack_last, _numpy_stack, atan2="arctan2")
_TORCH = _backend(torch, _unstack_last, _torch_stack)
_CASADI = _backend(casadi, _casadi_unstack, _casadi_stack, abs="fabs", where="if_else")


def ops_for(a: Any) -> Ops:
    """The back-end for an array: torch tensors, CasADi SX/MX/DM, else NumPy."""
    if isinstance(a, torch.Tensor):
        return _TORCH
    if isinstance(a, (casadi.SX, casadi.MX, casadi.DM)):
        return _CASADI
    return _NUMPY
