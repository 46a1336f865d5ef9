"""Configuration of the distilled MLP policy (:class:`NetworkConfig`: features and layers) and
of its training (:class:`DistillConfig`: behaviour cloning + DAgger). Frozen and validated:
invalid values raise :class:`torchctrl.scenario.ConfigError` naming the field."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

from torchctrl.scenario import Scenario, require, require_int

ACTIVATIONS = ("tanh", "silu", "relu", "elu")  # hidden-layer activations


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


@dataclass(frozen=True)
class NetworkConfig:
    """The MLP's inputs and layers (saved in the checkpoint's ``meta.json``)."""

    ref_offsets: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 6, 8, 10, 12, 15)
    """Reference steps j (strictly increasing from 0) whose r_{k+j}, α_{k+j} are inputs."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden-layer widths."""
    activation: Literal["tanh", "silu", "relu", "elu"] = "silu"
    """Hidden-layer activation."""
    feature_clip: float = 20.0
    """Normalised inputs are clamped to ±this (keeps absurd states finite)."""

    def __post_init__(self) -> None:
        offsets = tuple(self.ref_offsets)
        ok = len(offsets) >= 1 and all(_is_int(o) for o in offsets)
        require(ok, "ref_offsets", f"needs ≥ 1 integer, got {self.ref_offsets!r}")
        require(offsets[0] == 0, "ref_offsets", f"must start with 0, got {offsets!r}")
        increasing = all(b > a for a, b in zip(offsets, offsets[1:], strict=False))
        require(increasing, "ref_offsets", f"must be strictly increasing, got {offsets!r}")
        object.__setattr__(self, "ref_offsets", offsets)
        hidden = tuple(self.hidden)
        ok = len(hidden) >= 1 and all(_is_int(h) and h >= 1 for h in hidden)
        require(ok, "hidden", f"needs ≥ 1 positive integer width, got {self.hidden!r}")
        object.__setattr__(self, "hidden", hidden)
        message = f"must be one of {ACTIVATIONS}, got {self.activation!r}"
        require(self.activation in ACTIVATIONS, "activation", message)
        clip = self.feature_clip
        require(math.isfinite(clip) and clip > 0, "feature_clip", f"must be > 0, got {clip!r}")


# DistillConfig's integer fields and their minimums, then its real fields and their ranges
_INT_MINIMUMS: tuple[tuple[tuple[str, ...], int], ...] = (
    (("seed", "demo_seed", "dagger_first_seed", "eval_first_seed"), 0),
    (("safety_seeds", "safety_first_seed"), 0),
    (("demo_episodes", "demo_steps", "workers", "eval_seeds", "epochs", "batch_size"), 1),
    (("threads", "teacher_guide_stride"), 1),
    (("dagger_rounds", "dagger_seeds", "dagger_patience", "patience"), 0),
)

_REAL_RANGES: tuple[tuple[str, Callable[[float], bool], str], ...] = (
    ("teacher_collision_risk", lambda v: 0 < v < 0.5, "in (0, 0.5)"),
    ("dagger_beta", lambda v: 0.0 <= v <= 1.0, "in [0, 1]"),
    ("val_fraction", lambda v: 0.0 < v < 0.5, "in (0, 0.5)"),
    ("lr", lambda v: v > 0, "> 0"),
    ("omega_weight", lambda v: v > 0, "> 0"),
    ("obstacle_scale", lambda v: v > 0, "> 0"),
    ("finetune_lr_factor", lambda v: v > 0, "> 0"),
    ("obstacle_weight", lambda v: v >= 0, "≥ 0"),
    ("weight_decay", lambda v: v >= 0, "≥ 0"),
)


@dataclass(frozen=True)
class DistillConfig:
    """Behaviour cloning on CEC demonstrations, then DAgger (defaults: the shipped mlp.pt)."""

    network: NetworkConfig = field(default_factory=NetworkConfig)
    """The exported network."""
    scenarios: tuple[str, ...] = ("seed", "course2025")
    """Training scenarios (presets or files sharing reference, obstacles, bounds); policy: 1st."""
    seed: int = 0
    """Seed of the network initialisation, the data split and the minibatch order."""
    demo_episodes: int = 48
    """CEC demonstration episodes per scenario when collecting (``--collect``)."""
    demo_steps: int = 100
    """Control steps per demonstration episode."""
    demo_seed: int = 10_000
    """Seed of the demonstration episodes (scenario i uses demo_seed + i)."""
    workers: int = 2
    """Worker processes for collecting the demonstrations (one CasADi solver each), and Ray
    actors for the DAgger labelling."""
    backend: Literal["local", "ray"] = "local"
    """Where the demonstrations and the DAgger labelling run: local processes (the labelling in
    this process) or Ray (``pip install -e '.[ray]'``). The results do not depend on it."""
    address: str | None = None
    """Ray only: the cluster to join (None: ``RAY_ADDRESS``, or a local Ray)."""
    teacher_collision_risk: float = 1e-7
    """ε of the labelling CEC: stricter than the CEC's, leaving room for the imitation error."""
    teacher_guide_stride: int = 1
    """The labelling CEC's ``guide_stride``: 1, every guided solve at every step, so that
    neighbouring labels come from the same local minimum (the closed-loop CEC's default 2 lets
    a step keep the warm chain's plan)."""
    dagger_rounds: int = 6
    """DAgger rounds after behaviour cloning (0: behaviour cloning only)."""
    dagger_seeds: int = 12
    """MLP rollouts per scenario and DAgger round, each labelled by the CEC."""
    dagger_patience: int = 2
    """DAgger stops after this many rounds in a row whose held-out phase score (worst error
    ratio to the CEC + 10 × collision rates) is no lower than the best so far; the best phase
    is kept either way (0: every round runs). The default is chosen from the score sequences of
    recorded runs (README, "DAgger stops when it stops helping")."""
    dagger_first_seed: int = 20_000
    """First DAgger rollout seed (a new block of seeds every round)."""
    dagger_beta: float = 0.0
    """DAgger mixing β: per-step probability that the CEC drives instead of the MLP."""
    eval_seeds: int = 16
    """Held-out seeds per scenario for the closed-loop evaluation after each round."""
    eval_first_seed: int = 30_000
    """First held-out evaluation seed."""
    safety_seeds: int = 64
    """Further held-out seeds per scenario for the MLP's collision rate after each phase."""
    safety_first_seed: int = 50_000
    """First of those seeds."""
    val_fraction: float = 0.15
    """Fraction of the episodes held out for validation (split by episode, not by sample)."""
    epochs: int = 300
    """Maximum epochs per training phase (behaviour cloning and each DAgger retraining)."""
    patience: int = 30
    """Early stopping after this many epochs without a better validation loss."""
    batch_size: int = 512
    """Minibatch size."""
    lr: float = 3e-3
    """Adam learning rate (cosine-decayed to lr/20 over ``epochs``)."""
    weight_decay: float = 1e-5
    """AdamW weight decay."""
    omega_weight: float = 1.0
    """Loss weight of the ω error relative to the v error (both in half-range units)."""
    obstacle_weight: float = 4.0
    """Extra loss weight w near obstacles: sample weight 1 + w·exp(−max(c, 0)/scale)."""
    obstacle_scale: float = 0.3
    """Length scale (m) of that extra weight."""
    finetune_lr_factor: float = 0.3
    """DAgger retraining that continues from the previous weights uses lr × this."""
    warm_start_rounds: bool = False
    """DAgger retrainings continue the previous round (lr × factor); False: from the BC weights."""
    threads: int = 1
    """torch threads for training (1: the minibatches are small)."""

    def __post_init__(self) -> None:
        require(isinstance(self.network, NetworkConfig), "network", "must be a NetworkConfig")
        scenarios = tuple(self.scenarios)
        ok = len(scenarios) >= 1 and all(isinstance(s, str) and s for s in scenarios)
        require(ok, "scenarios", f"needs ≥ 1 scenario name, got {self.scenarios!r}")
        object.__setattr__(self, "scenarios", scenarios)
        for names, minimum in _INT_MINIMUMS:
            for name in names:
                require_int(getattr(self, name), name, minimum)
        ok = self.dagger_rounds == 0 or self.dagger_seeds >= 1
        require(ok, "dagger_seeds", "must be ≥ 1 when dagger_rounds > 0")
        self.parallel()  # validates backend, workers and address
        for name, in_range, text in _REAL_RANGES:
            value = getattr(self, name)
            ok = math.isfinite(value) and in_range(value)
            require(ok, name, f"must be {text}, got {value!r}")

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-compatible dict (for ``meta.json`` and TensorBoard)."""
        return asdict(self)

    def parallel(self) -> Any:
        """The :class:`~torchctrl.parallel.ParallelConfig` of ``backend``, ``workers``, ``address``."""
        from torchctrl.parallel import ParallelConfig

        return ParallelConfig(self.backend, self.workers, self.address)

    def labelling(self, scenarios: Sequence[Scenario] = (), teacher: Any = None) -> Any:
        """:meth:`parallel` for the DAgger labelling and the CEC's reference evaluation of the
        phase scores. With ``"local"`` it is one process here:
        a pool per round (spawn, imports and a solver build per process: seconds) costs more
        than it saves on cheap labels, unless the ``teacher`` (a ``CECConfig``) solves the
        guide's NLP at every step on one of ``scenarios`` (its ``guide_mode`` is
        ``"every_step"``: two NLP solves or more per label, seconds per rollout); then the pool
        of :attr:`workers`."""
        from torchctrl.parallel import ParallelConfig

        costly = teacher is not None and any(
            teacher.guide_mode(scenario) == "every_step" for scenario in scenarios
        )
        local_serial = self.backend == "local" and not costly
        return ParallelConfig(workers=1) if local_serial else self.parallel()

    def teacher(self) -> Any:
        """The labelling CEC's config: the default at :attr:`teacher_collision_risk` and
        :attr:`teacher_guide_stride`."""
        from torchctrl.cec import CECConfig

        risk, stride = self.teacher_collision_risk, self.teacher_guide_stride
        return CECConfig(collision_risk=risk, guide_stride=stride)
