"""GPI: the discretised stochastic error-state MDP, solved with sparse matmuls in PyTorch:
``grid`` → ``transitions`` (P, L) → ``solver`` (GPI / VI / PI) → ``policy`` (TorchScript);
``train`` is the pipeline behind ``torchctrl gpi``."""

from torchctrl.gpi.checkpoint import (
    CheckpointMismatch,
    check_compatible,
    load_checkpoint,
    save_checkpoint,
)
from torchctrl.gpi.grid import Grid, GridConfig, graded_nodes
from torchctrl.gpi.solver import SolverConfig, bellman_residual, solve
from torchctrl.gpi.train import GpiConfig, make_policy, train
from torchctrl.gpi.transitions import MDPConfig, TransitionModel, axis_weights, build_transitions

__all__ = [
    "CheckpointMismatch",
    "GpiConfig",
    "Grid",
    "GridConfig",
    "MDPConfig",
    "SolverConfig",
    "TransitionModel",
    "axis_weights",
    "bellman_residual",
    "build_transitions",
    "check_compatible",
    "graded_nodes",
    "load_checkpoint",
    "make_policy",
    "save_checkpoint",
    "solve",
    "train",
]
