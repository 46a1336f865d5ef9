"""Deployable policies: TorchScript-compatible modules per ``docs/policy.md``."""

from torchctrl.policies.base import TrackingPolicy
from torchctrl.policies.baseline import ProportionalPolicy

__all__ = ["TrackingPolicy", "ProportionalPolicy"]
