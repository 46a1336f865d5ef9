"""The closed loop: :func:`closed_loop` runs ``u[B, 2] = policy(state[B, 3] float32, k[B])``
on a :class:`torchctrl.plant.Plant` for B seeds at once, each seed's noise from its own generator
(:func:`draw_noise`), so a batch equals its seeds run one by one; :func:`as_policy` makes policies."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from torchctrl.model import obstacle_clearance
from torchctrl.plant import KinematicPlant, Plant
from torchctrl.scenario import Scenario

Policy = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""``u[B, 2] = policy(state[B, 3] float32, k[B] int64)``."""


class SimulationError(RuntimeError):
    """The controller returned something that cannot be applied (NaN, wrong shape)."""


@dataclass(frozen=True)
class Rollout:
    """The record of one batched closed-loop run (B seeds, T steps). Tensors are float64."""

    scenario: Scenario
    seeds: tuple[int, ...]  # the noise seed of each batch row
    states: torch.Tensor  # [B, T + 1, 3] x_0 … x_T
    controls: torch.Tensor  # [B, T, 2] u_0 … u_{T−1} as applied (clamped to the bounds)
    noise: torch.Tensor  # [B, T, 3] the motion noise w_0 … w_{T−1} that was added
    step_time_s: torch.Tensor  # [T] wall time of each controller call (one serves the batch)
    clamped: int  # control components the controller returned outside the bounds
    clearance: torch.Tensor = field(init=False)  # [B, T + 1] :func:`min_clearance` (< 0: hit)
    info: dict[str, torch.Tensor] = field(default_factory=dict)  # plant reports, each [B, T]
    plant_s: float = 0.0  # wall time of the plant's steps for the whole batch, seconds
    first_step: int = 0  # step index k of x_0 (the policy saw k = first_step + t)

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
    """float64 ``[steps, 3]`` noise w_k ~ N(0, diag(σ²)) from a CPU generator seeded ``seed``."""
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


def _checked(u: Any, batch: int, k: int, seeds: Sequence[int]) -> torch.Tensor:
    """The controller's output as float64 [B, 2]; SimulationError if misshapen or non-finite."""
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
    return u


@dataclass(frozen=True)
class StepEvent:
    """What :func:`closed_loop` hands its ``on_step`` callback after each control step."""

    t: int  # step within the run (0 … T − 1)
    k: int  # step index the policy saw (first_step + t)
    states: torch.Tensor  # [B, 3] float64 x_t
    controls: torch.Tensor  # [B, 2] float64 u_t as applied (clamped)
    next_states: torch.Tensor  # [B, 3] float64 x_{t+1}
    info: dict[str, torch.Tensor]  # the plant's [B] reports on the step (collision, ...)
    plant: Plant


def _run_inputs(
    scenario: Scenario,
    seeds: Sequence[int],
    steps: int | None,
    initial_states: Sequence[float] | torch.Tensor | None,
    noise: torch.Tensor | None,
) -> tuple[tuple[int, ...], int, torch.Tensor, torch.Tensor]:
    """Checked seeds, T (default the episode length), x_0 [B, 3] (default the scenario's) and
    noise [B, T, 3] (default :func:`draw_noise` of each seed)."""
    seeds = tuple(int(s) for s in seeds)
    if not seeds:
        raise ValueError("seeds: need at least one seed")
    steps = scenario.episode_steps if steps is None else int(steps)
    if steps < 1:
        raise ValueError(f"steps: must be ≥ 1, got {steps}")
    batch = len(seeds)
    if noise is None:
        noise = torch.stack([draw_noise(scenario, s, steps) for s in seeds])
    noise = torch.as_tensor(noise, dtype=torch.float64)
    if noise.shape != (batch, steps, 3):
        raise ValueError(
            f"noise: expected [{batch}, {steps}, 3] (seeds × steps), got {tuple(noise.shape)}"
        )
    x0 = scenario.initial_state if initial_states is None else initial_states
    x0 = torch.as_tensor(x0, dtype=torch.float64)
    if x0.shape == (3,):
        x0 = x0.expand(batch, 3)
    if x0.shape != (batch, 3):
        raise ValueError(f"initial_states: expected [3] or [{batch}, 3], got {tuple(x0.shape)}")
    return seeds, steps, x0.clone(), noise


def closed_loop(
    plant: Plant,
    policy: Policy,
    seeds: Sequence[int],
    steps: int | None = None,
    initial_states: Sequence[float] | torch.Tensor | None = None,
    first_step: int = 0,
    noise: torch.Tensor | None = None,
    on_step: Callable[[StepEvent], None] | None = None,
    progress: str | None = None,
) -> Rollout:
    """Run ``policy`` on ``plant``, one batch row per seed (B = len(seeds)): at step t (k =
    ``first_step`` + t) the policy sees x_t float32 and k int64 [B] (timed; its control checked,
    clamped to the bounds, clamps counted), then x_{t+1} = plant.step(u_t, w_t). A policy's
    ``reset()`` (a CEC's) runs first. Defaults: ``steps`` the episode, ``initial_states`` (x, y, θ)
    or [B, 3] the scenario's, ``noise`` [B, T, 3] :func:`draw_noise`; ``on_step`` gets a
    :class:`StepEvent` per step; ``progress`` labels a tqdm bar. Bad controls: SimulationError."""
    scenario = plant.scenario
    seeds, steps, x0, noise = _run_inputs(scenario, seeds, steps, initial_states, noise)
    batch = len(seeds)
    states = torch.empty(batch, steps + 1, 3, dtype=torch.float64)
    states[:, 0] = plant.reset(x0)
    controls = torch.empty(batch, steps, 2, dtype=torch.float64)
    step_time = torch.empty(steps, dtype=torch.float64)
    low = torch.tensor(scenario.control_low, dtype=torch.float64)
    high = torch.tensor(scenario.control_high, dtype=torch.float64)
    infos: list[dict[str, torch.Tensor]] = []
    clamped, plant_s = 0, 0.0
    reset = getattr(policy, "reset", None)
    if callable(reset):
        reset()
    from tqdm import tqdm

    bar = tqdm(range(steps), desc=progress, unit="step", leave=False, disable=progress is None)
    with torch.no_grad():
        for t in bar:
            k = first_step + t
            k_vec = torch.full((batch,), k, dtype=torch.int64)
            state32 = states[:, t].to(torch.float32)
            start = time.perf_counter()
            u = policy(state32, k_vec)
            step_time[t] = time.perf_counter() - start
            u = _checked(u, batch, k, seeds)
            clamped += int(((u < low) | (u > high)).sum())
            u = torch.clamp(u, low, high)
            controls[:, t] = u
            start = time.perf_counter()
            states[:, t + 1] = plant.step(u, noise[:, t])
            plant_s += time.perf_counter() - start
            infos.append(plant.info())
            if on_step is not None:
                on_step(StepEvent(t, k, states[:, t], u, states[:, t + 1], infos[-1], plant))
    info = {key: torch.stack([i[key] for i in infos], dim=1) for key in infos[0]}
    return Rollout(
        scenario, seeds, states, controls, noise, step_time, clamped, info, plant_s, first_step
    )


def simulate(
    scenario: Scenario,
    policy: Policy,
    seeds: Sequence[int],
    steps: int | None = None,
    initial_state: Sequence[float] | torch.Tensor | None = None,
    progress: str | None = None,
) -> Rollout:
    """:func:`closed_loop` of ``policy`` on the scenario's KinematicPlant, every seed at once
    (``progress``: the label of a step bar)."""
    plant = KinematicPlant(scenario)
    return closed_loop(plant, policy, seeds, steps, initial_state, progress=progress)


def concat_rollouts(rollouts: Sequence[Rollout]) -> Rollout:
    """The rows of ``rollouts`` (one scenario, the same steps and first step) as one Rollout, in
    order; ``step_time_s`` [T] is summed, as if one call had served the rows one after another."""
    first = rollouts[0]
    if any(r.scenario != first.scenario or r.states.shape[1:] != first.states.shape[1:]
           or r.first_step != first.first_step for r in rollouts):  # fmt: skip
        raise ValueError("rollouts: need one scenario, the same steps and the same first step")
    cat = {name: torch.cat([getattr(r, name) for r in rollouts]) for name in _BATCHED}
    info = {key: torch.cat([r.info[key] for r in rollouts]) for key in first.info}
    step_time = torch.stack([r.step_time_s for r in rollouts]).sum(dim=0)
    seeds = tuple(seed for r in rollouts for seed in r.seeds)
    clamped, plant_s = sum(r.clamped for r in rollouts), sum(r.plant_s for r in rollouts)
    return Rollout(
        first.scenario, seeds, cat["states"], cat["controls"], cat["noise"], step_time, clamped,
        info, plant_s, first.first_step,
    )  # fmt: skip


def first_rows(rollout: Rollout, n: int) -> Rollout:
    """Rows 0 … n − 1 of ``rollout`` (its first n seeds). ``step_time_s``, ``plant_s`` and
    ``clamped`` are not kept per row: the times are scaled by n/B (right for rows run one after
    another), and ``clamped`` stays the whole batch's count."""
    if not 1 <= n <= rollout.batch_size:
        raise ValueError(f"n: must be in 1 … {rollout.batch_size}, got {n}")
    share = n / rollout.batch_size
    cut = {name: getattr(rollout, name)[:n] for name in _BATCHED}
    info = {key: value[:n] for key, value in rollout.info.items()}
    return Rollout(
        rollout.scenario, rollout.seeds[:n], cut["states"], cut["controls"], cut["noise"],
        rollout.step_time_s * share, rollout.clamped, info, rollout.plant_s * share,
        rollout.first_step,
    )  # fmt: skip


_BATCHED = ("states", "controls", "noise")

BUILTIN_POLICIES = ("baseline", "cec")
"""Policy names that need no file (built from the scenario they run in)."""


@dataclass(frozen=True)
class NamedPolicy:
    """A controller as every loop takes it, with the name its records carry."""

    name: str  # "baseline", "cec", "<kind>:<file stem>", a class name
    policy: Policy
    trained_for: Scenario | None = None  # the scenario it was made for (None: unknown)

    def __call__(self, state: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        return self.policy(state, k)


def _callable_name(obj: Any) -> str:
    import sys

    # A CECPolicy exists only once its module is imported: no CasADi import here.
    cec = sys.modules.get("torchctrl.cec.controller")
    if cec is not None and isinstance(obj, cec.CECPolicy):
        return "cec"
    if isinstance(obj, torch.jit.ScriptModule):
        return str(obj.original_name)
    return str(getattr(obj, "__name__", type(obj).__name__))


def as_policy(spec: Any, scenario: Scenario | None = None, name: str | None = None) -> NamedPolicy:
    """``spec`` as a :class:`NamedPolicy` (``name`` overrides the display name): ``"baseline"``
    or ``"cec"`` built from ``scenario``, a policy file or a loaded one, a (name, policy) pair, a
    NamedPolicy or any :data:`Policy` callable. ValueError (unknown name, built-in without a
    scenario), PolicyFileError (not a policy file), TypeError (not callable)."""
    from torchctrl.export import LoadedPolicy, load_policy

    if isinstance(spec, NamedPolicy):
        return spec if name is None else NamedPolicy(name, spec.policy, spec.trained_for)
    if isinstance(spec, tuple) and len(spec) == 2 and isinstance(spec[0], str):
        inner = as_policy(spec[1], scenario)
        return NamedPolicy(name or spec[0], inner.policy, inner.trained_for)
    if isinstance(spec, str) and spec in BUILTIN_POLICIES:
        if scenario is None:
            raise ValueError(f"policy: {spec!r} is built from a scenario; none was given")
        return NamedPolicy(name or spec, _builtin(spec, scenario), scenario)
    if isinstance(spec, (str, Path)):
        path = Path(spec)
        if not (path.suffix == ".pt" or path.exists()):
            raise ValueError(
                f"policy: {str(spec)!r} is neither a built-in policy {list(BUILTIN_POLICIES)} "
                "nor a file"
            )
        spec = load_policy(path)
    if isinstance(spec, LoadedPolicy):
        return NamedPolicy(name or f"{spec.kind}:{spec.path.stem}", spec.module, spec.scenario)
    if not callable(spec):
        raise TypeError(
            f"policy: expected a name, a policy file or a callable, got {type(spec).__name__}"
        )
    trained = getattr(spec, "scenario", None)
    trained = trained if isinstance(trained, Scenario) else None
    return NamedPolicy(name or _callable_name(spec), spec, trained)


def _builtin(spec: str, scenario: Scenario) -> Policy:
    if spec == "baseline":
        from torchctrl.policies import ProportionalPolicy

        return torch.jit.script(ProportionalPolicy(scenario))  # type: ignore[no-any-return]
    from torchctrl.cec import CECPolicy

    return CECPolicy(scenario, record=False)
