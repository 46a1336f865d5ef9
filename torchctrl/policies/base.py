""":class:`TrackingPolicy`, the scriptable base of every exported policy: reference and bounds as
buffers, input checks, output clamped into the bounds; subclasses implement :meth:`act`."""

import math

import torch
from torch import nn

from torchctrl.scenario import Scenario


def dtype_name(dtype: torch.dtype) -> str:
    """``"torch.float64"`` for ``torch.float64``, also inside TorchScript (where ``str(dtype)``
    gives the scalar-type code, e.g. ``"7"``)."""
    dtypes = [torch.float32, torch.float64, torch.float16, torch.bfloat16, torch.int64, torch.int32]
    dtypes += [torch.int16, torch.int8, torch.uint8, torch.bool, torch.complex64, torch.complex128]
    names = (
        "float32 float64 float16 bfloat16 int64 int32 int16 int8 uint8 bool complex64 complex128"
    ).split()
    for i in range(len(dtypes)):
        if dtype == dtypes[i]:
            return "torch." + names[i]
    return "scalar type " + str(dtype)


class TrackingPolicy(nn.Module):
    """``u[B, 2] = policy(state[B, 3] float32, k[B] int64)``; buffers ``reference`` [N, 3] float32
    (rx, ry, α for k = 0 … N − 1), ``u_low`` and ``u_high`` [2] float32 (v, ω bounds)."""

    period: int
    reference: torch.Tensor
    u_low: torch.Tensor
    u_high: torch.Tensor

    def __init__(self, scenario: Scenario) -> None:
        super().__init__()
        self.period = scenario.period_steps
        self.register_buffer(
            "reference", torch.tensor(scenario.reference_table(), dtype=torch.float32)
        )
        self.register_buffer("u_low", torch.tensor(scenario.control_low, dtype=torch.float32))
        self.register_buffer("u_high", torch.tensor(scenario.control_high, dtype=torch.float32))

    def check_inputs(self, state: torch.Tensor, k: torch.Tensor) -> None:
        """Raise a clear error for a wrong shape, dtype or a non-finite state."""
        if state.dim() != 2 or state.size(1) != 3:
            raise ValueError(
                "state must have shape [B, 3] (x, y, theta), got " + str(list(state.shape))
            )
        if state.dtype != torch.float32:
            raise TypeError("state must be float32, got " + dtype_name(state.dtype))
        if k.dim() != 1 or k.size(0) != state.size(0):
            got = str(list(k.shape)) + " for state " + str(list(state.shape))
            raise ValueError("k must have shape [B] matching state, got " + got)
        if k.dtype != torch.int64:
            raise TypeError("k must be int64, got " + dtype_name(k.dtype))
        # x − x is NaN exactly where x is NaN or ±inf (cheaper than isfinite(x).all())
        if bool(torch.isnan(state - state).any()):
            raise ValueError("state contains NaN or infinite values")

    def reference_at(self, k: torch.Tensor) -> torch.Tensor:
        """(rx, ry, α) at step k mod N: [B, 3]."""
        return self.reference[torch.remainder(k, self.period)]

    def error_state(self, state: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """e = (x − rx, y − ry, wrap(θ − α)), [B, 3], as :func:`torchctrl.model.error_state`."""
        diff = state - self.reference_at(k)
        two_pi = 2.0 * math.pi
        heading = diff[:, 2] - two_pi * torch.floor((diff[:, 2] + math.pi) / two_pi)
        return torch.stack([diff[:, 0], diff[:, 1], heading], dim=1)

    def act(self, state: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """The control law, [B, 2]; subclasses override it."""
        raise NotImplementedError("TrackingPolicy.act must be overridden")

    def clamp(self, u: torch.Tensor) -> torch.Tensor:
        """u clipped into the control bounds, [..., 2]."""
        return torch.maximum(torch.minimum(u, self.u_high), self.u_low)

    def forward(self, state: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        self.check_inputs(state, k)
        return self.clamp(torch.nan_to_num(self.act(state, k), nan=0.0))
