"""Demonstrations from the CEC: closed-loop rollouts labelled with the CEC's controls.

:func:`generate_demos`: CEC episodes from perturbed states near r_{k₀}; in DART episodes noise
is added to the *executed* control (recoveries); the label is the CEC's own control.

File format (``torchctrl-cec-demos/1``), one ``torch.save`` dict: ``"format"``, ``"tensors"`` per
labelled state (S samples, T = horizon): ``state`` [S, 3] f64 (θ unwrapped), ``k`` [S] int64
(absolute step), ``error`` [S, 3] f64, ``u`` [S, 2] f64 (the label), ``u_applied`` [S, 2] f64
(u + DART noise, clipped), ``plan_u`` [S, T, 2] / ``plan_x`` [S, T + 1, 3] f32, ``status`` [S]
int8 (into ``"statuses"``), ``max_slack`` [S] f32 (m), ``episode``/``t`` [S] int32, ``dart`` [S]
bool, ``noise_seed`` [S] int64 (noise = ``draw_noise(scenario, noise_seed)``); ``"statuses"``,
``"config"``, ``"scenario"``, ``"timings"`` (``{"solve_ms": [S] f32}``, apart: the tensors depend
on the configuration alone), ``"summary"`` (counts, timing, throughput), ``"provenance"``.
"""

import functools
import json
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from tqdm import tqdm

from torchctrl.cec.config import CECConfig
from torchctrl.cec.controller import STATUSES, CECController, CECSolution, Guide, cec_guide
from torchctrl.io import atomic_write, plain_config, provenance
from torchctrl.metrics import timing_stats
from torchctrl.model import error_state, obstacle_clearance
from torchctrl.parallel import ParallelConfig, parallel_map
from torchctrl.plant import KinematicPlant
from torchctrl.scenario import Scenario, load_scenario, require, require_int
from torchctrl.sim import closed_loop

DEMOS_FORMAT = "torchctrl-cec-demos/1"  # written to and required from demonstration files


@dataclass(frozen=True)
class DemoConfig:
    """What demonstrations to generate."""

    scenario: str = "seed"
    """Preset name or scenario file."""
    episodes: int = 64
    """Number of closed-loop episodes."""
    steps: int = 100
    """Control steps per episode (each is one labelled state)."""
    seed: int = 0
    """Seed of the starts, DART and motion noise (episode e: NumPy generator of (seed, e))."""
    random_phase: bool = True
    """Start each episode at a uniformly random k₀ ∈ [0, period) (else k₀ = 0)."""
    init_pos_std: float = 0.3
    """Std (m) of the initial position around the reference point r_{k₀}."""
    init_heading_std: float = 0.5
    """Std (rad) of the initial heading around the reference heading α_{k₀}."""
    dart_std: tuple[float, float] = (0.1, 0.2)
    """Std of the Gaussian noise added to the executed (v, ω) in DART episodes."""
    dart_fraction: float = 0.5
    """Fraction of the episodes with DART noise (0 disables it)."""
    workers: int = 2
    """Worker processes or Ray actors (1 runs in this process)."""
    backend: Literal["local", "ray"] = "local"
    """Where the episodes run: local processes or Ray (the same demonstrations either way)."""
    address: str | None = None
    """Ray only: the cluster to join (None: ``RAY_ADDRESS``, or a local Ray)."""
    cec: CECConfig = field(default_factory=CECConfig)
    """The controller that labels the states."""

    def __post_init__(self) -> None:
        for name in ("episodes", "steps", "workers"):
            require_int(getattr(self, name), name, 1)
        require_int(self.seed, "seed", 0)
        for name in ("init_pos_std", "init_heading_std"):
            value = getattr(self, name)
            require(math.isfinite(value) and value >= 0, name, f"must be ≥ 0, got {value!r}")
        std = self.dart_std
        ok = len(std) == 2 and all(math.isfinite(v) and v >= 0 for v in std)
        require(ok, "dart_std", f"needs 2 values ≥ 0 (v, ω), got {std!r}")
        object.__setattr__(self, "dart_std", tuple(float(v) for v in std))
        ok = 0.0 <= self.dart_fraction <= 1.0
        require(ok, "dart_fraction", f"must be in [0, 1], got {self.dart_fraction!r}")
        require(isinstance(self.cec, CECConfig), "cec", "must be a CECConfig")
        ParallelConfig(self.backend, self.workers, self.address)  # validates the three

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-compatible dict."""
        return plain_config(self)  # type: ignore[no-any-return]


@dataclass(frozen=True)
class CECDemos:
    """A loaded demonstration file (the module docstring's keys; tensors also as attributes)."""

    tensors: dict[str, torch.Tensor]
    statuses: tuple[str, ...]
    config: dict[str, Any]
    scenario: Scenario
    summary: dict[str, Any]
    provenance: dict[str, Any]

    def __len__(self) -> int:
        return int(self.tensors["u"].shape[0])

    def __getattr__(self, name: str) -> torch.Tensor:
        tensors = self.__dict__.get("tensors", {})
        if name in tensors:
            return tensors[name]
        raise AttributeError(name)

    def optimal_mask(self) -> torch.Tensor:
        """[S] bool: samples whose label comes from a converged NLP solve."""
        good = [i for i, s in enumerate(self.statuses) if s in ("ok", "ok_fallback_solver")]
        return torch.isin(self.tensors["status"].to(torch.int64), torch.tensor(good))


def _run_episode(
    ctrl: CECController, scenario: Scenario, ref: np.ndarray, cfg: DemoConfig, episode: int
) -> dict[str, np.ndarray]:
    """One labelled episode; its generator draws (k₀, x₀), DART or not, its noise, a noise seed."""
    cpu_start = time.process_time()
    rng = np.random.default_rng([cfg.seed, episode])
    std = np.array([cfg.init_pos_std, cfg.init_pos_std, cfg.init_heading_std])
    for _ in range(1000):  # a perturbed start near r_{k₀} whose robot disc is clear
        k0 = int(rng.integers(scenario.period_steps)) if cfg.random_phase else 0
        x0 = ref[k0] + std * rng.standard_normal(3)
        clear = obstacle_clearance(np.array(x0[0]), np.array(x0[1]), scenario)
        if not clear or min(float(c) for c in clear) > 0:
            break
    else:
        raise RuntimeError("could not sample a collision-free initial state in 1000 tries")
    dart = bool(rng.random() < cfg.dart_fraction) and max(cfg.dart_std) > 0
    dart_noise = np.array(cfg.dart_std) * rng.standard_normal((cfg.steps, 2)) if dart else None
    noise_seed = int(rng.integers(2**63 - 1))
    ctrl.reset()
    plant, steps = KinematicPlant(scenario), cfg.steps
    sols: list[CECSolution] = []

    def label(state: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """Label the plant's float64 state; execute the label plus DART noise, clipped."""
        sol = ctrl.solve(plant.states[0].numpy(), int(k[0]))
        u = sol.u if dart_noise is None else sol.u + dart_noise[len(sols)]
        sols.append(sol)
        return torch.from_numpy(np.clip(u, scenario.control_low, scenario.control_high)[None])

    run = closed_loop(plant, label, [noise_seed], steps, torch.from_numpy(x0), first_step=k0)
    out: dict[str, np.ndarray] = {
        "state": run.states[0, :-1].numpy(),
        "k": np.arange(k0, k0 + steps, dtype=np.int64),
        "u": np.stack([s.u for s in sols]),
        "u_applied": run.controls[0].numpy(),
        "plan_u": np.stack([s.plan_u for s in sols]).astype(np.float32),
        "plan_x": np.stack([s.plan_x for s in sols]).astype(np.float32),
        "status": np.array([STATUSES.index(s.status) for s in sols], dtype=np.int8),
        "solve_ms": np.array([s.solve_ms for s in sols], dtype=np.float32),
        "max_slack": np.array([s.max_slack for s in sols], dtype=np.float32),
    }
    out["error"] = np.asarray(error_state(out["state"], ref[out["k"] % scenario.period_steps]))
    out["episode"] = np.full(steps, episode, dtype=np.int32)
    out["t"] = np.arange(steps, dtype=np.int32)
    out["dart"] = np.full(steps, dart, dtype=bool)
    out["noise_seed"] = np.full(steps, noise_seed, dtype=np.int64)
    out["_cpu_s"] = np.array([time.process_time() - cpu_start])
    return out


def _episode_worker(
    args: tuple[dict[str, Any], DemoConfig, Guide],
) -> Callable[[int], dict[str, Any]]:
    """A worker process's episode runner: one CEC (one compiled CasADi NLP) per process, with
    the guide its parent solved (:func:`~torchctrl.cec.controller.cec_guide`)."""
    scenario, cfg = Scenario.from_dict(args[0]), args[1]
    ctrl = CECController(scenario, cfg.cec, guide=args[2])
    return functools.partial(_run_episode, ctrl, scenario, scenario.reference_table(), cfg)


def generate_demos(
    cfg: DemoConfig,
    out: str | Path | None = None,
    scenario: Scenario | None = None,
    progress: bool = True,
) -> CECDemos:
    """Run the episodes in parallel; write the file to ``out`` (``.pt``, atomically) if given."""
    scenario, steps = scenario or load_scenario(cfg.scenario), cfg.steps
    start = time.perf_counter()
    bar = tqdm(total=cfg.episodes * steps, unit="state", desc="cec demos", disable=not progress)
    where = ParallelConfig(cfg.backend, cfg.workers, cfg.address)
    args = (scenario.to_dict(), cfg, cec_guide(scenario, cfg.cec))
    episodes = list(range(cfg.episodes))
    try:
        results = parallel_map(_episode_worker, args, episodes, where, lambda _: bar.update(steps))
    finally:
        bar.close()
    wall = time.perf_counter() - start
    cpu_s = float(sum(float(r.pop("_cpu_s")[0]) for r in results))
    solve_ms = torch.from_numpy(np.concatenate([r.pop("solve_ms") for r in results]))
    tensors = {k: torch.from_numpy(np.concatenate([r[k] for r in results])) for k in results[0]}
    payload = {"format": DEMOS_FORMAT, "tensors": tensors, "statuses": list(STATUSES)}
    payload |= {"config": cfg.to_dict(), "scenario": scenario.to_dict()}
    payload["timings"] = {"solve_ms": solve_ms}
    status, n = tensors["status"].to(torch.int64), len(solve_ms)  # n: labelled states
    summary = {"samples": n, "episodes": cfg.episodes, "wall_s": wall, "states_per_s": n / wall}
    summary |= {"workers": cfg.workers, "worker_cpu_s": cpu_s, "states_per_cpu_s": n / cpu_s}
    summary["projected_states_per_s"] = cfg.workers * n / cpu_s
    summary["status_counts"] = {s: int((status == i).sum()) for i, s in enumerate(STATUSES)}
    summary["solve_ms"] = timing_stats(solve_ms.to(torch.float64).numpy(), 1.0)
    summary["max_slack"] = float(tensors["max_slack"].max())
    summary["dart_samples"] = int(tensors["dart"].sum())
    payload["summary"] = summary
    payload["provenance"] = json.loads(json.dumps(provenance(), default=str))
    if out is not None:
        atomic_write(out, lambda tmp: torch.save(payload, tmp))
    return _from_payload(payload, Path(out) if out is not None else None)


def _from_payload(payload: Mapping[str, Any], path: Path | None) -> CECDemos:
    where = f"{path}: " if path is not None else ""
    if payload.get("format") != DEMOS_FORMAT:
        raise ValueError(f"{where}format {payload.get('format')!r}, expected {DEMOS_FORMAT!r}")
    config, scenario = json.loads(json.dumps(payload["config"])), payload["scenario"]
    tensors, statuses = dict(payload["tensors"]), tuple(payload["statuses"])
    summary, prov = dict(payload["summary"]), dict(payload["provenance"])
    return CECDemos(tensors, statuses, config, Scenario.from_dict(scenario), summary, prov)


def load_demos(path: str | Path) -> CECDemos:
    """Load a demonstration file written by :func:`generate_demos` (checks the format)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such demonstration file")
    payload = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(payload, Mapping):
        raise ValueError(f"{path}: not a torchctrl demonstration file")
    return _from_payload(payload, path)
