"""Deployable TorchScript policies: the base :class:`TrackingPolicy` and the course's baseline."""

import math

import torch

from torchctrl.policies.base import TrackingPolicy
from torchctrl.scenario import Scenario

__all__ = ["TrackingPolicy", "ProportionalPolicy"]


class ProportionalPolicy(TrackingPolicy):
    """v = k_v‖p − r_k‖, ω = k_ω·wrap(α_k − θ), clipped to the bounds: the course's
    ``simple_controller`` (it turns towards the reference *heading*, not the point)."""

    k_v: float
    k_w: float

    def __init__(self, scenario: Scenario, k_v: float = 0.55, k_w: float = 1.0) -> None:
        super().__init__(scenario)
        if not (math.isfinite(k_v) and math.isfinite(k_w)):
            raise ValueError(f"gains must be finite, got k_v={k_v!r}, k_w={k_w!r}")
        self.k_v = float(k_v)
        self.k_w = float(k_w)

    def act(self, state: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        error = self.error_state(state, k)
        v = self.k_v * torch.sqrt(error[:, 0] ** 2 + error[:, 1] ** 2)
        w = -self.k_w * error[:, 2]
        return torch.stack([v, w], dim=1)
