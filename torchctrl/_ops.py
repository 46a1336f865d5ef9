"""Array back-ends, so that the model is written once for torch, NumPy and CasADi.

Every model function in :mod:`torchctrl.model` is written against the small :class:`Ops`
interface below and receives the back-end chosen from the type of its first array argument
(:func:`ops_for`). Arrays carry their components on the *last* axis for torch and NumPy
(``state[..., 0]`` is x) and as a column vector for CasADi (``state[0]``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import casadi
import numpy as np
import torch

__all__ = ["Ops", "NumpyOps", "TorchOps", "CasadiOps", "ops_for"]


class Ops:
    """The operations the model needs; one subclass per array library."""

    name: str = "abstract"

    def sin(self, a: Any) -> Any:
        raise NotImplementedError

    def cos(self, a: Any) -> Any:
        raise NotImplementedError

    def sqrt(self, a: Any) -> Any:
        raise NotImplementedError

    def atan2(self, y: Any, x: Any) -> Any:
        raise NotImplementedError

    def floor(self, a: Any) -> Any:
        raise NotImplementedError

    def abs(self, a: Any) -> Any:
        raise NotImplementedError

    def where(self, cond: Any, a: Any, b: Any) -> Any:
        raise NotImplementedError

    def unstack(self, a: Any, n: int) -> list[Any]:
        """Split the last axis (torch/NumPy) or the rows (CasADi) into ``n`` components."""
        raise NotImplementedError

    def stack(self, parts: Sequence[Any]) -> Any:
        """Inverse of :meth:`unstack`."""
        raise NotImplementedError


class NumpyOps(Ops):
    name = "numpy"
    sin = staticmethod(np.sin)  # type: ignore[assignment]
    cos = staticmethod(np.cos)  # type: ignore[assignment]
    sqrt = staticmethod(np.sqrt)  # type: ignore[assignment]
    atan2 = staticmethod(np.arctan2)  # type: ignore[assignment]
    floor = staticmethod(np.floor)  # type: ignore[assignment]
    abs = staticmethod(np.abs)  # type: ignore[assignment]
    where = staticmethod(np.where)  # type: ignore[assignment]

    def unstack(self, a: Any, n: int) -> list[Any]:
        a = np.asarray(a)
        if a.shape[-1] != n:
            raise ValueError(f"expected a last axis of size {n}, got shape {a.shape}")
        return [a[..., i] for i in range(n)]

    def stack(self, parts: Sequence[Any]) -> Any:
        return np.stack(np.broadcast_arrays(*parts), axis=-1)


class TorchOps(Ops):
    name = "torch"
    sin = staticmethod(torch.sin)  # type: ignore[assignment]
    cos = staticmethod(torch.cos)  # type: ignore[assignment]
    sqrt = staticmethod(torch.sqrt)  # type: ignore[assignment]
    atan2 = staticmethod(torch.atan2)  # type: ignore[assignment]
    floor = staticmethod(torch.floor)  # type: ignore[assignment]
    abs = staticmethod(torch.abs)  # type: ignore[assignment]

    def where(self, cond: Any, a: Any, b: Any) -> Any:
        return torch.where(cond, a, b)

    def unstack(self, a: Any, n: int) -> list[Any]:
        if a.shape[-1] != n:
            raise ValueError(f"expected a last axis of size {n}, got shape {tuple(a.shape)}")
        return list(a.unbind(-1))

    def stack(self, parts: Sequence[Any]) -> Any:
        return torch.stack(torch.broadcast_tensors(*parts), dim=-1)


class CasadiOps(Ops):
    name = "casadi"
    sin = staticmethod(casadi.sin)  # type: ignore[assignment]
    cos = staticmethod(casadi.cos)  # type: ignore[assignment]
    sqrt = staticmethod(casadi.sqrt)  # type: ignore[assignment]
    atan2 = staticmethod(casadi.atan2)  # type: ignore[assignment]
    floor = staticmethod(casadi.floor)  # type: ignore[assignment]
    abs = staticmethod(casadi.fabs)  # type: ignore[assignment]

    def where(self, cond: Any, a: Any, b: Any) -> Any:
        return casadi.if_else(cond, a, b)

    def unstack(self, a: Any, n: int) -> list[Any]:
        if a.shape[0] != n:
            raise ValueError(f"expected {n} rows, got shape {a.shape}")
        return [a[i] for i in range(n)]

    def stack(self, parts: Sequence[Any]) -> Any:
        return casadi.vertcat(*parts)


_NUMPY, _TORCH, _CASADI = NumpyOps(), TorchOps(), CasadiOps()


def ops_for(a: Any) -> Ops:
    """The back-end for an array: torch tensors, CasADi SX/MX/DM, else NumPy."""
    if isinstance(a, torch.Tensor):
        return _TORCH
    if isinstance(a, (casadi.SX, casadi.MX, casadi.DM)):
        return _CASADI
    return _NUMPY
