"""The GPI pipeline behind ``torchctrl gpi``: build the MDP, solve, checkpoint, export, evaluate.

tqdm bars for the build and the sweeps; TensorBoard under ``logdir/run_name`` (``gpi/*``: the
residuals, policy changes, value range, timings, the configuration); ``convergence.png``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from torchctrl.gpi.checkpoint import check_compatible, load_checkpoint, save_checkpoint
from torchctrl.gpi.grid import Grid, GridConfig
from torchctrl.gpi.policy import GpiTabularPolicy
from torchctrl.gpi.solver import SolverConfig, SolveResult, SweepInfo, bellman_residual, solve
from torchctrl.gpi.transitions import MDPConfig, TransitionModel, build_transitions, mdp_margin
from torchctrl.io import dataclass_from_dict, plain_config
from torchctrl.scenario import ConfigError, Scenario, load_scenario, require_int


@dataclass(frozen=True)
class GpiConfig:
    """Everything a ``torchctrl gpi`` run needs (file sections: [grid], [mdp], [solver])."""

    scenario: str = "seed"
    """Scenario the MDP is built on: a preset name or a .toml/.json scenario file."""
    grid: GridConfig = field(default_factory=GridConfig)
    """The state grid and the action set."""
    mdp: MDPConfig = field(default_factory=MDPConfig)
    """Transition model and penalties."""
    solver: SolverConfig = field(default_factory=SolverConfig)
    """Method, discount, tolerances."""
    seed: int = 0
    """Seed of torch's generator for the run."""
    device: str = "cpu"
    """Where the MDP is built and solved ("cpu" or "cuda")."""
    out: str = "checkpoints/gpi.pt"
    """The exported TorchScript policy."""
    checkpoint: str | None = None
    """Solver checkpoint path (default: ``out`` with the suffix ``.state.pt``)."""
    resume: str | None = None
    """Resume from this solver checkpoint (same grid and scenario only)."""
    logdir: str = "runs"
    """TensorBoard root; each run writes to logdir/run_name."""
    run_name: str | None = None
    """Run directory name (default: gpi-<UTC time>)."""
    lookahead: bool = True
    """Exported policy mode: one-step lookahead over interpolated V (True) or nearest cell."""
    lookahead_margin: float | None = None
    """Lookahead's collision back-off (m): collision_cost · Σ_{plant, obstacle} P(next clearance
    < this) per candidate. None: lookahead_margin_sigmas · max(σx, σy)."""
    lookahead_margin_sigmas: float = 2.0
    """z of the derived back-off z·σ_p (crossed by one step of noise with probability 1 − Φ(z))."""
    lookahead_collision_cost: float | None = None
    """Lookahead's charge per unit collision probability (None: collision_cost + γ·V_lost)."""
    lookahead_grid: tuple[int, int] = (9, 9)
    """Lookahead candidate controls: n_v × n_ω values on linspace over the control bounds."""
    compare_lookahead: bool = True
    """Also evaluate the other mode and record both in the metrics."""
    first_seed: int = 0
    """First noise seed of the closed-loop evaluation: seeds first_seed … first_seed + seeds − 1."""
    seeds: int = 100
    """Number of noise seeds of the closed-loop evaluation (0 = skip the evaluation)."""
    eval_scenarios: str = "auto"
    """Scenarios of the closed-loop evaluation: ``"auto"``, :attr:`scenario` and its other-plant
    twin (for ``seed``: seed and course2025); ``"both"``, seed and course2025; else a comma list
    of presets or scenario files."""
    verify: bool = True
    """Recompute the final Bellman residual in float64 over all layers."""
    progress: bool = True
    """Show tqdm progress bars."""

    def __post_init__(self) -> None:
        if self.device not in ("cpu", "cuda") and not str(self.device).startswith("cuda:"):
            raise ConfigError(f"device: must be 'cpu' or 'cuda[:N]', got {self.device!r}")
        if str(self.device).startswith("cuda") and not torch.cuda.is_available():
            raise ConfigError(f"device: {self.device!r} requested but CUDA is not available")
        require_int(self.seeds, "seeds", 0)
        require_int(self.first_seed, "first_seed", 0)
        if not isinstance(self.seed, int):
            raise ConfigError(f"seed: must be an int, got {self.seed!r}")
        if not self.out:
            raise ConfigError("out: must be a path")
        for name in ("lookahead_margin", "lookahead_collision_cost"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"{name}: must be ≥ 0 or None, got {value!r}")
        sigmas = self.lookahead_margin_sigmas
        if not (isinstance(sigmas, (int, float)) and math.isfinite(sigmas) and sigmas >= 0):
            raise ConfigError(f"lookahead_margin_sigmas: must be ≥ 0, got {sigmas!r}")
        grid = tuple(int(v) for v in self.lookahead_grid)
        if len(grid) != 2 or min(grid) < 1:
            msg = f"lookahead_grid: needs two integers ≥ 1, got {self.lookahead_grid!r}"
            raise ConfigError(msg)
        object.__setattr__(self, "lookahead_grid", grid)

    @property
    def checkpoint_path(self) -> Path:
        out = Path(self.out)
        return Path(self.checkpoint) if self.checkpoint else out.with_name(out.stem + ".state.pt")

    def to_dict(self) -> dict[str, Any]:
        nested = ("grid", "mdp", "solver")
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        top = {k: v for k, v in values.items() if k not in nested}
        return {**top, **{k: plain_config(values[k]) for k in nested}}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> GpiConfig:
        """From a dict like :meth:`to_dict` (e.g. a parsed TOML file); unknown keys fail."""
        return dataclass_from_dict(cls, data)

    def replace(self, **changes: Any) -> GpiConfig:
        return dataclasses.replace(self, **changes)


def lookahead_margin(config: GpiConfig, scenario: Scenario) -> float:
    """The lookahead's back-off in metres: ``lookahead_margin`` if set, else z·max(σx, σy)."""
    if config.lookahead_margin is not None:
        return float(config.lookahead_margin)
    return config.lookahead_margin_sigmas * scenario.position_sigma


def lookahead_candidates(scenario: Scenario, grid: tuple[int, int]) -> torch.Tensor:
    """[n_v·n_ω, 2] candidate controls on a linspace grid over the control bounds."""
    v = torch.linspace(*scenario.v_bounds, grid[0], dtype=torch.float64)
    w = torch.linspace(*scenario.w_bounds, grid[1], dtype=torch.float64)
    return torch.cartesian_prod(v, w)


def make_policy(
    model: TransitionModel,
    result: SolveResult,
    gamma: float,
    lookahead: bool,
    lookahead_grid: tuple[int, int] | None = None,
    lookahead_margin: float | None = None,
    lookahead_collision_cost: float | None = None,
) -> GpiTabularPolicy:
    """The exportable module for a solved MDP; lookahead candidates: the MDP's actions by default,
    collision charge ``lookahead_collision_cost`` (None: collision_cost + γ·V_lost) per unit
    probability at back-off ``lookahead_margin`` (None: the MDP's margin in its "next" mode)."""
    sc, cfg, lost = model.scenario, model.config, model.lost_value(gamma)
    candidates = None if lookahead_grid is None else lookahead_candidates(sc, lookahead_grid)
    charge = lookahead_collision_cost
    if charge is None:
        charge = cfg.collision_cost + gamma * lost
    margin = lookahead_margin
    if margin is None and cfg.collision_mode == "next":
        margin = mdp_margin(sc, cfg, model.grid)
    next_collision = None if margin is None else (charge, margin)
    tables = (result.policy.cpu(), result.values.cpu(), gamma, lost, lookahead, candidates)
    return GpiTabularPolicy(sc, model.grid, *tables, next_collision=next_collision)


def plot_convergence(
    history: Sequence[SweepInfo | Mapping[str, Any]],
    path: str | Path,
    title: str = "GPI convergence",
) -> Path:
    """Bellman residual (log scale) against the sweep number, as a PNG at ``path``."""
    from torchctrl.plotting import pyplot, save_figure

    plt = pyplot()
    rows = [h if isinstance(h, Mapping) else dataclasses.asdict(h) for h in history]
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    styles = {
        "improve": ("o-", "Bellman residual (improvement, float32)"),
        "improve64": ("s-", "Bellman residual (improvement, float64)"),
        "eval": ("x", "policy-evaluation residual"),
    }
    floor = 1e-12
    for kind, (style, label) in styles.items():
        pts = [(r["index"], max(r["residual"], floor)) for r in rows if r["kind"] == kind]
        if pts:
            xs, ys = zip(*pts, strict=True)
            ax.semilogy(xs, ys, style, label=label)
    ax.set_xlabel("sweep (backward over all time layers)")
    ax.set_ylabel("‖TV − V‖∞  (exact 0 drawn at 1e-12)")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    return save_figure(fig, path)


def _metrics_entry(records: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    return {
        rec["scenario"]: {
            "course": {k: rec["course"][k] for k in ("err_trans", "err_rot")},
            "aligned": {k: rec["aligned"][k] for k in ("err_trans", "err_rot")},
            "collisions": {k: rec["collisions"][k] for k in ("steps", "seeds", "seed_rate")},
            "min_clearance_m": rec["min_clearance_m"],
            "latency_us": rec.get("latency_us"),
            "controller_ms_batch": rec["controller_ms"],
        }
        for rec in records
    }


def _solve_logged(
    model: TransitionModel,
    config: GpiConfig,
    writer: Any,
    values0: torch.Tensor | None,
    policy0: torch.Tensor | None,
) -> SolveResult:
    """:func:`solve` with a tqdm bar and every sweep logged to TensorBoard."""
    from tqdm import tqdm

    sweeps = tqdm(desc="solve (sweeps)", disable=not config.progress, unit="sweep")

    def on_sweep(info: SweepInfo) -> None:
        step = info.index
        tag = "gpi/eval_residual" if info.kind == "eval" else "gpi/bellman_residual"
        writer.add_scalar(tag, info.residual, step)
        if info.kind != "eval" and info.policy_changes >= 0:
            writer.add_scalar("gpi/policy_changes", info.policy_changes, step)
        values = {"value_min": info.v_min, "value_max": info.v_max, "value_mean": info.v_mean}
        for tag, value in {**values, "seconds_per_sweep": info.seconds}.items():
            writer.add_scalar(f"gpi/{tag}", value, step)
        sweeps.update(1)
        residual = f"{info.residual:.2e}"
        sweeps.set_postfix(kind=info.kind, residual=residual, changes=info.policy_changes)

    result = solve(model, config.solver, values=values0, policy=policy0, on_sweep=on_sweep)
    sweeps.close()
    writer.add_scalar("gpi/solve_s", result.solve_s, 0)
    return result


def _solve_summary(
    model: TransitionModel, result: SolveResult, config: GpiConfig
) -> dict[str, Any]:
    """The solve's record (with the float64 residual check if ``config.verify``)."""
    summary: dict[str, Any] = {
        "converged": result.converged,
        "bellman_residual": result.residual,
        "improvements": result.improvements,
        "backups": result.backups,
        "eval_backups": result.eval_backups,
        "build_s": model.build_s,
        "solve_s": result.solve_s,
        "nnz": model.nnz,
        "mdp_bytes": model.nbytes,
        "resumed_from": config.resume,
        "history": [dataclasses.asdict(h) for h in result.history],
    }
    if config.verify:
        t0 = time.perf_counter()
        residual = bellman_residual(model, result.values, config.solver.gamma)
        summary["bellman_residual_float64"] = residual
        summary["verify_s"] = time.perf_counter() - t0
    return summary


def _training_record(
    config: GpiConfig, grid: Grid, scenario: Scenario, solve_summary: dict[str, Any]
) -> dict[str, Any]:
    """The ``training`` section of the exported policy's metadata (derived values resolved)."""
    return {
        "config": config.to_dict(),
        "grid": {
            "shape": list(grid.shape),
            "period": grid.period,
            "actions": grid.n_actions,
            "fingerprint": grid.fingerprint(),
        },
        "mode": "lookahead" if config.lookahead else "nearest",
        "lookahead_candidates": list(config.lookahead_grid) if config.lookahead else None,
        "lookahead_margin": lookahead_margin(config, scenario) if config.lookahead else None,
        "mdp_margin": mdp_margin(scenario, config.mdp, grid),
        "x_range": [float(grid.x_nodes[0]), float(grid.x_nodes[-1])],
        "y_range": [float(grid.y_nodes[0]), float(grid.y_nodes[-1])],
        "lookahead_collision_cost": config.lookahead_collision_cost if config.lookahead else None,
        "solve": {k: v for k, v in solve_summary.items() if k != "history"},
    }


def _evaluate_exported(
    config: GpiConfig,
    scenario: Scenario,
    mode: str,
    other_module: GpiTabularPolicy | None,
    writer: Any,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Closed-loop evaluation of the exported file (and of the other mode, if given) on
    ``config.eval_scenarios`` (``"auto"``: ``scenario``, the training one, and its twin): the
    metrics written into the file and the records; logs the errors and collision rates."""
    from torchctrl.evaluate import evaluate_policy, scenarios_from_arg
    from torchctrl.export import load_policy

    seeds = list(range(config.first_seed, config.first_seed + config.seeds))
    scenarios = scenarios_from_arg(config.eval_scenarios, scenario)
    modules = [(mode, load_policy(config.out).module)]
    if other_module is not None:
        other = "nearest" if mode == "lookahead" else "lookahead"
        modules.append((other, torch.jit.freeze(torch.jit.script(other_module).eval())))
    metrics: dict[str, Any] = {
        "evaluated_with": "torchctrl.evaluate.evaluate_policy (batched kinematic simulator)",
        "seeds": [config.first_seed, config.first_seed + config.seeds - 1],
        "metrics_note": "course: x_{k+1} vs r_k (report Table I); aligned: x_k vs r_k",
    }
    all_records: list[dict[str, Any]] = []
    for name, module in modules:
        records = evaluate_policy((f"gpi-{name}", module), scenarios, seeds)[0]
        metrics[name] = _metrics_entry(records)
        all_records += records
    for rec in all_records:
        prefix = f"eval/{rec['policy']}/{rec['scenario']}"
        writer.add_scalar(f"{prefix}/course_err_trans", rec["course"]["err_trans"]["mean"], 0)
        writer.add_scalar(f"{prefix}/course_err_rot", rec["course"]["err_rot"]["mean"], 0)
        writer.add_scalar(f"{prefix}/collision_rate", rec["collisions"]["seed_rate"], 0)
    return metrics, all_records


def train(config: GpiConfig) -> dict[str, Any]:
    """Build, solve, checkpoint, export and evaluate; returns a JSON-ready summary."""
    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    from torchctrl.export import policy_meta, save_policy, update_policy_metrics
    from torchctrl.io import config_markdown
    from torchctrl.metrics import format_table

    torch.manual_seed(config.seed)
    scenario = load_scenario(config.scenario)
    grid = Grid(config.grid, scenario)
    run_name = config.run_name or time.strftime("gpi-%Y%m%d-%H%M%S", time.gmtime())
    run_dir = Path(config.logdir) / run_name
    writer = SummaryWriter(str(run_dir))
    writer.add_text("gpi/config", config_markdown(config), 0)
    writer.add_text("gpi/grid", grid.describe(), 0)
    values0 = policy0 = None
    if config.resume:
        ckpt = load_checkpoint(config.resume)
        check_compatible(ckpt, grid, scenario, config.resume)
        values0, policy0 = ckpt["values"], ckpt["policy"].long()
    quiet = not config.progress
    bar = tqdm(total=grid.period, desc="build MDP (layers)", disable=quiet, leave=False)
    model = build_transitions(scenario, grid, config.mdp, device=config.device, progress=bar.update)
    bar.close()
    writer.add_scalar("gpi/build_s", model.build_s, 0)
    writer.add_scalar("gpi/nnz", model.nnz, 0)
    result = _solve_logged(model, config, writer, values0, policy0)
    solve_summary = _solve_summary(model, result, config)
    save_checkpoint(
        config.checkpoint_path,
        values=result.values,
        policy=result.policy,
        grid=grid,
        scenario=scenario,
        config=config.to_dict(),
        solve=solve_summary,
    )
    title = f"GPI convergence, {grid.describe()}"
    png = plot_convergence(result.history, run_dir / "convergence.png", title=title)
    training = _training_record(config, grid, scenario, solve_summary)
    margin = lookahead_margin(config, scenario)
    settings = (config.lookahead_grid, margin, config.lookahead_collision_cost)
    module = make_policy(model, result, config.solver.gamma, config.lookahead, *settings)
    other = None
    if config.compare_lookahead:
        other = make_policy(model, result, config.solver.gamma, not config.lookahead, *settings)
    save_policy(module, config.out, policy_meta("gpi-tabular", scenario, training, {}))
    summary: dict[str, Any] = {
        "out": config.out,
        "checkpoint": str(config.checkpoint_path),
        "run_dir": str(run_dir),
        "convergence_png": str(png),
        "solve": training["solve"],
        "grid": training["grid"],
        "mode": training["mode"],
    }
    del model  # free the MDP before the closed-loop evaluation
    if config.seeds > 0:
        metrics, records = _evaluate_exported(config, scenario, training["mode"], other, writer)
        update_policy_metrics(config.out, metrics)
        summary["metrics"] = metrics
        summary["table"] = format_table(records)
    writer.flush()
    writer.close()
    return summary
