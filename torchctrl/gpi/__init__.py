"""GPI: the discretised stochastic error-state MDP, solved with sparse matmuls in PyTorch.

Data flow: :mod:`~torchctrl.gpi.grid` (discretisation) → :mod:`~torchctrl.gpi.transitions`
(P and L from :mod:`torchctrl.model`) → :mod:`~torchctrl.gpi.solver` (GPI / VI / PI,
Gauss–Seidel in time) → :mod:`~torchctrl.gpi.policy` (TorchScript export) →
:mod:`~torchctrl.gpi.train` (the pipeline behind ``torchctrl gpi``).
"""

from torchctrl.gpi.checkpoint import (
    CheckpointMismatch,
    check_compatible,
    load_checkpoint,
    save_checkpoint,
)
from torchctrl.gpi.grid import Grid, GridConfig, graded_nodes
from torchctrl.gpi.policy import GpiTabularPolicy
from torchctrl.gpi.solver import SolverConfig, SolveResult, SweepInfo, bellman_residual, solve
from torchctrl.gpi.train import GpiConfig, config_from_file, make_policy, plot_convergence, train
from torchctrl.gpi.transitions import MDPConfig, TransitionModel, axis_weights, build_transitions

__all__ = [
    "CheckpointMismatch",
    "GpiConfig",
    "GpiTabularPolicy",
    "Grid",
    "GridConfig",
    "MDPConfig",
    "SolveResult",
    "SolverConfig",
    "SweepInfo",
    "TransitionModel",
    "axis_weights",
    "bellman_residual",
    "build_transitions",
    "check_compatible",
    "config_from_file",
    "graded_nodes",
    "load_checkpoint",
    "make_policy",
    "plot_convergence",
    "save_checkpoint",
    "solve",
    "train",
]
