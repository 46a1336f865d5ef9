"""A batched closed-loop simulator with common random numbers.

``simulate`` runs any controller ``u = policy(state, k)`` (``state`` float32 ``[B, 3]`` world
(x, y, θ), ``k`` int64 ``[B]`` step index; returns ``[B, 2]`` (v, ω)) for B noise seeds at
once. The noise of each seed is drawn up front from its own generator
(:func:`draw_noise`), so two controllers run on the same seed see exactly the same
disturbances, and a batch gives the same trajectories as running the seeds one by one.
The plant is integrated in float64.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch

from torchctrl.model import dynamics, obstacle_clearance
from torchctrl.scenario import Scenario

__all__ = [
    "Policy",
    "Rollout",
    "SimulationError",
    "call_policy",
    "check_run",
    "min_clearance",
    "draw_noise",
    "simulate",
]

Policy = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""``u[B, 2] = policy(state[B, 3] float32, k[B] int64)``."""


class SimulationError(RuntimeError):
    """The controller returned something that cannot be applied (NaN, wrong shape)."""


@dataclass(frozen=True)
class Rollout:
    """The record of one batched closed-loop run (B seeds, T steps). Tensors are float64."""

    scenario: Scenario
    """The scenario that was simulated."""
    seeds: tuple[int, ...]
    """The noise seed of each batch row."""
    states: torch.Tensor
    """[B, T + 1, 3] states x_0 … x_T."""
    controls: torch.Tensor
    """[B, T, 2] applied controls u_0 … u_{T−1} (after clamping to the bounds)."""
    noise: torch.Tensor
    """[B, T, 3] the motion noise w_0 … w_{T−1} that was added."""
    step_time_s: torch.Tensor
    """[T] wall time of each controller call (one call serves the whole batch)."""
    clamped: int
    """Number of control components the controller returned outside the bounds (clamped)."""
    clearance: torch.Tensor = field(init=False)
    """[B, T + 1] smallest obstacle clearance of the robot disc at each state (< 0: collision),
    derived from ``states`` and the scenario's obstacles (:func:`min_clearance`)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "clearance", min_clearance(self.states, self.scenario))

    @property
    def collisions(self) -> torch.Tensor:
        """[B, T + 1] bool: the robot disc overlaps an obstacle at that state."""
        return self.clearance < 0

    @property
    def batch_size(self) -> int:
        return int(self.states.shape[0])


def draw_noise(scenario: Scenario, seed: int, steps: int) -> torch.Tensor:
    """The motion noise sequence of one seed: float64 ``[steps, 3]``, w_k ~ N(0, diag(σ²)).

    Drawn from a CPU generator seeded with ``seed`` alone, so it depends on nothing else.
    """
    gen = torch.Generator().manual_seed(int(seed))
    std = torch.tensor(scenario.noise_std, dtype=torch.float64)
    return torch.randn(steps, 3, generator=gen, dtype=torch.float64) * std


def min_clearance(states: torch.Tensor, scenario: Scenario) -> torch.Tensor:
    """[B, T + 1] smallest obstacle clearance of the robot disc at each state [B, T + 1, 3]
    (centre distance − obstacle radius − robot radius; +inf without obstacles)."""
    per_obstacle = obstacle_clearance(states[..., 0], states[..., 1], scenario)
    if not per_obstacle:
        return torch.full(states.shape[:2], float("inf"), dtype=states.dtype)
    return torch.stack(per_obstacle, dim=-1).min(dim=-1).values


def check_run(
    scenario: Scenario, seeds: Sequence[int], steps: int | None
) -> tuple[tuple[int, ...], int]:
    """Validated (seeds, steps) of a closed-loop run; ``steps=None`` is the episode length."""
    seeds = tuple(int(s) for s in seeds)
    if not seeds:
        raise ValueError("seeds: need at least one seed")
    steps = scenario.episode_steps if steps is None else int(steps)
    if steps < 1:
        raise ValueError(f"steps: must be ≥ 1, got {steps}")
    return seeds, steps


def call_policy(
    policy: Policy,
    state: torch.Tensor,
    k: int,
    seeds: Sequence[int],
    low: torch.Tensor,
    high: torch.Tensor,
) -> tuple[torch.Tensor, float, int]:
    """One controller call as every simulator makes it.

    Passes ``state`` [B, 3] as float32 and k as int64 [B], times the call, checks the shape
    and finiteness of the result, and clamps it into [low, high] ([2] each).

    Returns:
        (u [B, 2] float64 clamped, seconds of the call, number of clamped components).

    Raises:
        SimulationError: a wrong shape or a non-finite control (naming the seeds).
    """
    batch = state.shape[0]
    k_vec = torch.full((batch,), k, dtype=torch.int64)
    state32 = state.to(torch.float32)
    start = time.perf_counter()
    u = policy(state32, k_vec)
    seconds = time.perf_counter() - start
    u = torch.as_tensor(u)
    if u.shape != (batch, 2):
        raise SimulationError(
            f"policy returned shape {tuple(u.shape)} at step {k}, expected ({batch}, 2)"
        )
    u = u.to(torch.float64)
    if not torch.isfinite(u).all():
        bad = (~torch.isfinite(u)).any(dim=1).nonzero().flatten().tolist()
        raise SimulationError(
            f"policy returned a non-finite control at step {k} for seeds {[seeds[i] for i in bad]}"
        )
    clamped = int(((u < low) | (u > high)).sum())
    return torch.clamp(u, low, high), seconds, clamped


def simulate(
    scenario: Scenario,
    policy: Policy,
    seeds: Sequence[int],
    steps: int | None = None,
    initial_state: Sequence[float] | torch.Tensor | None = None,
) -> Rollout:
    """Run ``policy`` in closed loop for every seed at once.

    Args:
        scenario: the task (plant, Δ, bounds, noise, obstacles).
        policy: ``u[B, 2] = policy(state[B, 3] float32, k[B] int64)``.
        seeds: one noise seed per batch row (B = len(seeds)).
        steps: episode length T (default ``scenario.episode_steps``).
        initial_state: (x, y, θ) for all rows, or ``[B, 3]`` (default the scenario's).

    Raises:
        SimulationError: the policy returned a wrong shape or a non-finite control.
    """
    seeds, steps = check_run(scenario, seeds, steps)
    batch = len(seeds)
    noise = torch.stack([draw_noise(scenario, s, steps) for s in seeds])
    x0 = torch.as_tensor(
        scenario.initial_state if initial_state is None else initial_state, dtype=torch.float64
    )
    states = torch.empty(batch, steps + 1, 3, dtype=torch.float64)
    states[:, 0] = x0.expand(batch, 3)
    controls = torch.empty(batch, steps, 2, dtype=torch.float64)
    step_time = torch.empty(steps, dtype=torch.float64)
    low = torch.tensor(scenario.control_low, dtype=torch.float64)
    high = torch.tensor(scenario.control_high, dtype=torch.float64)
    clamped = 0
    with torch.no_grad():
        for k in range(steps):
            u, step_time[k], n_clamped = call_policy(policy, states[:, k], k, seeds, low, high)
            clamped += n_clamped
            controls[:, k] = u
            states[:, k + 1] = dynamics(states[:, k], u, scenario.dt, scenario.plant, noise[:, k])
    return Rollout(
        scenario=scenario,
        seeds=seeds,
        states=states,
        controls=controls,
        noise=noise,
        step_time_s=step_time,
        clamped=clamped,
    )
