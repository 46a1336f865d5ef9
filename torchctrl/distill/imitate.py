"""Distil any policy file into the MLP: behaviour cloning on its closed loops, then DAgger.

The CEC distillation (:mod:`torchctrl.distill.train`) labels every state by solving the CEC's
NLP. A policy file under ``docs/policy.md``'s contract (``gpi.pt``, or any other) labels a
whole batch of states in one call, so the same BC + DAgger loop costs seconds of labelling.
With π_T the teacher and π_φ the network:

1. **BC.** The teacher's closed loops x_{k+1} = f(x_k, π_T(x_k, k)) + w_k on the scenario's
   plant and on the other plant model: ``episodes`` noise seeds each at the scenario's noise
   and ``robust_episodes`` at ``robust_noise_scale`` times it. Samples (x_k, k, π_T(x_k, k)).
2. **DAgger**, ``dagger_rounds`` times: π_φ's own closed loops (``dagger_episodes`` seeds per
   plant, the scenario's noise), every visited state labelled by π_T; the samples are added
   and π_φ is trained further on all of them.

The network, the loss (:func:`torchctrl.distill.train.fit`) and its settings are those of
``training`` (a :class:`DistillConfig`; its CEC and demonstration fields are not used). The
exported file is an ``"mlp"`` policy; its ``.state.pt`` is a start for ``torchctrl finetune``."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from torchctrl.distill.config import DistillConfig
from torchctrl.distill.data import LabelledStates
from torchctrl.distill.network import MLPPolicy
from torchctrl.model import other_plant
from torchctrl.parallel import torch_threads
from torchctrl.robustness import scaled
from torchctrl.scenario import ConfigError, Scenario, load_scenario, require, require_int


@dataclass(frozen=True)
class ImitationConfig:
    """BC on a policy file's closed loops, then DAgger labelled by it (module docstring)."""

    teacher: str = "checkpoints/gpi.pt"
    """The policy file to imitate (TorchScript, ``docs/policy.md``), made for ``scenario``."""
    scenario: str = "seed"
    """The task (preset or file); it must be the teacher file's scenario."""
    episodes: int = 48
    """BC: the teacher's closed loops per plant at the scenario's noise."""
    robust_episodes: int = 24
    """BC: the teacher's closed loops per plant at ``robust_noise_scale`` times the noise (they
    visit states farther from the teacher's usual path)."""
    robust_noise_scale: float = 1.25
    """The noise multiple of the ``robust_episodes``."""
    dagger_rounds: int = 3
    """DAgger rounds after BC."""
    dagger_episodes: int = 24
    """The network's own closed loops per plant and round, labelled by the teacher."""
    first_seed: int = 10_000
    """Noise seeds: BC first_seed + i, the robust ones first_seed + 1000 + i, round r's
    first_seed + 10000·(r + 1) + i (disjoint from the evaluation seeds 0 … 99 and the
    fine-tuning's validation seeds 900000 …)."""
    training: DistillConfig = field(default_factory=DistillConfig)
    """The network and its training (``network``, ``epochs``, ``patience``, ``batch_size``,
    ``lr``, ``weight_decay``, ``omega_weight``, ``obstacle_weight``, ``obstacle_scale``,
    ``val_fraction``, ``finetune_lr_factor`` for the DAgger rounds, ``seed``, ``threads``)."""

    def __post_init__(self) -> None:
        for name, low in (("episodes", 1), ("robust_episodes", 0), ("dagger_rounds", 0)):
            require_int(getattr(self, name), name, low)
        require_int(self.dagger_episodes, "dagger_episodes", 1)
        require_int(self.first_seed, "first_seed", 0)
        scale = self.robust_noise_scale
        require(scale > 0, "robust_noise_scale", f"must be > 0, got {scale!r}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def load_teacher(path: str | Path, scenario: Scenario) -> tuple[torch.nn.Module, dict[str, Any]]:
    """The teacher's module and meta; a file made for another scenario is refused."""
    from torchctrl.export import load_policy

    loaded = load_policy(path)
    try:
        made_for = Scenario.from_dict(loaded.meta["scenario"])
    except (KeyError, TypeError, ValueError, ConfigError) as exc:
        raise ConfigError(f"teacher: {path} does not record its scenario ({exc})") from None
    if made_for != scenario:
        raise ConfigError(
            f"teacher: {path} is a policy for scenario {made_for.name!r}, not {scenario.name!r}"
        )
    return loaded.module, loaded.meta


def labelled_rollouts(
    teacher: torch.nn.Module,
    actor: torch.nn.Module,
    scenario: Scenario,
    seeds: list[int],
    noise_scale: float,
    first_episode: int,
) -> LabelledStates:
    """``actor``'s closed loops on both plants, every state x_k (k < T) labelled π_T(x_k, k);
    episode ids first_episode + i (own plant) and first_episode + len(seeds) + i (the other)."""
    from torchctrl.sim import simulate

    parts = []
    for index, plant in enumerate((scenario.plant, other_plant(scenario.plant))):
        task = scaled(dataclasses.replace(scenario, plant=plant), noise_scale)
        with torch.no_grad():
            rollout = simulate(task, actor, seeds)
            batch, steps = rollout.controls.shape[:2]
            states = rollout.states[:, :steps].reshape(-1, 3).float()
            k = (torch.arange(steps) + rollout.first_step).repeat(batch)
            controls = rollout.controls.reshape(-1, 2) if actor is teacher else teacher(states, k)
        first = first_episode + index * len(seeds)
        episode = (first + torch.arange(batch)).repeat_interleave(steps)
        parts.append((states, k, controls.float(), episode))
    return LabelledStates(*(torch.cat([p[i] for p in parts]) for i in range(4)))


def imitate(
    config: ImitationConfig, progress: bool = True
) -> tuple[MLPPolicy, dict[str, Any], Scenario]:
    """Train the network of the module docstring: (network, summary, scenario)."""
    from torchctrl.distill.train import fit

    scenario = load_scenario(config.scenario)
    teacher, meta = load_teacher(config.teacher, scenario)
    training = config.training
    started = time.perf_counter()
    with torch_threads(training.threads):
        seeds = list(range(config.first_seed, config.first_seed + config.episodes))
        data = labelled_rollouts(teacher, teacher, scenario, seeds, 1.0, 0)
        if config.robust_episodes:
            first = config.first_seed + 1000
            robust = list(range(first, first + config.robust_episodes))
            more = labelled_rollouts(teacher, teacher, scenario, robust, config.robust_noise_scale,
                                     2 * config.episodes)  # fmt: skip
            data = data.concat(more)
        torch.manual_seed(training.seed)
        gen = torch.Generator().manual_seed(training.seed)
        network = MLPPolicy(scenario, training.network)
        phase, step = fit(network, data, training, gen, set_normalisation=True, progress=progress)
        phases = [dataclasses.asdict(phase)]
        episode = 2 * (config.episodes + config.robust_episodes)
        for round_ in range(config.dagger_rounds):
            first = config.first_seed + 10_000 * (round_ + 1)
            seeds = list(range(first, first + config.dagger_episodes))
            network.eval()
            data = data.concat(labelled_rollouts(teacher, network, scenario, seeds, 1.0, episode))
            episode += 2 * config.dagger_episodes
            phase, step = fit(network, data, training, gen, step=step, name=f"dagger{round_ + 1}",
                              progress=progress, lr_factor=training.finetune_lr_factor)  # fmt: skip
            phases.append(dataclasses.asdict(phase))
    summary = {
        "teacher": str(config.teacher),
        "teacher_kind": meta.get("kind"),
        "samples": len(data),
        "phases": phases,
        "seconds": time.perf_counter() - started,
    }
    return network.eval(), summary, scenario


def imitate_and_export(
    config: ImitationConfig, out: str | Path, progress: bool = True
) -> dict[str, Any]:
    """:func:`imitate`, then ``out`` (+ ``.pt2``, ``.state.pt``); returns a JSON-ready summary."""
    from torchctrl.distill.finetune import mlp_state_payload
    from torchctrl.distill.network import export_mlp
    from torchctrl.io import atomic_write

    network, summary, scenario = imitate(config, progress)
    training = {"imitation": {"config": config.to_dict(), **summary}}
    pt, pt2 = export_mlp(network, out, scenario, training)
    state = pt.with_name(pt.stem + ".state.pt")
    atomic_write(state, lambda tmp: torch.save(mlp_state_payload(network), str(tmp)))
    return {"out": str(pt), "pt2": str(pt2), "state": str(state), **summary}
