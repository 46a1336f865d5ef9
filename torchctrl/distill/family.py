"""One network for a family of scenarios: trained on many random scenarios, exported for any.

The distilled MLP's inputs (:class:`~torchctrl.distill.features.SceneFeatures`) are already in
the robot frame, so one network can serve every scenario of the same robot once two things
that differ between scenarios become inputs of a fixed size:

* **The obstacles**, padded to ``MAX_OBSTACLES`` = 4 slots: a scenario's M obstacles fill slots
  0 … M − 1 and the rest hold *phantoms*, radius-0 obstacles at distance D = R + 5 m from the
  reference's centroid c̄ (R = max_k ‖r_k − c̄‖) at angles 2πj/4, where no trajectory goes. The
  network learns from the data that a far obstacle does not matter.
* **The noise**, through the clearances: slot j's keep-out radius in the features is
  ρ_j + r_robot + z_{1−ε}·σ_p (σ_p = max(σ_x, σ_y), ε = ``noise_risk``), so twice the noise
  reads as obstacles that are nearer by z·σ_p, and the teacher's larger back-off follows it.

Training (:func:`train_family`): CEC rollouts (β = 1) in ``scenarios`` random scenarios, then
``dagger_rounds`` DAgger rounds, each rollout labelled by the CEC, on local processes or Ray.
Export (:func:`export_family`): the family's weights in an :class:`MLPPolicy` built on the
given scenario's reference and padded obstacles, written under the policy contract; no solve
and no training."""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from statistics import NormalDist
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from torchctrl.distill.config import DistillConfig, NetworkConfig
from torchctrl.distill.data import LabelledStates, collect_dagger
from torchctrl.distill.finetune import load_tagged, network_config
from torchctrl.distill.network import MLPPolicy, export_mlp
from torchctrl.io import atomic_write, provenance
from torchctrl.parallel import ParallelConfig
from torchctrl.policies.shield import ShieldConfig
from torchctrl.random_scenario import random_scenario
from torchctrl.scenario import ConfigError, Scenario, require, require_int

FAMILY_FORMAT = "torchctrl-family/1"
MAX_OBSTACLES = 4
PHANTOM_MARGIN_M = 5.0  # phantoms sit this far beyond the reference's farthest point
_WEIGHTS = ("net", "feature_mean", "feature_std")  # what the family file holds of a member
_SHARED = ("dt", "robot_radius", "v_bounds", "w_bounds")  # what every member must share
DEFAULT_SHIELD = ShieldConfig()


@dataclass(frozen=True)
class FamilyConfig:
    """``torchctrl family train``: the scenarios, the rollouts and the network."""

    scenarios: int = 40
    """Random training scenarios ``random_scenario(first_scenario + i)``, i < scenarios."""
    first_scenario: int = 100_000
    """Seed of the first one (far from the small seeds users and the benchmark draw)."""
    seeds: int = 3
    """Noise seeds per scenario and round (the CEC drives in round 0, the network after)."""
    dagger_rounds: int = 3
    """DAgger rounds after the CEC's own rollouts."""
    first_seed: int = 60_000
    """First rollout seed (a new block of ``seeds`` every round)."""
    noise_risk: float = 1e-3
    """ε: the features' keep-out radius grows by z_{1−ε}·σ_p (the module docstring)."""
    distill: DistillConfig = field(
        default_factory=lambda: DistillConfig(
            network=NetworkConfig(hidden=(128, 128)), epochs=80, patience=12
        )
    )
    """Network, teacher (``teacher_collision_risk``) and training settings (``lr``, ``epochs``, …)."""
    seed: int = 0
    """Seed of the network initialisation, the data split and the minibatch order."""
    backend: Literal["local", "ray"] = "local"
    """Where the CEC-labelled rollouts run: local processes or Ray."""
    workers: int = 2
    """Local processes or Ray actors (one compiled NLP per scenario each)."""
    address: str | None = None
    """Ray only: the cluster to join (None: ``RAY_ADDRESS``, or a local Ray)."""

    def __post_init__(self) -> None:
        for name, low in (("scenarios", 1), ("seeds", 1), ("dagger_rounds", 0)):
            require_int(getattr(self, name), name, low)
        for name in ("first_scenario", "first_seed", "seed"):
            require_int(getattr(self, name), name, 0)
        risk = self.noise_risk
        require(0 < risk < 0.5, "noise_risk", f"must be in (0, 0.5), got {risk!r}")
        require(isinstance(self.distill, DistillConfig), "distill", "must be a DistillConfig")
        ParallelConfig(self.backend, self.workers, self.address)  # validates the three


def family_obstacles(scenario: Scenario, noise_risk: float) -> np.ndarray:
    """[MAX_OBSTACLES, 3] (x, y, radius): the scenario's obstacles, radius + z_{1−ε}·σ_p, then
    the phantoms (module docstring). More than ``MAX_OBSTACLES`` obstacles: ConfigError."""
    obstacles = scenario.obstacle_array().reshape(-1, 3).astype(np.float64)
    if obstacles.shape[0] > MAX_OBSTACLES:
        raise ConfigError(
            f"obstacles: the family network takes at most {MAX_OBSTACLES}, "
            f"{scenario.name} has {obstacles.shape[0]}"
        )
    sigma = scenario.position_sigma
    inflated = obstacles.copy()
    inflated[:, 2] += NormalDist().inv_cdf(1.0 - noise_risk) * sigma
    ref = scenario.reference_table()[:, :2]
    centre = ref.mean(axis=0)
    reach = float(np.linalg.norm(ref - centre, axis=1).max()) + PHANTOM_MARGIN_M
    angles = 2 * math.pi * np.arange(obstacles.shape[0], MAX_OBSTACLES) / MAX_OBSTACLES
    phantoms = np.stack(
        [centre[0] + reach * np.cos(angles), centre[1] + reach * np.sin(angles), 0 * angles], 1
    )
    return np.concatenate([inflated, phantoms.reshape(-1, 3)])


def family_member(scenario: Scenario, network: NetworkConfig, noise_risk: float) -> MLPPolicy:
    """An (untrained) :class:`MLPPolicy` on the scenario's reference and padded obstacles."""
    return MLPPolicy(scenario, network, obstacles=family_obstacles(scenario, noise_risk))


class _GivenFeatures(nn.Module):
    """The training set's features, computed beforehand under each sample's own scenario:
    ``fit`` asks for the features of the whole set once, in its order."""

    def __init__(self, features: torch.Tensor, n_obstacles: int) -> None:
        super().__init__()
        self.table, self.n_obstacles = features, n_obstacles

    def forward(self, states: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        if states.shape[0] != self.table.shape[0]:
            raise ValueError("the features were computed for another training set")
        return self.table


def _load_weights(member: MLPPolicy, source: MLPPolicy) -> MLPPolicy:
    member.net.load_state_dict(source.net.state_dict())
    member.feature_mean.copy_(source.feature_mean)
    member.feature_std.copy_(source.feature_std)
    return member.eval()


def _robot(scenario: Scenario) -> dict[str, Any]:
    """What every member of a family shares (:data:`_SHARED`), as saved in the family file."""
    return {name: getattr(scenario, name) for name in _SHARED}


def _check_robot(scenario: Scenario, shared: dict[str, Any]) -> None:
    """ConfigError naming the first :data:`_SHARED` field where ``scenario`` differs."""
    for name, trained in shared.items():
        value = getattr(scenario, name)
        trained = tuple(trained) if isinstance(value, tuple) else trained  # saved lists
        if value != trained:
            raise ConfigError(
                f"{name}: {scenario.name} has {value!r}, the family was trained with {trained!r}"
            )


def _features(members: list[MLPPolicy], data: LabelledStates, per_scenario: int) -> torch.Tensor:
    """[n, F] features of a round's samples, each under its own scenario's member (rollouts are
    numbered scenario-major, ``per_scenario`` each)."""
    owner = data.episode // per_scenario
    out = torch.empty(len(data), members[0].features.n_features)
    with torch.no_grad():
        for i, member in enumerate(members):
            rows = owner == i
            out[rows] = member.features(data.states[rows], data.k[rows])
    return out


def train_family(
    config: FamilyConfig, out: str | Path, logdir: str | Path | None = None, progress: bool = True
) -> dict[str, Any]:
    """Train the family network (module docstring), write ``out`` (``family.state.pt``,
    atomically) and return a JSON-ready summary."""
    from torch.utils.tensorboard import SummaryWriter

    from torchctrl.distill.train import fit

    start, cfg = time.perf_counter(), config.distill
    torch.manual_seed(config.seed)
    gen = torch.Generator().manual_seed(config.seed)
    scenarios = [random_scenario(config.first_scenario + i) for i in range(config.scenarios)]
    for scenario in scenarios:
        _check_robot(scenario, _robot(scenarios[0]))
    members = [family_member(sc, cfg.network, config.noise_risk) for sc in scenarios]
    trainer = family_member(scenarios[0], cfg.network, config.noise_risk)
    where = ParallelConfig(config.backend, config.workers, config.address)
    writer = SummaryWriter(str(logdir)) if logdir is not None else None
    data, features = LabelledStates.empty(), torch.empty(0, trainer.features.n_features)
    rounds, step = [], 0
    for rnd in range(config.dagger_rounds + 1):
        first = config.first_seed + rnd * config.seeds
        seeds = list(range(first, first + config.seeds))
        learners = [torch.jit.script(member) for member in members]
        beta = 1.0 if rnd == 0 else 0.0  # round 0: the CEC drives (demonstrations)
        labelled, rollouts = collect_dagger(
            scenarios, learners, seeds, beta, cfg.teacher(), progress, where
        )
        features = torch.cat([features, _features(members, labelled, config.seeds)])
        data = data.concat(labelled) if len(data) else labelled
        trainer.features = _GivenFeatures(features, MAX_OBSTACLES)  # type: ignore[assignment]
        lr_factor = 1.0 if rnd == 0 else cfg.finetune_lr_factor
        name = "bc" if rnd == 0 else f"dagger{rnd}"
        result, step = fit(
            trainer, data, cfg, gen, writer, step, name, rnd == 0, progress, lr_factor
        )
        members = [_load_weights(member, trainer) for member in members]
        hits = sum(int(r.collisions[:, 1:].any()) for r in rollouts)
        rounds.append({"round": rnd, "samples": len(data), "val_loss": result.val_loss,
                       "driver": "cec" if rnd == 0 else "network", "colliding_rollouts": hits,
                       "rollouts": len(rollouts)})  # fmt: skip
        if writer is not None:
            writer.add_scalar("family/samples", len(data), rnd)
            writer.add_scalar("family/colliding_rollouts", hits / len(rollouts), rnd)
    if writer is not None:
        writer.close()
    save_family(out, trainer, config, scenarios[0], rounds)
    return {"out": str(out), "seconds": time.perf_counter() - start, "rounds": rounds}


def save_family(
    path: str | Path,
    trained: MLPPolicy,
    config: FamilyConfig,
    scenario: Scenario,
    rounds: list[dict[str, Any]],
) -> None:
    """Write ``trained``'s weights (net, normalisation) as a family file, with the robot
    (``scenario``'s Δ, radius and bounds) every exported scenario must share."""
    payload = {
        "format": FAMILY_FORMAT,
        "network": asdict(config.distill.network),
        "state_dict": {
            k: v for k, v in trained.state_dict().items() if k.split(".")[0] in _WEIGHTS
        },
        "config": _plain(config),
        "shared": _robot(scenario),
        "rounds": rounds,
        "provenance": provenance(),
    }
    atomic_write(Path(path), lambda tmp: torch.save(payload, str(tmp)))


def _plain(config: FamilyConfig) -> dict[str, Any]:
    from torchctrl.io import plain_config

    return plain_config(config)  # type: ignore[no-any-return]


def load_family(path: str | Path) -> dict[str, Any]:
    """The payload of a ``family.state.pt`` file (ConfigError if it is not one)."""
    return load_tagged(path, FAMILY_FORMAT, "family state")


def export_family(
    state: str | Path,
    scenario: Scenario,
    out: str | Path,
    shield: ShieldConfig | None = DEFAULT_SHIELD,
    pt2: bool | None = None,
) -> tuple[Path, Path | None]:
    """Write the family network for ``scenario`` as a policy file ``out``, behind the predictive
    safety shield ``shield`` on the scenario's obstacles (None: the bare network, which does not
    keep clear of obstacles it was not trained on), and with ``pt2`` its ``.pt2`` (None: only
    for the bare network: ``torch.export`` traces the shield's unrolled look-ahead with a
    symbolic batch size, which takes longer than the rest of the export)."""
    payload = load_family(state)
    _check_robot(scenario, payload["shared"])
    risk = payload["config"]["noise_risk"]
    member = family_member(scenario, network_config(payload["network"]), risk)
    member.load_state_dict({**member.state_dict(), **payload["state_dict"]})
    training = {"family": {"state": str(state), "config": payload["config"],
                           "rounds": payload["rounds"], "noise_risk": risk,
                           "max_obstacles": MAX_OBSTACLES}}  # fmt: skip
    pt2 = shield is None if pt2 is None else pt2
    return export_mlp(member.eval(), out, scenario, training, shield=shield, pt2=pt2)
