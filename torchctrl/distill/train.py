"""Distillation: behaviour cloning on CEC demonstrations, then DAgger rounds.

The learner is :class:`~torchctrl.distill.network.MLPPolicy`. Each training phase minimises

    L(θ) = mean_i Σ_c w_c (tanh(MLP_θ(z_i))_c − ũ_ic)²,   ũ = (u_CEC − u_mid)/u_half ∈ [−1, 1]

(the squashed output against the CEC's control, both in half-range units; w = (1, ω weight))
with AdamW, a cosine learning-rate decay, a validation split by episode (a fixed hash of the
episode id, so an episode never changes sides between phases) and early stopping (the best
validation weights are restored). Samples near an obstacle weigh more (1 + w·exp(−c/ℓ), c the
robot disc's clearance). The input normalisation μ, σ is fixed from the behaviour-cloning
data; each DAgger retraining starts from the behaviour-cloning weights on the aggregated data
(or, with ``warm_start_rounds``, continues from the previous round at a lower learning rate).

DAgger (Ross et al., 2011): round r rolls the current MLP out in the simulator on fresh seeds
of every scenario, a CEC running alongside labels each visited state, the samples are added
to the aggregated data set and the MLP is retrained. After every phase the MLP is evaluated
in closed loop on held-out seeds against the labelling CEC on the same seeds, and on further
"safety" seeds for its collision rate; the phase with the best closed-loop score
(:func:`score_against`: collisions first, then the worst error ratio to the CEC) is kept.
None of these seeds overlap the evaluation seeds 0 … 99 of ``torchctrl eval``.
"""

from __future__ import annotations

import copy
import io
import math
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from torchctrl.cec import CECConfig, CECPolicy
from torchctrl.distill.config import DistillConfig
from torchctrl.distill.data import LabelledStates, collect_dagger, collect_demonstrations
from torchctrl.distill.network import MLPPolicy
from torchctrl.evaluate import evaluate_policy
from torchctrl.io import config_markdown
from torchctrl.scenario import ConfigError, Scenario, load_scenario
from torchctrl.sim import Rollout

__all__ = [
    "PhaseResult",
    "DistillResult",
    "fit",
    "closed_loop_summary",
    "score_against",
    "distill",
    "check_compatible",
]


@dataclass
class PhaseResult:
    """One training phase (behaviour cloning or a DAgger retraining)."""

    name: str
    epochs: int
    best_epoch: int
    train_loss: float
    val_loss: float
    n_train: int
    n_val: int
    seconds: float


@dataclass
class DistillResult:
    """What :func:`distill` produced."""

    policy: MLPPolicy
    """The selected network (eager, eval mode)."""
    data: LabelledStates
    """The aggregated training data."""
    phases: list[PhaseResult]
    evals: list[dict[str, Any]]
    """Per phase: closed-loop summary on the held-out seeds (see :func:`closed_loop_summary`)."""
    cec_eval: dict[str, Any]
    """The CEC on the same held-out seeds."""
    selected: int
    """Index of the selected phase."""
    timings_s: dict[str, float] = field(default_factory=dict)
    run_dir: Path | None = None


def check_compatible(scenarios: Sequence[Scenario]) -> None:
    """All training scenarios must share the reference, obstacles, bounds and robot radius
    (the exported policy stores one of each); only plant and noise may differ."""
    first = scenarios[0]
    for sc in scenarios[1:]:
        for name in ("reference", "obstacles", "v_bounds", "w_bounds", "robot_radius", "dt"):
            if getattr(sc, name) != getattr(first, name):
                raise ConfigError(
                    f"scenarios: {sc.name!r} differs from {first.name!r} in {name}; one MLP "
                    "policy tracks one reference among one set of obstacles"
                )


def _split(data: LabelledStates, fraction: float, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample indices (train, val), split by episode with a fixed hash of (episode id, seed),
    so an episode stays on its side of the split in every phase (no train→val leakage when
    DAgger data is added)."""
    mixed = (data.episode * 2654435761 + seed * 97 + 12345) % 1_000_003
    is_val = mixed.double() / 1_000_003 < fraction
    if not bool(is_val.any()) or bool(is_val.all()):  # too few episodes: hold out the last one
        is_val = data.episode == data.episode.max()
        if bool(is_val.all()):  # a single episode: its last samples
            is_val = torch.arange(len(data)) >= int(len(data) * (1 - fraction))
    return torch.nonzero(~is_val).flatten(), torch.nonzero(is_val).flatten()


def sample_weights(
    policy: MLPPolicy, features: torch.Tensor, config: DistillConfig
) -> torch.Tensor:
    """[n] loss weights 1 + w_obs·exp(−max(c, 0)/scale), c the smallest obstacle clearance of
    the robot disc (the last M features)."""
    m = policy.features.n_obstacles
    if m == 0 or config.obstacle_weight == 0:
        return torch.ones(features.shape[0])
    clearance = features[:, -m:].min(dim=1).values.clamp_min(0.0)
    return 1.0 + config.obstacle_weight * torch.exp(-clearance / config.obstacle_scale)


def _phase_tensors(
    policy: MLPPolicy, data: LabelledStates, config: DistillConfig, set_normalisation: bool
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(z [n, F] normalised features, target [n, 2] in half-range units, sample weights [n],
    train indices, val indices); sets μ, σ from the training split first if asked."""
    with torch.no_grad():
        features = policy.features(data.states, data.k)
        target = policy.from_control(data.controls).clamp(-1.0, 1.0)
    train_idx, val_idx = _split(data, config.val_fraction, config.seed)
    if set_normalisation:
        policy.set_normalisation(features[train_idx])
    with torch.no_grad():
        z = policy.normalised(features)
    return z, target, sample_weights(policy, features, config), train_idx, val_idx


def fit(
    policy: MLPPolicy,
    data: LabelledStates,
    config: DistillConfig,
    gen: torch.Generator,
    writer: SummaryWriter | None = None,
    step: int = 0,
    name: str = "bc",
    set_normalisation: bool = False,
    progress: bool = True,
    lr_factor: float = 1.0,
) -> tuple[PhaseResult, int]:
    """Train ``policy`` on ``data`` (in place); returns (result, next global epoch step).

    ``set_normalisation``: first set μ, σ from the training split (behaviour cloning);
    otherwise the learning rate is ``config.lr × lr_factor`` (fine-tuning).

    Logs ``distill/train_loss`` and ``distill/val_loss`` per epoch (global step = epochs so
    far over all phases).
    """
    start = time.perf_counter()
    z, target, sample_w, train_idx, val_idx = _phase_tensors(
        policy, data, config, set_normalisation
    )
    weights = torch.tensor([1.0, config.omega_weight])
    lr = config.lr * (1.0 if set_normalisation else lr_factor)
    optimiser = torch.optim.AdamW(policy.net.parameters(), lr=lr, weight_decay=config.weight_decay)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(
        optimiser, T_max=config.epochs, eta_min=lr / 20
    )

    def loss_of(idx: torch.Tensor) -> torch.Tensor:
        pred = policy.head(z[idx])
        w = sample_w[idx]
        per_sample = ((pred - target[idx]).square() * weights).sum(dim=1)
        return (per_sample * w).sum() / w.sum()

    best = (math.inf, 0, copy.deepcopy(policy.net.state_dict()))
    train_loss = math.inf
    epoch = 0
    bar = tqdm(range(config.epochs), desc=f"train {name}", disable=not progress, leave=False)
    for epoch in bar:
        policy.train()
        perm = train_idx[torch.randperm(train_idx.numel(), generator=gen)]
        train_loss = _epoch(loss_of, optimiser, perm.split(config.batch_size))
        schedule.step()
        policy.eval()
        with torch.no_grad():
            val_loss = float(loss_of(val_idx))
        if writer is not None:
            writer.add_scalar("distill/train_loss", train_loss, step + epoch)
            writer.add_scalar("distill/val_loss", val_loss, step + epoch)
        bar.set_postfix(train=f"{train_loss:.4f}", val=f"{val_loss:.4f}")
        if val_loss < best[0]:
            best = (val_loss, epoch, copy.deepcopy(policy.net.state_dict()))
        elif config.patience and epoch - best[1] >= config.patience:
            break
    policy.net.load_state_dict(best[2])
    policy.eval()
    if writer is not None:
        writer.add_scalar("distill/best_val_loss", best[0], step + epoch)
    result = PhaseResult(
        name=name,
        epochs=epoch + 1,
        best_epoch=best[1],
        train_loss=train_loss,
        val_loss=best[0],
        n_train=int(train_idx.numel()),
        n_val=int(val_idx.numel()),
        seconds=time.perf_counter() - start,
    )
    return result, step + epoch + 1


def _epoch(
    loss_of: Callable[[torch.Tensor], torch.Tensor],
    optimiser: torch.optim.Optimizer,
    batches: Sequence[torch.Tensor],
) -> float:
    """One pass of optimiser steps over the mini-batches; the sample-weighted mean loss."""
    total, count = 0.0, 0
    for batch in batches:
        loss = loss_of(batch)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        total += float(loss.detach()) * batch.numel()
        count += batch.numel()
    return total / max(count, 1)


def closed_loop_summary(
    name: str, policy: Any, scenarios: Sequence[Scenario], seeds: Sequence[int]
) -> dict[str, Any]:
    """Course-metric means and collision rates per scenario (and their mean), plus the
    records and rollouts of :func:`torchctrl.evaluate.evaluate_policy`."""
    records, rollouts = evaluate_policy((name, policy), scenarios, seeds, latency_calls=0)
    per: dict[str, dict[str, float]] = {}
    for sc, rec in zip(scenarios, records, strict=True):
        per[sc.name] = {
            "err_trans": rec["course"]["err_trans"]["mean"],
            "err_rot": rec["course"]["err_rot"]["mean"],
            "collision_rate": rec["collisions"]["seed_rate"],
            "min_clearance": rec["min_clearance_m"]["min"] if rec["min_clearance_m"] else math.inf,
        }
    mean = {key: float(np.mean([v[key] for v in per.values()])) for key in next(iter(per.values()))}
    return {"per_scenario": per, "mean": mean, "records": records, "rollouts": rollouts}


def score_against(summary: dict[str, Any], reference: dict[str, Any]) -> float:
    """Closed-loop score (lower is better): the worst ratio err/err_CEC over scenarios and both
    errors, plus 10 × the summed collision rates (on the evaluation seeds and, where present,
    ``safety_collision_rate`` on the safety seeds), so a colliding phase never beats a clean
    one."""
    worst = 0.0
    penalty = 0.0
    for name, mine in summary["per_scenario"].items():
        ref = reference["per_scenario"][name]
        worst = max(worst, mine["err_trans"] / ref["err_trans"], mine["err_rot"] / ref["err_rot"])
        penalty += 10.0 * (mine["collision_rate"] + mine.get("safety_collision_rate", 0.0))
    return worst + penalty


def _log_eval(
    writer: SummaryWriter,
    summary: dict[str, Any],
    reference: dict[str, Any],
    step: int,
    scenarios: Sequence[Scenario],
    title: str,
) -> None:
    for key, value in summary["mean"].items():
        if "min_clearance" not in key:
            writer.add_scalar(f"eval/{key}", value, step)
    for name, values in summary["per_scenario"].items():
        for key, value in values.items():
            writer.add_scalar(f"eval/{name}/{key}", value, step)
        ref = reference["per_scenario"][name]
        writer.add_scalar(
            f"eval/{name}/err_trans_ratio", values["err_trans"] / ref["err_trans"], step
        )
        writer.add_scalar(f"eval/{name}/err_rot_ratio", values["err_rot"] / ref["err_rot"], step)
    writer.add_scalar("eval/score", score_against(summary, reference), step)
    _log_figure(writer, scenarios[0], summary["rollouts"][0], step, title)


def _log_figure(
    writer: SummaryWriter, scenario: Scenario, rollout: Rollout, step: int, title: str
) -> None:
    """The trajectory figure of :func:`torchctrl.plotting.plot_trajectories` as an image."""
    import matplotlib.image

    from torchctrl.plotting import plot_trajectories

    with tempfile.TemporaryDirectory() as tmp:
        path = plot_trajectories(
            scenario, rollout, Path(tmp) / "traj.png", title=title, max_paths=4
        )
        image = matplotlib.image.imread(io.BytesIO(path.read_bytes()), format="png")
    writer.add_image("eval/trajectories", np.asarray(image)[..., :3], step, dataformats="HWC")


def _cec_reference(
    scenarios: Sequence[Scenario], cec_config: CECConfig, seeds: Sequence[int], writer: Any
) -> dict[str, Any]:
    """The labelling CEC's closed-loop summary on the held-out seeds (logged as text)."""
    cec_eval = _merge_summaries(
        [
            closed_loop_summary("cec", CECPolicy(sc, cec_config, record=False), [sc], seeds)
            for sc in scenarios
        ]
    )
    for name, values in cec_eval["per_scenario"].items():
        for key, value in values.items():
            writer.add_text(f"eval/cec/{name}/{key}", f"{value:.4f}", 0)
    return cec_eval


def _mlp_summary(
    policy: MLPPolicy, scenarios: Sequence[Scenario], config: DistillConfig
) -> dict[str, Any]:
    """The MLP's closed-loop summary on the held-out seeds, with the collision rate and the
    minimum clearance on the safety seeds added per scenario (``safety_*``)."""
    first = config.eval_first_seed
    seeds = list(range(first, first + config.eval_seeds))
    summary = closed_loop_summary("mlp", policy, scenarios, seeds)
    if config.safety_seeds:
        first = config.safety_first_seed
        safety = closed_loop_summary(
            "mlp", policy, scenarios, list(range(first, first + config.safety_seeds))
        )
        for name, values in safety["per_scenario"].items():
            summary["per_scenario"][name]["safety_collision_rate"] = values["collision_rate"]
            summary["per_scenario"][name]["safety_min_clearance"] = values["min_clearance"]
        summary["mean"]["safety_collision_rate"] = safety["mean"]["collision_rate"]
    return summary


def _add_time(timings: dict[str, float], key: str, start: float) -> None:
    timings[key] = timings.get(key, 0.0) + time.perf_counter() - start


def _dagger_data(
    policy: MLPPolicy,
    scenarios: Sequence[Scenario],
    config: DistillConfig,
    cec_config: CECConfig,
    rnd: int,
    progress: bool,
) -> LabelledStates:
    """Round ``rnd``'s DAgger samples: the current MLP rolled out, the CEC labelling."""
    first = config.dagger_first_seed + (rnd - 1) * config.dagger_seeds
    seeds = list(range(first, first + config.dagger_seeds))
    with torch.no_grad():
        learner = torch.jit.script(copy.deepcopy(policy).eval())
    new, _ = collect_dagger(
        scenarios, learner, seeds, config.dagger_beta, cec_config, progress=progress
    )
    return new


def _train_phases(
    policy: MLPPolicy,
    data: LabelledStates,
    scenarios: Sequence[Scenario],
    config: DistillConfig,
    cec_config: CECConfig,
    cec_eval: dict[str, Any],
    gen: torch.Generator,
    writer: SummaryWriter,
    timings: dict[str, float],
    progress: bool,
) -> tuple[list[PhaseResult], list[dict[str, Any]], list[dict[str, torch.Tensor]], LabelledStates]:
    """Behaviour cloning (round 0), then the DAgger rounds, each trained and evaluated in
    closed loop; returns (phases, their summaries, their state dicts, the aggregated data)."""
    phases: list[PhaseResult] = []
    evals: list[dict[str, Any]] = []
    snapshots: list[dict[str, torch.Tensor]] = []
    step = 0
    base_state: dict[str, torch.Tensor] = {}
    for rnd in range(config.dagger_rounds + 1):
        if rnd > 0:
            start = time.perf_counter()
            data = data.concat(_dagger_data(policy, scenarios, config, cec_config, rnd, progress))
            _add_time(timings, "collect_dagger", start)
            writer.add_scalar("distill/dataset_size", len(data), rnd)
            if not config.warm_start_rounds:
                policy.net.load_state_dict(base_state)
        start = time.perf_counter()
        lr_factor = config.finetune_lr_factor if rnd > 0 and config.warm_start_rounds else 1.0
        name = f"dagger{rnd}" if rnd > 0 else "bc"
        result, step = fit(
            policy, data, config, gen, writer, step, name, rnd == 0, progress, lr_factor
        )
        _add_time(timings, "train", start)
        phases.append(result)
        start = time.perf_counter()
        evals.append(_mlp_summary(policy, scenarios, config))
        _add_time(timings, "mlp_eval", start)
        snapshots.append(copy.deepcopy(policy.state_dict()))
        title = f"MLP after DAgger round {rnd}" if rnd > 0 else "MLP after behaviour cloning"
        _log_eval(writer, evals[-1], cec_eval, rnd, scenarios, title)
        if rnd == 0:
            base_state = copy.deepcopy(policy.net.state_dict())
    return phases, evals, snapshots, data


def distill(
    config: DistillConfig,
    demos: LabelledStates | None = None,
    logdir: str | Path = "runs",
    cec_config: CECConfig | None = None,
    run_name: str | None = None,
    progress: bool = True,
) -> DistillResult:
    """Behaviour cloning (on ``demos``, or on freshly collected demonstrations) then
    ``config.dagger_rounds`` DAgger rounds. Logs to TensorBoard under ``logdir/run_name``.

    ``cec_config`` (default ``config.teacher()``) is the labelling CEC; it is also the reference
    of the per-phase closed-loop scores on the held-out seeds.
    """
    t0 = time.perf_counter()
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    gen = torch.Generator().manual_seed(config.seed)
    scenarios = [load_scenario(s) for s in config.scenarios]
    check_compatible(scenarios)
    cec_config = cec_config or config.teacher()
    timings: dict[str, float] = {}
    run_name = run_name or f"distill_{time.strftime('%Y%m%d-%H%M%S')}_seed{config.seed}"
    run_dir = Path(logdir) / run_name
    writer = SummaryWriter(str(run_dir))
    extra = {"cec": cec_config.__dict__, "demos": "given" if demos else "collect"}
    writer.add_text("config", config_markdown({**config.to_dict(), **extra}), 0)
    if demos is None:
        start = time.perf_counter()
        demos = collect_demonstrations(
            scenarios,
            config.demo_episodes,
            config.demo_steps,
            config.demo_seed,
            config.workers,
            cec_config,
            progress=progress,
        )
        _add_time(timings, "collect_demonstrations", start)
    data = demos
    writer.add_scalar("distill/dataset_size", len(data), 0)
    policy = MLPPolicy(scenarios[0], config.network)
    start = time.perf_counter()
    eval_seeds = list(range(config.eval_first_seed, config.eval_first_seed + config.eval_seeds))
    cec_eval = _cec_reference(scenarios, cec_config, eval_seeds, writer)
    _add_time(timings, "cec_reference_eval", start)
    phases, evals, snapshots, data = _train_phases(
        policy, data, scenarios, config, cec_config, cec_eval, gen, writer, timings, progress
    )
    scores = [score_against(s, cec_eval) for s in evals]
    selected = int(np.argmin(scores))
    policy.load_state_dict(snapshots[selected])
    policy.eval()
    writer.add_text(
        "distill/selected_phase", f"{phases[selected].name} (score {scores[selected]:.4f})", 0
    )
    writer.flush()
    writer.close()
    timings["total"] = time.perf_counter() - t0
    return DistillResult(
        policy=policy,
        data=data,
        phases=phases,
        evals=evals,
        cec_eval=cec_eval,
        selected=selected,
        timings_s=timings,
        run_dir=run_dir,
    )


def _merge_summaries(parts: Sequence[dict[str, Any]]) -> dict[str, Any]:
    per: dict[str, dict[str, float]] = {}
    records: list[Any] = []
    rollouts: list[Any] = []
    for part in parts:
        per.update(part["per_scenario"])
        records += part["records"]
        rollouts += part["rollouts"]
    mean = {key: float(np.mean([v[key] for v in per.values()])) for key in next(iter(per.values()))}
    return {"per_scenario": per, "mean": mean, "records": records, "rollouts": rollouts}
