"""Closed-loop fine-tuning of the distilled MLP: gradient descent through the simulator.

Over B noise draws w^(b) rolled out through the differentiable plant, φ minimises

    J(φ) = 1/(B·T) Σ_b Σ_{k<T} [ L(e_k^(b), u_k^(b)) + Σ_j β(c_{k,j}^(b)) ],
    x_{k+1}^(b) = f(x_k^(b), u_k^(b)) + s_b·w_k^(b),   β(c) = λ·relu(m − c)² + λ_c·relu(−c)²,

with L the aligned stage cost, c_{k,j} = ‖p_k − o_j‖ − ρ_j − r_robot, m = z_{1−ε}·σ_p (σ_p the
per-step position noise), s_b ~ U(noise_scale); a share of the draws uses the other plant.
With ``safety = "chance"`` the per-draw margin term becomes one chance constraint per step k
and obstacle j over the batch: λ·relu(z_{1−ε}·s_kj − μ_kj)², μ_kj and s_kj the batch mean and
std of c_kj (every draw's clearance moves the gradient, not only the few inside the margin).

Every ``val_every`` updates the policy runs in the float64 simulator on held-out seeds, both
plants, at the scenario's noise (no seed may collide) and at ``robust_noise_scale`` times it (at
most ``robust_max_collision_rate``); the lowest passing validation cost (own plant and noise)
is kept, else the starting network; a run in which nothing, the start included, has passed
after ``give_up_after`` updates stops there. If that start failed validation too, the exported
file may hold it behind the predictive safety shield instead (``shield_fallback``): of the two,
the one that is ordered first by (failed validation, colliding seeds on the scenario's own
plant at its noise, colliding seeds in all four runs, validation cost)."""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from statistics import NormalDist
from typing import Any, Literal

import torch

from torchctrl.distill.config import NetworkConfig
from torchctrl.distill.network import KIND, SHIELDED_KIND, MLPPolicy
from torchctrl.io import atomic_write, config_markdown
from torchctrl.metrics import colliding_seeds, mean_stage_cost
from torchctrl.model import dynamics, error_state, other_plant, reference_state, stage_cost
from torchctrl.parallel import torch_threads
from torchctrl.policies.shield import ShieldConfig
from torchctrl.robustness import scaled
from torchctrl.scenario import ConfigError, Scenario, load_scenario, require, require_int

STATE_FORMAT = "torchctrl-mlp-state/1"
CHECKPOINT_FORMAT = "torchctrl-finetune/1"
_INT_MINIMUMS = (("iterations", 0), ("batch", 1), ("val_seeds", 1), ("val_every", 1))
_INT_MINIMUMS += (("val_first_seed", 0), ("seed", 0))


@dataclass(frozen=True)
class FinetuneConfig:
    """Closed-loop fine-tuning of a distilled MLP (see the module docstring)."""

    scenario: str = "seed"
    """The task (preset or file); the policy's own plant is the scenario's."""
    iterations: int = 300
    """Gradient updates."""
    batch: int = 192
    """Noise draws B per update."""
    steps: int | None = None
    """Steps T of each differentiable rollout (default: the scenario's episode length)."""
    window: int | None = None
    """Truncated backpropagation: the state is detached every this many steps, so a gradient
    reaches back at most this far (None: through the whole rollout)."""
    lr: float = 3e-4
    """Adam learning rate."""
    grad_clip: float = 1.0
    """Global gradient-norm clip."""
    collision_risk: float = 1e-3
    """ε: the barrier margin is m = z_{1−ε}·σ_p (σ_p = the larger position noise std); with
    ``safety = "chance"``, z_{1−ε} is the chance constraint's quantile."""
    safety: Literal["margin", "chance"] = "margin"
    """The barrier: per draw, relu(m − c)² (``"margin"``); or the batch's chance constraint
    relu(z_{1−ε}·std_b(c) − mean_b(c))² per step and obstacle (``"chance"``, see
    :func:`closed_loop_loss`)."""
    barrier_weight: float = 2000.0
    """λ: weight of the barrier Σ_j relu(m − c_j)² (cost units per m²)."""
    contact_weight: float = 1e6
    """λ_c: weight of the contact term Σ_j relu(−c_j)² per draw (cost units per m²; 0: none)."""
    noise_scale: tuple[float, float] = (1.0, 1.5)
    """Each training draw's noise is multiplied by s ~ U(low, high)."""
    other_plant_share: float = 0.5
    """Fraction of the training draws simulated with the other plant model (exact ↔ euler)."""
    val_seeds: int = 100
    """Held-out validation noise seeds per plant and noise scale."""
    val_first_seed: int = 900_000
    """First validation seed (disjoint from the evaluation seeds 0 … 99 of the reports)."""
    robust_noise_scale: float = 1.25
    """The validation's second noise level, as a multiple of the scenario's."""
    robust_max_collision_rate: float = 0.02
    """Largest fraction of validation seeds (per plant) that may collide at the second level."""
    val_every: int = 10
    """Validate (and checkpoint) after every this many updates."""
    give_up_after: int | None = 100
    """Stop at the first validation after this many updates if no network, the start included,
    has passed validation yet: the file then holds the start (or, with ``shield_fallback``, the
    start behind the shield) whatever the remaining updates would have done. None: always run
    all ``iterations``."""
    retry_lr_factor: float | None = 1 / 3
    """When no network, the start included, has passed validation after ``give_up_after``
    updates, restart once from the start at ``lr`` × this factor for the remaining updates
    (then ``give_up_after`` counts from the restart). On a layout where the default step is
    too large, the barrier's gradients throw the network between colliding and not, and a
    smaller step descends steadily (README, "A slower restart"). None: stop there."""
    seed: int = 0
    """Seed of the training draws."""
    threads: int | None = None
    """torch threads (None: torch's default)."""
    shield_fallback: bool = True
    """When neither the start nor any update passes validation (and the scenario has
    obstacles), validate the kept network again behind the predictive safety shield
    (:class:`~torchctrl.policies.shield.ShieldedPolicy` with the :class:`ShieldConfig`
    defaults) and export it that way (kind ``"mlp-shielded"``) if it does better there
    (:func:`shield_fallback`). A shielded call rolls out the network on every candidate
    sequence, so it is much slower than the bare network. False: always the bare network."""
    keep_better: bool = True
    """If the output file already holds an MLP policy (with its ``.pt2``) of this scenario that
    passes this validation at a lower score than the network just fine-tuned (or the new one
    fails it), keep that file and do not export the new one, so that a rerun never replaces a
    better policy with a worse one. False: always export the new network."""

    def __post_init__(self) -> None:
        for name in ("keep_better", "shield_fallback"):
            require(isinstance(getattr(self, name), bool), name, "must be a bool")
        for name, low in _INT_MINIMUMS:
            require_int(getattr(self, name), name, low)
        for name in ("steps", "window", "threads", "give_up_after"):
            if getattr(self, name) is not None:
                require_int(getattr(self, name), name, 1)
        for name in ("lr", "grad_clip", "barrier_weight", "robust_noise_scale"):
            value = getattr(self, name)
            require(math.isfinite(value) and value > 0, name, f"must be > 0, got {value!r}")
        value = self.contact_weight
        ok = math.isfinite(value) and value >= 0
        require(ok, "contact_weight", f"must be ≥ 0 (0: no contact term), got {value!r}")
        require(self.safety in ("margin", "chance"), "safety", "must be 'margin' or 'chance'")
        risk = self.collision_risk
        require(0 < risk < 0.5, "collision_risk", f"must be in (0, 0.5), got {risk!r}")
        low, high = self.noise_scale
        require(0 <= low <= high, "noise_scale", f"needs 0 ≤ low ≤ high, got {self.noise_scale}")
        factor = self.retry_lr_factor
        ok = factor is None or (isinstance(factor, (int, float)) and 0 < factor < 1)
        require(ok, "retry_lr_factor", f"must be in (0, 1) or None, got {factor!r}")
        for name in ("other_plant_share", "robust_max_collision_rate"):
            value = getattr(self, name)
            require(0 <= value <= 1, name, f"must be in [0, 1], got {value!r}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def barrier_margin(scenario: Scenario, collision_risk: float) -> float:
    """m = z_{1−ε} · max(σ_x, σ_y): one step of position noise crosses m with probability ε
    (:func:`torchctrl.bound.safety_margin`)."""
    from torchctrl.bound import safety_margin

    return safety_margin(scenario, collision_risk)


def closed_loop_loss(
    policy: MLPPolicy,
    scenario: Scenario,
    x0: torch.Tensor,
    noise: torch.Tensor,
    other: torch.Tensor,
    margin: float,
    barrier_weight: float,
    contact_weight: float = 0.0,
    window: int | None = None,
    chance_z: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Differentiable rollout from x0 [B, 3] with the noise [B, T, 3] (``other`` [B] bool:
    the draws on the other plant model): (mean stage cost, mean barrier with m = ``margin``,
    λ = ``barrier_weight``, λ_c = ``contact_weight``, min clearance), each a scalar.

    With ``chance_z`` = z the barrier is the batch's chance constraint instead: per step k and
    obstacle j, with μ_kj and s_kj the mean and std of c_kj over the B draws, it adds
    λ·relu(z·s_kj − μ_kj)² (P(c_kj < 0) ≤ ε for Gaussian c, z = z_{1−ε}) once, not per draw;
    ``margin`` is then unused."""
    batch, steps, _ = noise.shape
    plant, alt = scenario.plant, other_plant(scenario.plant)
    obstacles = [[o.x, o.y, o.radius + scenario.robot_radius] for o in scenario.obstacles]
    obstacles = torch.tensor(obstacles, dtype=x0.dtype).reshape(-1, 3)
    ref = reference_state(scenario, torch.arange(steps)).to(x0.dtype)  # [T, 3]
    mask = other.reshape(-1, 1)
    x, cost, barrier = x0, x0.new_zeros(()), x0.new_zeros(())
    closest = x0.new_full((), float("inf"))
    for k in range(steps):
        if window and k and k % window == 0:
            x = x.detach()
        ks = torch.full((batch,), k, dtype=torch.int64)
        u = policy.act(x, ks)
        cost = cost + stage_cost(error_state(x, ref[k].expand(batch, 3)), u, scenario.cost).mean()
        nxt = dynamics(x, u, scenario.dt, plant, noise[:, k])
        if bool(other.any()):
            nxt = torch.where(mask, dynamics(x, u, scenario.dt, alt, noise[:, k]), nxt)
        x = nxt
        if obstacles.shape[0]:
            gap = torch.cdist(x[:, :2], obstacles[:, :2]) - obstacles[:, 2]  # [B, M]
            if chance_z is None:
                penalty = barrier_weight * torch.relu(margin - gap).square()
            else:
                shortfall = chance_z * gap.std(dim=0) - gap.mean(dim=0)  # [M]
                penalty = barrier_weight * torch.relu(shortfall).square().expand_as(gap)
            if contact_weight:
                penalty = penalty + contact_weight * torch.relu(-gap).square()
            barrier = barrier + penalty.sum(dim=1).mean()
            closest = torch.minimum(closest, gap.min().detach())
    return cost / steps, barrier / steps, closest


@dataclass
class FinetuneResult:
    """The kept policy and the training record."""

    policy: MLPPolicy  # the best network that passed validation (or the starting one)
    history: list[dict[str, Any]] = field(default_factory=list)  # one record per validation
    selected_iteration: int = 0  # update count of the kept policy (0: the starting network)
    margin: float = 0.0  # the barrier margin m (metres)
    seconds: float = 0.0  # wall time
    passed: bool = True  # the kept network passed validation (False: none did, nor the start)
    retried_at: int | None = None  # the update at which it restarted at a smaller step (if it did)


def _validation(
    policy: torch.nn.Module, scenario: Scenario, config: FinetuneConfig
) -> dict[str, Any]:
    """Colliding seeds and cost per (plant, noise level) in the exact simulator, pass, score."""
    from torchctrl.sim import simulate

    seeds = list(range(config.val_first_seed, config.val_first_seed + config.val_seeds))
    allowed = math.floor(config.robust_max_collision_rate * config.val_seeds)
    out: dict[str, Any] = {"colliding_seeds": 0, "passed": True, "runs": {}}
    for plant in (scenario.plant, other_plant(scenario.plant)):
        for scale in (1.0, config.robust_noise_scale):
            with torch.no_grad():
                noisy = scaled(dataclasses.replace(scenario, plant=plant), scale)
                rollout = simulate(noisy, policy, seeds)
            hits = int(colliding_seeds(rollout).sum())
            cost = float(mean_stage_cost(rollout).mean())
            out["runs"][f"{plant}@{scale:g}"] = {"colliding_seeds": hits, "mean_stage_cost": cost}
            out["colliding_seeds"] += hits
            out["passed"] &= hits <= (allowed if scale != 1.0 else 0)
    out["score"] = out["runs"][f"{scenario.plant}@1"]["mean_stage_cost"]
    return out


def _draws(
    scenario: Scenario, config: FinetuneConfig, iteration: int, steps: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Training noise [B, T, 3] (scaled per draw) and the other-plant mask [B] of an update."""
    gen = torch.Generator().manual_seed(config.seed * 1_000_003 + iteration)
    std = torch.tensor(scenario.noise_std, dtype=torch.float32)
    low, high = config.noise_scale
    scale = low + (high - low) * torch.rand(config.batch, 1, 1, generator=gen)
    noise = torch.randn(config.batch, steps, 3, generator=gen) * std * scale
    other = torch.rand(config.batch, generator=gen) < config.other_plant_share
    return noise, other


def mlp_state_payload(policy: MLPPolicy) -> dict[str, Any]:
    """The unfused network and its configuration (``.state.pt``; see :func:`load_mlp_state`)."""
    net = dataclasses.asdict(policy.config)
    network = {key: net[key] for key in ("ref_offsets", "hidden", "activation", "feature_clip")}
    return {"format": STATE_FORMAT, "network": network, "state_dict": policy.state_dict()}


def load_tagged(path: str | Path, tag: str, what: str) -> dict[str, Any]:
    """The dict ``torch.save``d at ``path`` whose ``format`` is ``tag`` (else ConfigError)."""
    try:
        payload = torch.load(str(path), map_location="cpu", weights_only=False)
    except (OSError, RuntimeError, EOFError) as exc:
        raise ConfigError(f"{path}: not a readable {what} file ({exc})") from exc
    if not isinstance(payload, dict) or payload.get("format") != tag:
        raise ConfigError(f"{path}: not a {tag} file")
    return payload


def network_config(net: dict[str, Any]) -> NetworkConfig:
    """The :class:`NetworkConfig` of a saved ``network`` dict (lists back to tuples)."""
    return NetworkConfig(**{**net, **{key: tuple(net[key]) for key in ("ref_offsets", "hidden")}})


def load_mlp_state(path: str | Path, scenario: Scenario) -> MLPPolicy:
    """Rebuild the unfused :class:`MLPPolicy` of ``scenario`` from a ``.state.pt`` file."""
    payload = load_tagged(path, STATE_FORMAT, "MLP state")
    policy = MLPPolicy(scenario, network_config(payload["network"]))
    policy.load_state_dict(payload["state_dict"])
    return policy


@dataclass
class _Run:
    """The mutable state of one fine-tuning run (what a checkpoint holds)."""

    policy: MLPPolicy
    optimiser: torch.optim.Optimizer
    best_state: dict[str, Any]
    best_score: float = math.inf
    iteration: int = 0
    selected: int = 0
    history: list[dict[str, Any]] = field(default_factory=list)
    retried_at: int | None = None  # the update of the restart at lr × retry_lr_factor, if any

    @classmethod
    def begin(cls, start: MLPPolicy, config: FinetuneConfig, ckpt: Path | None, resume: bool):
        """A fresh run from ``start``, or the one saved in ``ckpt`` when resuming."""
        policy = copy.deepcopy(start).float().train()
        optimiser = torch.optim.Adam(policy.parameters(), lr=config.lr)
        run = cls(policy, optimiser, copy.deepcopy(policy.state_dict()))
        if resume and ckpt is not None and ckpt.exists():
            saved = torch.load(str(ckpt), map_location="cpu", weights_only=False)
            if saved.get("format") != CHECKPOINT_FORMAT or saved.get("config") != config.to_dict():
                raise ConfigError(f"{ckpt}: checkpoint of a different fine-tuning configuration")
            policy.load_state_dict(saved["policy"])
            optimiser.load_state_dict(saved["optimiser"])
            run.best_state, run.best_score = saved["best_state"], saved["best_score"]
            run.iteration, run.selected = saved["iteration"], saved["selected"]
            run.history, run.retried_at = saved["history"], saved.get("retried_at")
        return run

    def restart(self, start: MLPPolicy, lr: float) -> None:
        """Back to ``start``'s weights with a fresh Adam at ``lr``; the updates count on."""
        self.policy.load_state_dict(copy.deepcopy(start).float().state_dict())
        self.optimiser = torch.optim.Adam(self.policy.parameters(), lr=lr)
        self.retried_at = self.iteration

    def validate(self, scenario: Scenario, config: FinetuneConfig, train: dict) -> dict[str, Any]:
        """Validate the current network, record it, keep it if it passed with the lowest score."""
        self.policy.eval()
        val = _validation(self.policy, scenario, config)
        self.policy.train()
        record = {"iteration": self.iteration, **train, "val": val, "kept": val["passed"]}
        if val["passed"] and val["score"] < self.best_score:
            self.best_state = copy.deepcopy(self.policy.state_dict())
            self.best_score, self.selected = val["score"], self.iteration
        record["selected"] = self.selected
        self.history.append(record)
        return record

    def save(self, ckpt: Path, config: FinetuneConfig) -> None:
        names = ("best_state", "best_score", "iteration", "selected", "history", "retried_at")
        state = {"format": CHECKPOINT_FORMAT, "config": config.to_dict()}
        state |= {"policy": self.policy.state_dict(), "optimiser": self.optimiser.state_dict()}
        state |= {name: getattr(self, name) for name in names}
        atomic_write(ckpt, lambda tmp: torch.save(state, str(tmp)))


def _update(
    run: _Run,
    scenario: Scenario,
    config: FinetuneConfig,
    x0: torch.Tensor,
    margin: float,
    chance_z: float | None,
) -> dict[str, float]:
    """One gradient step on a fresh batch of draws; returns the training figures."""
    steps = config.steps or scenario.episode_steps
    noise, other = _draws(scenario, config, run.iteration, steps)
    weights = (margin, config.barrier_weight, config.contact_weight)
    cost, barrier, closest = closed_loop_loss(
        run.policy, scenario, x0, noise, other, *weights, window=config.window, chance_z=chance_z
    )
    run.optimiser.zero_grad(set_to_none=True)
    (cost + barrier).backward()
    grad_norm = float(torch.nn.utils.clip_grad_norm_(run.policy.parameters(), config.grad_clip))
    run.optimiser.step()
    run.iteration += 1
    return {"cost": cost.item(), "barrier": barrier.item(), "grad_norm": grad_norm,
            "min_clearance": float(closest)}  # fmt: skip


def finetune(
    start: MLPPolicy,
    config: FinetuneConfig,
    scenario: Scenario | None = None,
    logdir: str | Path | None = None,
    checkpoint: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
    on_validation: Callable[[dict[str, Any]], None] | None = None,
) -> FinetuneResult:
    """Fine-tune a copy of ``start`` on ``scenario`` (default ``config.scenario``); ``logdir``:
    TensorBoard; ``checkpoint``: resumable state saved at each validation (``resume``: continue
    it, same config only), then ``on_validation(record)``. ``config.threads`` holds only for
    the call (torch's thread count is restored)."""
    threads = config.threads if config.threads is not None else torch.get_num_threads()
    with torch_threads(threads):
        return _finetune(
            start, config, scenario, logdir, checkpoint, resume, progress, on_validation
        )


def _finetune(
    start: MLPPolicy,
    config: FinetuneConfig,
    scenario: Scenario | None,
    logdir: str | Path | None,
    checkpoint: str | Path | None,
    resume: bool,
    progress: bool,
    on_validation: Callable[[dict[str, Any]], None] | None,
) -> FinetuneResult:
    """:func:`finetune`'s work, on the thread count it set."""
    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    scenario = scenario or load_scenario(config.scenario)
    margin = barrier_margin(scenario, config.collision_risk)
    quantile = NormalDist().inv_cdf(1.0 - config.collision_risk)
    chance_z = quantile if config.safety == "chance" else None  # closed_loop_loss's chance_z
    ckpt = Path(checkpoint) if checkpoint is not None else None
    run = _Run.begin(start, config, ckpt, resume)
    writer = SummaryWriter(str(logdir)) if logdir is not None else None
    if writer is not None:
        writer.add_text("config", config_markdown({**config.to_dict(), "margin_m": margin}), 0)
    x0 = torch.tensor(scenario.initial_state, dtype=torch.float32).expand(config.batch, 3)
    started = time.perf_counter()
    if run.iteration == 0:
        record = run.validate(scenario, config, {})
        if on_validation:
            on_validation(record)
    bar = tqdm(total=config.iterations, initial=run.iteration, disable=not progress)
    while run.iteration < config.iterations:
        train = _update(run, scenario, config, x0, margin, chance_z)
        bar.update(1)
        bar.set_postfix(cost=f"{train['cost']:.3f}", barrier=f"{train['barrier']:.3f}")
        for key, value in train.items() if writer is not None else ():
            writer.add_scalar(f"finetune/{key}", value, run.iteration)  # type: ignore[union-attr]
        if run.iteration % config.val_every and run.iteration != config.iterations:
            continue
        record = run.validate(scenario, config, train)
        if writer is not None:
            rate = record["val"]["colliding_seeds"] / (config.val_seeds * 4)
            writer.add_scalar("finetune/val_collision_rate", rate, run.iteration)
            writer.add_scalar("finetune/val_mean_stage_cost", record["val"]["score"], run.iteration)
        if ckpt is not None:
            run.save(ckpt, config)
        if on_validation:
            on_validation(record)
        if _gave_up(run, config):
            done = run.iteration >= config.iterations  # no update left to restart for
            if config.retry_lr_factor is None or run.retried_at is not None or done:
                break
            run.restart(start, config.lr * config.retry_lr_factor)
            if writer is not None:
                writer.add_text("finetune/retried", f"at update {run.iteration}", 0)
    bar.close()
    if writer is not None:
        writer.close()
    kept = copy.deepcopy(start).float()
    kept.load_state_dict(run.best_state)
    seconds = time.perf_counter() - started
    passed = not math.isinf(run.best_score)
    return FinetuneResult(
        kept.eval(), run.history, run.selected, margin, seconds, passed, run.retried_at
    )


def _gave_up(run: _Run, config: FinetuneConfig) -> bool:
    """No network has passed validation after ``config.give_up_after`` updates (counted from
    the restart, if there was one)."""
    limit = config.give_up_after
    if limit is None or not math.isinf(run.best_score):
        return False
    return run.iteration - (run.retried_at or 0) >= limit


def training_record(result: FinetuneResult, config: FinetuneConfig) -> dict[str, Any]:
    """The ``finetune`` entry of the exported file's ``training`` metadata."""
    return {
        "config": config.to_dict(),
        "barrier_margin_m": result.margin,
        "selected_iteration": result.selected_iteration,
        "kept_passed_validation": result.passed,
        "retried_at": result.retried_at,
        "seconds": result.seconds,
        "validation": [
            {"iteration": h["iteration"], "kept": h["kept"], **h["val"]} for h in result.history
        ],
    }


def validation_warning(record: dict[str, Any], name: str = "the file") -> str | None:
    """None if the kept network of a :func:`training_record` passed validation; else one line
    saying that no network did and that ``name`` holds the starting network, with its figures."""
    kept = [
        v for v in record.get("validation", []) if v["iteration"] == record["selected_iteration"]
    ]
    if not kept or kept[0]["passed"]:
        return None

    def collided(val: Mapping[str, Any]) -> str:
        runs = ", ".join(f"{k}: {v['colliding_seeds']}" for k, v in val["runs"].items())
        return f"{runs} of {record['config']['val_seeds']} each"

    updates = max(v["iteration"] for v in record["validation"])
    planned = record["config"]["iterations"]
    ran = f"{updates} updates" if updates >= planned else f"{updates} of {planned} updates"
    ran += "" if updates >= planned else " (it stopped there: give_up_after)"
    if record.get("retried_at") is not None:
        ran += f", restarting from the start at a smaller step at update {record['retried_at']}"
    head = f"no fine-tuned network passed validation in {ran}: {name} holds the "
    fallback = record.get("shield_fallback")
    if fallback and fallback["chosen"]:
        shielded = fallback["validation"]
        if shielded["passed"]:
            return (
                f"{head}starting network behind the predictive safety shield (kind "
                f"mlp-shielded), which passes validation; without it its validation seeds "
                f"collided ({collided(kept[0])})"
            )
        return (
            f"{head}starting network behind the predictive safety shield (kind mlp-shielded), "
            f"whose validation seeds still collided ({collided(shielded)}; without the shield "
            f"{collided(kept[0])})"
        )
    return f"{head}starting network, whose validation seeds collided ({collided(kept[0])})"


def _validation_order(val: Mapping[str, Any], scenario: Scenario) -> tuple[bool, int, int, float]:
    """The key :func:`shield_fallback` compares validations by (lower is better)."""
    own = val["runs"][f"{scenario.plant}@1"]["colliding_seeds"]
    return (not val["passed"], own, val["colliding_seeds"], val["score"])


def shield_fallback(
    policy: MLPPolicy, scenario: Scenario, config: FinetuneConfig, bare: Mapping[str, Any]
) -> tuple[ShieldConfig | None, dict[str, Any]]:
    """Validate ``policy`` behind the safety shield (:class:`ShieldConfig` defaults) and say
    whether to export it that way: it is chosen when its validation orders before ``bare`` (the
    bare network's :func:`_validation`) by (failed, colliding seeds on the own plant at 1×,
    colliding seeds in all runs, score). Returns (the shield if chosen else None, the record
    {"config", "validation", "chosen"} for the training metadata)."""
    from torchctrl.distill.network import deployable

    shield = ShieldConfig()
    with torch_threads(config.threads or torch.get_num_threads()):
        val = _validation(deployable(policy, True, shield), scenario, config)
    chosen = _validation_order(val, scenario) < _validation_order(bare, scenario)
    record = {"config": dataclasses.asdict(shield), "validation": val, "chosen": chosen}
    return (shield if chosen else None), record


def _start_order(val: Mapping[str, Any], scenario: Scenario) -> tuple[bool, int, int, float]:
    """The key :func:`choose_start` ranks starts by (lower is better): a start that passes
    validation before one that fails; among passing starts the lower score (each has met the
    same collision allowance, so the cheaper one is as safe by the rule that keeps the
    fine-tuning's updates); among failing ones the one nearer to passing: fewer colliding
    seeds in all runs, then on the own plant at 1×, then the lower score."""
    if val["passed"]:
        return (False, 0, 0, val["score"])
    own = val["runs"][f"{scenario.plant}@1"]["colliding_seeds"]
    return (True, val["colliding_seeds"], own, val["score"])


def choose_start(
    candidates: Sequence[str | Path], config: FinetuneConfig, scenario: Scenario | None = None
) -> tuple[Path, dict[str, Any]]:
    """The ``.state.pt`` among ``candidates`` whose network's validation (:func:`_validation`,
    the fine-tuning's own) ranks first by :func:`_start_order`: passing before failing, then
    the cheaper of the passing ones, or for failing ones (colliding seeds in all runs, on the
    own plant at 1×, score); the earlier one on a tie. One candidate is returned without a
    validation. Returns (it, {path: validation})."""
    paths = [Path(c) for c in candidates]
    if len(paths) == 1:
        return paths[0], {}
    scenario = scenario or load_scenario(config.scenario)
    validations: dict[str, Any] = {}
    with torch_threads(config.threads or torch.get_num_threads()):
        for path in paths:
            validations[str(path)] = _validation(load_mlp_state(path, scenario), scenario, config)
    best = min(paths, key=lambda p: _start_order(validations[str(p)], scenario))
    return best, validations


def start_note(summary: Mapping[str, Any], name: str = "the file") -> str | None:
    """One line naming the start :func:`choose_start` picked among several (``summary``: the
    pipeline's finetune stage summary, with ``start`` and ``start_validations``) and each
    candidate's validation; None with one candidate."""
    validations = summary.get("start_validations") or {}
    start = summary.get("start")
    if start is None or len(validations) < 2:
        return None

    def described(path: str, val: Mapping[str, Any]) -> str:
        label = f"`{Path(path).name.removesuffix('.state.pt')}`"
        if val["passed"]:
            return f"{label} passes at a mean stage cost of {val['score']:.3f}"
        runs = ", ".join(
            f"{run} {result['colliding_seeds']}"
            for run, result in val["runs"].items()
            if result["colliding_seeds"]
        )
        return f"{label} fails (colliding seeds: {runs})"

    chosen = Path(start).name.removesuffix(".state.pt")
    parts = "; ".join(described(path, val) for path, val in validations.items())
    return (
        f"{name} was fine-tuned from `{chosen}`, the student that ranks first on the "
        f"fine-tuning's validation seeds (a pass before a failure; of two passes the cheaper, "
        f"of two failures the one with fewer colliding seeds): {parts}"
    )


def distilled_file(state_path: str | Path) -> Path:
    """The policy file a ``.state.pt`` sits beside (``mlp.state.pt`` → ``mlp.pt``)."""
    path = Path(state_path)
    return path.with_name(path.name.removesuffix(".state.pt") + ".pt")


def existing_policy(out: Path, scenario: Scenario) -> torch.jit.ScriptModule | None:
    """The TorchScript MLP policy at ``out`` if it loads, is of ``scenario`` and has its
    ``.pt2`` beside it; else None (no file, another kind or task: nothing to compare)."""
    from torchctrl.export import PolicyFileError, load_policy

    if not (out.is_file() and out.with_suffix(".pt2").is_file()):
        return None
    try:
        loaded = load_policy(out)
        same_task = Scenario.from_dict(loaded.meta["scenario"]) == scenario
    except (PolicyFileError, ConfigError, KeyError, TypeError, ValueError):
        return None
    kinds = (KIND, SHIELDED_KIND)
    return loaded.module if loaded.meta.get("kind") in kinds and same_task else None


def kept_existing_message(summary: Mapping[str, Any], name: str = "the file") -> str | None:
    """One line saying that ``name`` kept the policy that was already there (None if not)."""
    kept = summary.get("kept_existing")
    if not kept:
        return None
    new = kept["new_validation"]
    new_text = f"{new['score']:.3f}" if new["passed"] else "a network that failed validation"
    return (
        f"{name} is the policy that was already there, not the one this run fine-tuned: it "
        f"passes the same validation at a mean stage cost of {kept['validation']['score']:.3f} "
        f"on the validation seeds, against {new_text} (FinetuneConfig.keep_better)"
    )


def finetune_and_export(
    start: str | Path,
    out: str | Path,
    config: FinetuneConfig,
    logdir: str | Path | None = None,
    checkpoint: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
) -> dict[str, Any]:
    """Fine-tune ``start`` (a ``.state.pt``), export the kept network to ``out`` (+ ``.pt2``,
    ``.state.pt``; training record with the distilled file's), return a JSON-ready summary
    (its ``warning``: :func:`validation_warning`, None when the kept network passed). With
    :attr:`FinetuneConfig.keep_better`, a better policy already at ``out``
    (:func:`existing_policy`) stays and nothing is written: the summary's ``kept_existing``
    holds both validations."""
    from torchctrl.distill.network import export_mlp
    from torchctrl.export import PolicyFileError, load_policy

    scenario, out = load_scenario(config.scenario), Path(out)
    checkpoint = Path(checkpoint) if checkpoint is not None else out.with_suffix(".ckpt")
    start_net = load_mlp_state(start, scenario)
    result = finetune(start_net, config, scenario, logdir, checkpoint, resume, progress)
    kept = next((h for h in result.history if h["iteration"] == result.selected_iteration), None)
    shield, fallback = None, None
    if config.shield_fallback and not result.passed and kept is not None and scenario.obstacles:
        shield, fallback = shield_fallback(result.policy, scenario, config, kept["val"])
    previous = existing_policy(out, scenario) if config.keep_better else None
    if previous is not None and kept is not None:
        with torch_threads(config.threads or torch.get_num_threads()):
            old = _validation(previous, scenario, config)
        new = fallback["validation"] if fallback and shield else kept["val"]
        if old["passed"] and (not new["passed"] or old["score"] < new["score"]):
            summary: dict[str, Any] = {"out": str(out), "pt2": str(out.with_suffix(".pt2"))}
            summary |= {"seconds": result.seconds, "selected_iteration": result.selected_iteration}
            summary["kept_existing"] = {"validation": old, "new_validation": new}
            summary["warning"] = kept_existing_message(summary, str(out))
            return summary
    record = training_record(result, config) | {"shield_fallback": fallback}
    training: dict[str, Any] = {"finetune": record, "start": str(start)}
    try:
        training["distilled"] = load_policy(distilled_file(start)).meta.get("training")
    except PolicyFileError:
        training["distilled"] = None
    pt, pt2 = export_mlp(result.policy, out, scenario, training, shield=shield)
    state = pt.with_name(pt.stem + ".state.pt")
    atomic_write(state, lambda tmp: torch.save(mlp_state_payload(result.policy), str(tmp)))
    return {
        **{"out": str(pt), "pt2": str(pt2), "state": str(state), "seconds": result.seconds},
        **{"selected_iteration": result.selected_iteration, "barrier_margin_m": result.margin},
        "kept_passed_validation": result.passed,
        "shielded": shield is not None,
        "warning": validation_warning(training["finetune"], str(pt)),
        "start_validation": result.history[0]["val"] if result.history else None,
        "kept_validation": kept["val"] if kept else None,
        "shield_validation": fallback["validation"] if fallback else None,
    }
