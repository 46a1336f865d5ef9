"""Labelled states for distillation: (state x, step k, the CEC's control u, episode) from CEC
demonstration files or DAgger rollouts; only converged labels (``ok``/``ok_fallback_solver``)."""

from __future__ import annotations

import io
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from torchctrl.cec import CECConfig, CECPolicy
from torchctrl.cec.controller import Guide, cec_guide
from torchctrl.cec.demos import CECDemos, DemoConfig, generate_demos, load_demos
from torchctrl.io import atomic_write
from torchctrl.parallel import ParallelConfig, WorkerPool, parallel_map
from torchctrl.scenario import Scenario
from torchctrl.sim import Policy, Rollout, simulate

DATASET_FORMAT = "torchctrl-distill-states/1"  # format tag of LabelledStates.save files

_GOOD = ("ok", "ok_fallback_solver")
_FIELDS = ("states", "k", "controls", "episode", "info")


@dataclass
class LabelledStates:
    """n labelled samples. Tensors: ``states`` [n, 3] float32 world (x, y, θ), ``k`` [n] int64,
    ``controls`` [n, 2] float32 CEC (v, ω), ``episode`` [n] int64 (a unique id per rollout)."""

    states: torch.Tensor
    k: torch.Tensor
    controls: torch.Tensor
    episode: torch.Tensor
    info: dict[str, Any] = field(default_factory=dict)  # sources, seeds, dropped labels

    def __post_init__(self) -> None:
        n = self.states.shape[0]
        shapes = f"{tuple(self.states.shape)}/{tuple(self.controls.shape)}"
        if self.states.shape != (n, 3) or self.controls.shape != (n, 2):
            raise ValueError(f"states/controls: expected [n, 3]/[n, 2], got {shapes}")
        if self.k.shape != (n,) or self.episode.shape != (n,):
            raise ValueError("k/episode: expected [n] matching states")
        self.states, self.controls = self.states.float(), self.controls.float()
        self.k, self.episode = self.k.long(), self.episode.long()
        if not (torch.isfinite(self.states).all() and torch.isfinite(self.controls).all()):
            raise ValueError("states/controls: contain NaN or infinite values")

    def __len__(self) -> int:
        return int(self.states.shape[0])

    @property
    def n_episodes(self) -> int:
        return int(torch.unique(self.episode).numel())

    @staticmethod
    def empty() -> LabelledStates:
        no_int = torch.empty(0, dtype=torch.int64)
        return LabelledStates(torch.empty(0, 3), no_int, torch.empty(0, 2), no_int)

    def concat(self, other: LabelledStates) -> LabelledStates:
        """Aggregate (DAgger's D ← D ∪ D_i); episode ids of ``other`` are offset to stay unique."""
        offset = int(self.episode.max()) + 1 if len(self) else 0
        info = {"parts": _parts(self.info) + _parts(other.info)}
        episode = other.episode - _min_or_zero(other.episode) + offset
        pairs = ((self.states, other.states), (self.k, other.k), (self.controls, other.controls))
        tensors = [torch.cat(pair) for pair in pairs] + [torch.cat([self.episode, episode])]
        return LabelledStates(*tensors, info)

    def save(self, path: str | Path) -> None:
        """Write a ``.pt`` file (``torch.save`` of plain tensors + info), atomically."""
        payload = {"format": DATASET_FORMAT, **{key: getattr(self, key) for key in _FIELDS}}
        atomic_write(path, lambda tmp: torch.save(payload, str(tmp)))

    @staticmethod
    def load(path: str | Path) -> LabelledStates:
        """Read a file written by :meth:`save`."""
        payload = torch.load(str(path), map_location="cpu", weights_only=True)
        if not isinstance(payload, dict) or payload.get("format") != DATASET_FORMAT:
            raise ValueError(f"{path}: not a {DATASET_FORMAT} file")
        return LabelledStates(*(payload[key] for key in _FIELDS[:4]), payload.get("info", {}))


def _min_or_zero(values: torch.Tensor) -> int:
    return int(values.min()) if values.numel() else 0


def _parts(info: dict[str, Any]) -> list[dict[str, Any]]:
    if "parts" in info:
        return list(info["parts"])
    return [info] if info else []


def from_cec_demos(demos: CECDemos) -> LabelledStates:
    """The converged samples of ``demos``, labelled with the CEC's ``u`` (not the DART one)."""
    keep = demos.optimal_mask()
    t = demos.tensors
    episode = t["episode"].to(torch.int64)[keep]
    info = {"source": "cec_demos", "scenario": demos.scenario.name, "samples": len(demos)}
    info.update(dropped_not_converged=int((~keep).sum()), config=demos.config)
    tensors = (t["state"][keep], t["k"][keep], t["u"][keep], episode - _min_or_zero(episode))
    return LabelledStates(*tensors, info)  # (made float32 / int64 there)


def load_demonstrations(paths: Sequence[str | Path]) -> tuple[LabelledStates, list[Scenario]]:
    """CEC demonstration files: (the aggregated samples, each file's scenario)."""
    out = LabelledStates.empty()
    scenarios = []
    for path in paths:
        demos = load_demos(path)
        scenarios.append(demos.scenario)
        part = from_cec_demos(demos)
        part.info["path"] = str(path)
        out = out.concat(part) if len(out) else part
    return out, scenarios


def collect_demonstrations(
    scenarios: Sequence[Scenario],
    episodes: int,
    steps: int,
    seed: int,
    workers: int = 2,
    cec_config: CECConfig | None = None,
    progress: bool = True,
    parallel: ParallelConfig | None = None,
) -> LabelledStates:
    """:func:`~torchctrl.cec.demos.generate_demos` in every scenario (i with seed ``seed + i``;
    on ``parallel``'s backend, when given, else ``workers`` local processes)."""
    out = LabelledStates.empty()
    where = parallel or ParallelConfig(workers=workers)
    for i, scenario in enumerate(scenarios):
        sizes = {"episodes": episodes, "steps": steps, "seed": seed + i, "workers": where.workers}
        sizes |= {"backend": where.backend, "address": where.address}
        cfg = DemoConfig(scenario=scenario.name, cec=cec_config or CECConfig(), **sizes)
        part = from_cec_demos(generate_demos(cfg, scenario=scenario, progress=progress))
        out = out.concat(part) if len(out) else part
    return out


class _DAggerDriver:
    """Applies the learner's control (the CEC's w.p. β), recording the CEC's label per state."""

    def __init__(self, learner: Policy, cec: CECPolicy, beta: float, seed: int) -> None:
        self.learner, self.cec, self.beta = learner, cec, beta
        self.gen = torch.Generator().manual_seed(seed)
        self.labels: list[torch.Tensor] = []

    def __call__(self, state: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        label = self.cec(state, k)
        self.labels.append(label)
        if self.beta >= 1.0:
            return label
        u = self.learner(state, k)
        if self.beta > 0.0:
            use_cec = torch.rand(state.shape[0], generator=self.gen) < self.beta
            u = torch.where(use_cec[:, None], label, u)
        return u


def _learner_payload(learner: Policy) -> bytes | Policy:
    """What a worker process receives: a TorchScript module's bytes, else the object itself."""
    if isinstance(learner, torch.jit.ScriptModule):
        buffer = io.BytesIO()
        torch.jit.save(learner, buffer)
        return buffer.getvalue()
    return learner


def _dagger_worker(args: tuple[list[dict[str, Any]], float, CECConfig | None, list[Guide]]):
    """A worker process's DAgger rollout of (scenario index, seed, learner payload): one CEC per
    scenario, kept over the rounds of a :class:`~torchctrl.parallel.WorkerPool`; the learner of
    the latest payload per scenario stays loaded."""
    scenario_dicts, beta, cec_config, guides = args
    scenarios = [Scenario.from_dict(d) for d in scenario_dicts]
    cecs = [
        CECPolicy(scenario, cec_config, record=True, guide=guide)
        for scenario, guide in zip(scenarios, guides, strict=True)
    ]
    loaded: dict[int, tuple[bytes, Policy]] = {}

    def learner_of(index: int, payload: bytes | Policy) -> Policy:
        if not isinstance(payload, bytes):
            return payload
        if index not in loaded or loaded[index][0] != payload:
            loaded[index] = (payload, torch.jit.load(io.BytesIO(payload)))
        return loaded[index][1]

    def run(item: tuple[int, int, bytes | Policy]) -> tuple[Rollout, torch.Tensor, list[str]]:
        index, seed, payload = item
        cec = cecs[index]
        cec.reset()
        driver = _DAggerDriver(learner_of(index, payload), cec, beta, seed=seed * 31 + index)
        rollout = simulate(scenarios[index], driver, [seed])
        return rollout, torch.stack(driver.labels, dim=1)[0], [s.status for s in cec.solutions[0]]

    return run


def _worker_args(
    scenarios: Sequence[Scenario], beta: float, cec_config: CECConfig | None
) -> tuple[list[dict[str, Any]], float, CECConfig | None, list[Guide]]:
    """The workers' arguments: the scenarios, β, the CEC and each scenario's guide, solved here
    once (:func:`~torchctrl.cec.controller.cec_guide`)."""
    guides = [cec_guide(s, cec_config or CECConfig()) for s in scenarios]
    return ([s.to_dict() for s in scenarios], beta, cec_config, guides)


def dagger_pool(
    scenarios: Sequence[Scenario],
    beta: float = 0.0,
    cec_config: CECConfig | None = None,
    parallel: ParallelConfig | None = None,
) -> WorkerPool:
    """A :class:`~torchctrl.parallel.WorkerPool` for several :func:`collect_dagger` rounds on the
    same scenarios, β and CEC (``pool=``): its processes and their CECs start once."""
    args = _worker_args(scenarios, beta, cec_config)
    return WorkerPool(_dagger_worker, args, parallel or ParallelConfig(workers=1))


def collect_dagger(
    scenarios: Sequence[Scenario],
    learner: Policy | Sequence[Policy],
    seeds: Sequence[int],
    beta: float = 0.0,
    cec_config: CECConfig | None = None,
    progress: bool = True,
    parallel: ParallelConfig | None = None,
    pool: WorkerPool | None = None,
) -> tuple[LabelledStates, list[Rollout]]:
    """One DAgger round: ``u[B, 2] = learner(state[B, 3], k[B])`` (or one learner per scenario)
    drives, the CEC labels; one rollout per (scenario, seed), scenario-major, run where
    ``parallel`` says (default: here), or on ``pool`` (a :func:`dagger_pool` of the same
    scenarios, β and CEC: the same labels). With β > 0, seed s of scenario i draws its mixing from a
    generator seeded s·31 + i; with β = 1 the CEC drives (demonstrations)."""
    out = LabelledStates.empty()
    counts: Counter[str] = Counter()
    items = [(i, int(seed)) for i in range(len(scenarios)) for seed in seeds]
    if isinstance(learner, Sequence):
        payloads = [_learner_payload(one) for one in learner]
    else:
        payloads = [_learner_payload(learner)] * len(scenarios)  # serialised once
    if len(payloads) != len(scenarios):
        raise ValueError(f"learner: {len(payloads)} learners for {len(scenarios)} scenarios")
    tasks = [(i, seed, payloads[i]) for i, seed in items]
    args = _worker_args(scenarios, beta, cec_config)
    same = pool is not None and pool.worker_args[:3] == args[:3]  # the guides follow from these
    if pool is not None and (pool.make_worker is not _dagger_worker or not same):
        raise ValueError("pool: not a dagger_pool of these scenarios, beta and cec_config")
    bar = tqdm(total=len(items), desc="DAgger rollouts", disable=not progress)
    try:
        if pool is None:
            where = parallel or ParallelConfig(workers=1)
            results = parallel_map(_dagger_worker, args, tasks, where, lambda _: bar.update(1))
        else:
            results = pool.map(tasks, lambda _: bar.update(1))
    finally:
        bar.close()
    for number, (rollout, labels, status) in enumerate(results):
        counts.update(status)
        keep = torch.from_numpy(np.isin(np.array(status), _GOOD))  # converged labels only
        k = torch.arange(labels.shape[0])
        states = rollout.states[0, :-1][keep].to(torch.float32)
        episode = torch.full((int(keep.sum()),), number, dtype=torch.int64)
        part = LabelledStates(states, k[keep], labels[keep].to(torch.float32), episode)
        out = out.concat(part) if len(out) else part
    out.info = {"source": "dagger", "scenarios": [s.name for s in scenarios], "seeds": list(seeds)}
    out.info.update(beta=beta, status_counts=dict(counts))
    return out, [rollout for rollout, _, _ in results]
