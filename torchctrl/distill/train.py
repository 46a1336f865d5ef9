"""Distillation: behaviour cloning on CEC demonstrations, then DAgger rounds.

Each phase fits :class:`~torchctrl.distill.network.MLPPolicy` with AdamW (cosine decay, early
stopping on a validation split by episode) to the sample-weighted squared error

    L(θ) = Σ_i s_i Σ_c w_c (tanh(MLP_θ(z_i))_c − ũ_ic)² / Σ_i s_i,   ũ = (u_CEC − u_mid)/u_half

(w = (1, ω weight), s_i = 1 + w_obs·exp(−max(c_i, 0)/ℓ), c_i the clearance). DAgger (Ross et
al., 2011): each round the CEC labels the current MLP's rollouts and the MLP is retrained on the
aggregate; the phase with the best held-out :func:`score_against` is kept (seeds ∉ 0 … 99).
"""

from __future__ import annotations

import copy
import io
import math
import tempfile
import time
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from torchctrl.cec import CECConfig
from torchctrl.distill.config import DistillConfig
from torchctrl.distill.data import (
    LabelledStates,
    collect_dagger,
    collect_demonstrations,
    dagger_pool,
)
from torchctrl.distill.network import MLPPolicy
from torchctrl.evaluate import evaluate_policy
from torchctrl.io import config_markdown
from torchctrl.metrics import summarize
from torchctrl.parallel import torch_threads
from torchctrl.scenario import ConfigError, Scenario, load_scenario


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

    policy: MLPPolicy  # the selected network (eager, eval mode)
    data: LabelledStates  # the aggregated training data
    phases: list[PhaseResult]
    evals: list[dict[str, Any]]  # per phase: :func:`closed_loop_summary` on held-out seeds
    cec_eval: dict[str, Any]  # the CEC's on the same seeds
    selected: int  # index of the selected phase
    timings_s: dict[str, float] = field(default_factory=dict)
    run_dir: Path | None = None


def check_compatible(scenarios: Sequence[Scenario]) -> None:
    """The training scenarios may differ only in plant and noise (the policy stores one scene)."""
    first = scenarios[0]
    for sc in scenarios[1:]:
        for name in ("reference", "obstacles", "v_bounds", "w_bounds", "robot_radius", "dt"):
            if getattr(sc, name) != getattr(first, name):
                why = "one MLP policy tracks one reference among one set of obstacles"
                differs = f"{sc.name!r} differs from {first.name!r} in {name}"
                raise ConfigError(f"scenarios: {differs}; {why}")


def _split(data: LabelledStates, fraction: float, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample indices (train, val), split by a fixed hash of (episode id, seed): an episode stays
    on its side in every phase (no train→val leakage when DAgger data is added)."""
    mixed = (data.episode * 2654435761 + seed * 97 + 12345) % 1_000_003
    is_val = mixed.double() / 1_000_003 < fraction
    if not bool(is_val.any()) or bool(is_val.all()):  # too few episodes: hold out the last one
        is_val = data.episode == data.episode.max()
        if bool(is_val.all()):  # a single episode: its last samples
            is_val = torch.arange(len(data)) >= int(len(data) * (1 - fraction))
    return torch.nonzero(~is_val).flatten(), torch.nonzero(is_val).flatten()


def _phase_tensors(
    policy: MLPPolicy, data: LabelledStates, config: DistillConfig, set_normalisation: bool
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(z [n, F] normalised features, target [n, 2] in half-range units, weights [n] = 1 +
    w_obs·exp(−max(c, 0)/scale) (c: the last M features' min), train idx, val idx)."""
    with torch.no_grad():
        features = policy.features(data.states, data.k)
        target = policy.from_control(data.controls).clamp(-1.0, 1.0)
    train_idx, val_idx = _split(data, config.val_fraction, config.seed)
    if set_normalisation:
        policy.set_normalisation(features[train_idx])
    with torch.no_grad():
        z = policy.normalised(features)
    m = policy.features.n_obstacles
    weights = torch.ones(features.shape[0])
    if m > 0 and config.obstacle_weight != 0:
        clearance = features[:, -m:].min(dim=1).values.clamp_min(0.0)
        weights = 1.0 + config.obstacle_weight * torch.exp(-clearance / config.obstacle_scale)
    return z, target, weights, train_idx, val_idx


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
    """Train ``policy`` on ``data`` in place: (result, next global epoch step); with
    ``set_normalisation`` μ, σ come from the training split first (BC), else lr × lr_factor."""
    start = time.perf_counter()
    tensors = _phase_tensors(policy, data, config, set_normalisation)
    z, target, sample_w, train_idx, val_idx = tensors
    weights = torch.tensor([1.0, config.omega_weight])
    lr = config.lr * (1.0 if set_normalisation else lr_factor)
    optimiser = torch.optim.AdamW(policy.net.parameters(), lr=lr, weight_decay=config.weight_decay)
    cosine = torch.optim.lr_scheduler.CosineAnnealingLR
    schedule = cosine(optimiser, T_max=config.epochs, eta_min=lr / 20)

    def loss_of(idx: torch.Tensor) -> torch.Tensor:
        pred = policy.head(z[idx])
        w = sample_w[idx]
        per_sample = ((pred - target[idx]).square() * weights).sum(dim=1)
        return (per_sample * w).sum() / w.sum()

    best = (math.inf, 0, copy.deepcopy(policy.net.state_dict()))
    train_loss, epoch = math.inf, 0
    bar = tqdm(range(config.epochs), desc=f"train {name}", disable=not progress, leave=False)
    for epoch in bar:
        policy.train()
        perm = train_idx[torch.randperm(train_idx.numel(), generator=gen)]
        total, count = 0.0, 0
        for batch in perm.split(config.batch_size):
            loss = loss_of(batch)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            total += float(loss.detach()) * batch.numel()
            count += batch.numel()
        train_loss = total / max(count, 1)  # the sample-weighted mean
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
    sizes = (int(train_idx.numel()), int(val_idx.numel()))
    seconds = time.perf_counter() - start
    result = PhaseResult(name, epoch + 1, best[1], train_loss, best[0], *sizes, seconds)
    return result, step + epoch + 1


def closed_loop_summary(
    name: str, policies: Iterable[tuple[Scenario, Any]], seeds: Sequence[int]
) -> dict[str, Any]:
    """Per (scenario, policy) and their mean: course errors, collision rate; plus the rollouts."""
    runs = [
        evaluate_policy((name, policy), [sc], seeds, latency_calls=0) for sc, policy in policies
    ]
    return _summary([rec for (rec,), _ in runs], [rollout for _, (rollout,) in runs])


def cec_summary(
    scenarios: Sequence[Scenario], config: CECConfig, seeds: Sequence[int], where: Any
) -> dict[str, Any]:
    """:func:`closed_loop_summary` of the CEC, a task per seed where ``where`` (a
    :class:`~torchctrl.parallel.ParallelConfig`) says: the same rollouts, bit for bit."""
    from torchctrl.cec.closed_loop import simulate_cec_scenarios

    rollouts = [run[0] for run in simulate_cec_scenarios(scenarios, config, seeds, where)]
    return _summary([summarize(rollout, "cec") for rollout in rollouts], rollouts)


def _summary(records: Sequence[dict[str, Any]], rollouts: list[Any]) -> dict[str, Any]:
    """The summary of records (one per scenario, :func:`torchctrl.metrics.summarize`)."""
    per: dict[str, dict[str, float]] = {}
    for rec in records:
        per[rec["scenario"]] = {
            "err_trans": rec["course"]["err_trans"]["mean"],
            "err_rot": rec["course"]["err_rot"]["mean"],
            "collision_rate": rec["collisions"]["seed_rate"],
            "min_clearance": rec["min_clearance_m"]["min"] if rec["min_clearance_m"] else math.inf,
        }
    mean = {key: float(np.mean([v[key] for v in per.values()])) for key in next(iter(per.values()))}
    return {"per_scenario": per, "mean": mean, "rollouts": rollouts}


def score_against(summary: dict[str, Any], reference: dict[str, Any]) -> float:
    """Lower is better: the worst err/err_CEC over scenarios and both errors + 10 × the summed
    collision rates (evaluation and, where present, safety seeds)."""
    worst, penalty = 0.0, 0.0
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
    scenario: Scenario,
    title: str,
) -> None:
    """A phase's summary scalars, their ratios to the CEC's, and a trajectory figure."""
    import matplotlib.image

    from torchctrl.plotting import plot_trajectories

    for key, value in summary["mean"].items():
        if "min_clearance" not in key:
            writer.add_scalar(f"eval/{key}", value, step)
    for name, values in summary["per_scenario"].items():
        for key, value in values.items():
            writer.add_scalar(f"eval/{name}/{key}", value, step)
        ref = reference["per_scenario"][name]
        for err in ("err_trans", "err_rot"):
            writer.add_scalar(f"eval/{name}/{err}_ratio", values[err] / ref[err], step)
    writer.add_scalar("eval/score", score_against(summary, reference), step)
    with tempfile.TemporaryDirectory() as tmp:
        rollout = summary["rollouts"][0]
        path = Path(tmp) / "traj.png"
        path = plot_trajectories(scenario, rollout, path, title=title, max_paths=4)
        image = matplotlib.image.imread(io.BytesIO(path.read_bytes()), format="png")
    writer.add_image("eval/trajectories", np.asarray(image)[..., :3], step, dataformats="HWC")


def _seeds(first: int, count: int) -> list[int]:
    return list(range(first, first + count))


def _mlp_summary(
    policy: MLPPolicy, scenarios: Sequence[Scenario], config: DistillConfig
) -> dict[str, Any]:
    """The MLP's held-out summary, with ``safety_*`` collision rate and clearance added."""
    pairs = [(sc, policy) for sc in scenarios]
    summary = closed_loop_summary("mlp", pairs, _seeds(config.eval_first_seed, config.eval_seeds))
    if config.safety_seeds:
        seeds = _seeds(config.safety_first_seed, config.safety_seeds)
        safety = closed_loop_summary("mlp", pairs, seeds)
        for name, values in safety["per_scenario"].items():
            summary["per_scenario"][name]["safety_collision_rate"] = values["collision_rate"]
            summary["per_scenario"][name]["safety_min_clearance"] = values["min_clearance"]
        summary["mean"]["safety_collision_rate"] = safety["mean"]["collision_rate"]
    return summary


@contextmanager
def _timed(timings: dict[str, float], key: str) -> Iterator[None]:
    """Adds the seconds spent in the block to ``timings[key]``."""
    start = time.perf_counter()
    yield
    timings[key] = timings.get(key, 0.0) + time.perf_counter() - start


def _patience_ran_out(scores: Sequence[float], patience: int) -> bool:
    """True when the last ``patience`` (≥ 1) phase scores are all ≥ the best one before them."""
    if patience == 0 or len(scores) <= patience:
        return False
    return min(scores[-patience:]) >= min(scores[:-patience])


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
) -> tuple[
    list[PhaseResult],
    list[dict[str, Any]],
    list[float],
    list[dict[str, torch.Tensor]],
    LabelledStates,
]:
    """BC (round 0), then DAgger rounds (MLP rolled out, CEC labels), each trained and evaluated,
    until ``dagger_rounds`` or ``dagger_patience`` ends them: (phases, their summaries, their
    scores, their state dicts, the aggregated data)."""
    phases: list[PhaseResult] = []
    evals: list[dict[str, Any]] = []
    snapshots: list[dict[str, torch.Tensor]] = []
    step = 0
    base_state: dict[str, torch.Tensor] = {}
    beta, where = config.dagger_beta, config.labelling(scenarios, cec_config)
    scores: list[float] = []
    with dagger_pool(scenarios, beta, cec_config, where) as pool:  # its processes serve every round
        for rnd in range(config.dagger_rounds + 1):
            if _patience_ran_out(scores, config.dagger_patience):
                writer.add_text("distill/dagger_stopped", f"before round {rnd}", 0)
                break
            if rnd > 0:
                with _timed(timings, "collect_dagger"):
                    first = config.dagger_first_seed + (rnd - 1) * config.dagger_seeds
                    seeds = _seeds(first, config.dagger_seeds)
                    with torch.no_grad():
                        learner = torch.jit.script(copy.deepcopy(policy).eval())
                    new, _ = collect_dagger(
                        scenarios, learner, seeds, beta, cec_config, progress, pool=pool
                    )
                    data = data.concat(new)
                writer.add_scalar("distill/dataset_size", len(data), rnd)
                if not config.warm_start_rounds:
                    policy.net.load_state_dict(base_state)
            lr_factor = config.finetune_lr_factor if rnd > 0 and config.warm_start_rounds else 1.0
            name = f"dagger{rnd}" if rnd > 0 else "bc"
            with _timed(timings, "train"):
                result, step = fit(
                    policy, data, config, gen, writer, step, name, rnd == 0, progress, lr_factor
                )
            phases.append(result)
            with _timed(timings, "mlp_eval"):
                evals.append(_mlp_summary(policy, scenarios, config))
            snapshots.append(copy.deepcopy(policy.state_dict()))
            title = f"MLP after DAgger round {rnd}" if rnd > 0 else "MLP after behaviour cloning"
            _log_eval(writer, evals[-1], cec_eval, rnd, scenarios[0], title)
            scores.append(score_against(evals[-1], cec_eval))
            if rnd == 0:
                base_state = copy.deepcopy(policy.net.state_dict())
    return phases, evals, scores, snapshots, data


def distill(
    config: DistillConfig,
    demos: LabelledStates | None = None,
    logdir: str | Path = "runs",
    progress: bool = True,
) -> DistillResult:
    """BC (on ``demos`` or fresh CEC demonstrations), then DAgger, logged under ``logdir``; the
    labelling CEC (``config.teacher()``) is the reference of the phase scores.
    ``config.threads`` holds only for the call (torch's thread count is restored)."""
    with torch_threads(config.threads):
        return _distill(config, demos, logdir, progress)


def _distill(
    config: DistillConfig, demos: LabelledStates | None, logdir: str | Path, progress: bool
) -> DistillResult:
    """:func:`distill`'s work, on the thread count it set."""
    t0 = time.perf_counter()
    torch.manual_seed(config.seed)
    gen = torch.Generator().manual_seed(config.seed)
    scenarios = [load_scenario(s) for s in config.scenarios]
    check_compatible(scenarios)
    cec_config = config.teacher()
    timings: dict[str, float] = {}
    run_dir = Path(logdir) / f"distill_{time.strftime('%Y%m%d-%H%M%S')}_seed{config.seed}"
    writer = SummaryWriter(str(run_dir))
    extra = {"cec": cec_config.__dict__, "demos": "given" if demos else "collect"}
    writer.add_text("config", config_markdown({**config.to_dict(), **extra}), 0)
    if demos is None:
        with _timed(timings, "collect_demonstrations"):
            sizes = (config.demo_episodes, config.demo_steps, config.demo_seed, config.workers)
            where = config.parallel()
            demos = collect_demonstrations(scenarios, *sizes, cec_config, progress, where)
    data = demos
    writer.add_scalar("distill/dataset_size", len(data), 0)
    policy = MLPPolicy(scenarios[0], config.network)
    with _timed(timings, "cec_reference_eval"):
        eval_seeds = _seeds(config.eval_first_seed, config.eval_seeds)
        where = config.labelling(scenarios, cec_config)  # a pool where the labels are costly
        cec_eval = cec_summary(scenarios, cec_config, eval_seeds, where)
        for name, values in cec_eval["per_scenario"].items():
            for key, value in values.items():
                writer.add_text(f"eval/cec/{name}/{key}", f"{value:.4f}", 0)
    phases, evals, scores, snapshots, data = _train_phases(
        policy, data, scenarios, config, cec_config, cec_eval, gen, writer, timings, progress
    )
    selected = int(np.argmin(scores))
    policy.load_state_dict(snapshots[selected])
    policy.eval()
    summary = f"{phases[selected].name} (score {scores[selected]:.4f})"
    writer.add_text("distill/selected_phase", summary, 0)
    writer.close()
    timings["total"] = time.perf_counter() - t0
    return DistillResult(policy, data, phases, evals, cec_eval, selected, timings, run_dir)
