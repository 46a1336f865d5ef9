"""Distillation of the CEC into a small MLP policy (behaviour cloning + DAgger).

* :mod:`~torchctrl.distill.config`: :class:`NetworkConfig`, :class:`DistillConfig`.
* :mod:`~torchctrl.distill.features`: robot-frame scene features (rigid-motion invariant).
* :mod:`~torchctrl.distill.network`: :class:`MLPPolicy` (the exported module, kind "mlp"),
  :func:`export_mlp` (TorchScript ``mlp.pt`` + ``torch.export`` ``mlp.pt2``).
"""

from torchctrl.distill.config import DistillConfig, NetworkConfig
from torchctrl.distill.features import SceneFeatures
from torchctrl.distill.network import MLPPolicy, UncheckedMLP, export_mlp, load_pt2

__all__ = [
    "DistillConfig",
    "NetworkConfig",
    "SceneFeatures",
    "MLPPolicy",
    "UncheckedMLP",
    "export_mlp",
    "load_pt2",
]
