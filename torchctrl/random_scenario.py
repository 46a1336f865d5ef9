"""Random scenarios: a Lissajous reference, obstacles near it, a safe start, a noise level.

One generator per part from ``SeedSequence(seed)``; Δ, episode, bounds, robot radius, cost and
plant come from ``base``.

- **Reference.** r(t) = (A sin(a t + φx), B sin(b t + φy)), a = 2π nx / (T Δ), b = 2π ny / (T Δ)
  (A, B, coprime (nx, ny) and phases drawn). As |ṙ| ≤ (2π / (T Δ)) √((A nx)² + (B ny)²), the
  period T is uniform on [max(T_lo, T_v), max(T_hi, T_v)], T_v = ⌈2π √((A nx)² + (B ny)²) /
  (Δ v_max)⌉; drawn again if slower than v_min or turning faster than
  :data:`MAX_TURN_RATE_FACTOR` · ω_max somewhere.
- **Obstacles.** K discs beside random reference points along the normal, kept if ≥ the lower
  :data:`PATH_OFFSET_RANGE` from the path, keep-out discs disjoint, the start clear by
  ``start_clearance``, ≤ :data:`MAX_BLOCKED_FRACTION` of the path blocked (else a new reference).
- **Start** (r(0), α(0)); **noise** σ = s · σ_base, s log-uniform in :data:`NOISE_SCALE_RANGE`.
"""

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.random import SeedSequence

from torchctrl.scenario import (
    ConfigError,
    LissajousReference,
    Obstacle,
    Scenario,
    load_scenario,
    require,
    require_int,
)

AMPLITUDE_RANGE = (1.2, 2.5)  # of the Lissajous amplitudes A and B, metres
CYCLE_PAIRS = ((1, 2), (2, 1), (1, 3), (3, 1), (2, 3), (3, 2))  # (nx, ny), coprime: closed curves
PERIOD_RANGE = (80, 160)  # control steps (raised where v_max needs a slower reference)
MAX_TURN_RATE_FACTOR = 2.5  # largest reference |α̇| / max(|ω_min|, |ω_max|)
MAX_OBSTACLES = 4
OBSTACLE_RADIUS_RANGE = (0.3, 0.6)  # metres
PATH_OFFSET_RANGE = (0.2, 0.9)  # metres from an obstacle's centre to its reference point
MAX_BLOCKED_FRACTION = 1.0 / 3.0  # of the reference path (by time) inside keep-out discs
NOISE_SCALE_RANGE = (0.5, 2.0)  # of s in σ = s · σ_base, drawn log-uniformly

_SAMPLES_PER_STEP = 16  # path samples per control step for the distance and speed checks
_TRIES = 200  # draws per obstacle (and per reference) before starting over


@dataclass(frozen=True)
class RandomScenarioConfig:
    """What ``torchctrl scenario random`` generates, and where it writes it."""

    seed: int = 0
    """Seed of the generator; the same seed gives the same scenario."""
    obstacles: int | None = None
    """Number of obstacles (0–4); drawn from the seed when not given."""
    noise_scale: float | None = None
    """σ as a multiple of the base scenario's noise; drawn in [0.5, 2] when not given."""
    base: str = "seed"
    """Preset name or scenario file giving Δ, episode, bounds, robot radius, cost and plant."""
    start_clearance: float = 0.5
    """Least distance in metres from the start to every obstacle's keep-out disc."""
    save: Path | None = None
    """Write the scenario to this ``.toml`` or ``.json`` file (atomically)."""

    def __post_init__(self) -> None:
        _check_draw(self.seed, self.obstacles, self.noise_scale, self.start_clearance)
        require(isinstance(self.base, str) and self.base != "", "base", "must be non-empty")
        if self.save is not None:
            save = Path(self.save)
            suffix_ok = save.suffix in (".toml", ".json")
            require(suffix_ok, "save", f"expected a .toml or .json file, got {str(save)!r}")
            require(not save.is_dir(), "save", f"{save} is a directory")


def _check_draw(seed: int, obstacles: int | None, noise_scale: float | None, clear: float) -> None:
    """Validate the arguments shared by the config and :func:`random_scenario`."""
    require_int(seed, "seed", 0)
    if obstacles is not None:
        require_int(obstacles, "obstacles", 0)
        at_most = f"must be at most {MAX_OBSTACLES}, got {obstacles}"
        require(obstacles <= MAX_OBSTACLES, "obstacles", at_most)
    for name, value in (("noise_scale", noise_scale), ("start_clearance", clear)):
        if value is not None:
            number = isinstance(value, (int, float)) and not isinstance(value, bool)
            ok = number and 0 <= value < math.inf
            require(ok, name, f"must be a finite number ≥ 0, got {value!r}")


def run_random_scenario(config: RandomScenarioConfig) -> Scenario:
    """Generate the scenario of ``config``; write it to ``config.save`` when set."""
    args = (config.seed, config.obstacles, config.noise_scale, config.base, config.start_clearance)
    scenario = random_scenario(*args)
    if config.save is not None:
        scenario.to_file(config.save)
    return scenario


def random_scenario(
    seed: int,
    obstacles: int | None = None,
    noise_scale: float | None = None,
    base: Scenario | str = "seed",
    start_clearance: float = 0.5,
) -> Scenario:
    """A valid scenario ``random-<seed>`` (``-k<K>``, ``-s<scale>`` if given; other draws kept)."""
    _check_draw(seed, obstacles, noise_scale, start_clearance)
    base_scenario = base if isinstance(base, Scenario) else load_scenario(base)
    dt = base_scenario.dt
    count_rng, noise_rng, ref_rng, obs_rng = map(np.random.default_rng, SeedSequence(seed).spawn(4))
    count = int(count_rng.integers(0, MAX_OBSTACLES + 1)) if obstacles is None else obstacles
    low, high = NOISE_SCALE_RANGE
    drawn_scale = float(math.exp(noise_rng.uniform(math.log(low), math.log(high))))
    scale = drawn_scale if noise_scale is None else float(noise_scale)
    name = f"random-{seed}" + ("" if obstacles is None else f"-k{obstacles}")
    name += "" if noise_scale is None else f"-s{scale:g}"
    for _ in range(_TRIES):
        reference = _draw_reference(ref_rng, base_scenario)
        path = np.stack(reference.evaluate(_sample_times(reference, dt) / dt, dt), axis=-1)
        start = tuple(float(v) for v in path[0])
        placed = _place_obstacles(obs_rng, path, count, base_scenario.robot_radius, start_clearance)
        if placed is not None:
            noise = tuple(scale * s for s in base_scenario.noise_std)
            changes = {"name": name, "reference": reference, "obstacles": placed}
            return base_scenario.replace(**changes, initial_state=start, noise_std=noise)
    raise ConfigError(
        f"obstacles: could not place {count} obstacle(s) clear of the start and of each other "
        f"after {_TRIES} references (seed {seed})"
    )


def _draw_reference(rng: np.random.Generator, base: Scenario) -> LissajousReference:
    """A whole-period Lissajous with speed in [v_min, v_max] and a bounded turn rate."""
    v_min, v_max = base.v_bounds
    for _ in range(_TRIES):
        amp_x, amp_y = rng.uniform(*AMPLITUDE_RANGE, size=2)
        n_x, n_y = CYCLE_PAIRS[int(rng.integers(len(CYCLE_PAIRS)))]
        t_v = math.ceil(2 * math.pi * math.hypot(amp_x * n_x, amp_y * n_y) / (base.dt * v_max))
        period = int(rng.integers(max(PERIOD_RANGE[0], t_v), max(PERIOD_RANGE[1], t_v) + 1))
        omega = 2 * math.pi / (period * base.dt)
        amplitude, frequency = (float(amp_x), float(amp_y)), (n_x * omega, n_y * omega)
        phase = tuple(float(p) for p in rng.uniform(0.0, 2 * math.pi, size=2))
        ref_fields = {"amplitude": amplitude, "frequency": frequency, "phase": phase}
        reference = LissajousReference(**ref_fields, period_steps=period)
        speed, turn_rate = _speed_and_turn_rate(reference, base.dt)
        turn_cap = MAX_TURN_RATE_FACTOR * max(abs(w) for w in base.w_bounds)
        if speed.min() >= v_min and np.abs(turn_rate).max() <= turn_cap:
            return reference
    message = f"no random reference keeps its speed within {base.v_bounds} m/s at Δ = {base.dt} s"
    raise ConfigError(f"v_bounds: {message}")


def _sample_times(reference: LissajousReference, dt: float) -> np.ndarray:
    """Sample times over one period, [period_steps · _SAMPLES_PER_STEP], seconds."""
    n = reference.period_steps * _SAMPLES_PER_STEP
    return np.arange(n, dtype=float) * (reference.period_steps * dt / n)


def _speed_and_turn_rate(ref: LissajousReference, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """|ṙ(t)| (m/s) and α̇(t) = (ṙx r̈y − ṙy r̈x) / |ṙ|² (rad/s) over one period of samples."""
    t = _sample_times(ref, dt)
    (amp_x, amp_y), (f_x, f_y), (p_x, p_y) = ref.amplitude, ref.frequency, ref.phase
    vx, vy = amp_x * f_x * np.cos(f_x * t + p_x), amp_y * f_y * np.cos(f_y * t + p_y)
    ax, ay = -amp_x * f_x**2 * np.sin(f_x * t + p_x), -amp_y * f_y**2 * np.sin(f_y * t + p_y)
    speed = np.hypot(vx, vy)
    return speed, (vx * ay - vy * ax) / np.maximum(speed, 1e-12) ** 2


def _place_obstacles(
    rng: np.random.Generator, path: np.ndarray, count: int, robot: float, start_clearance: float
) -> tuple[Obstacle, ...] | None:
    """``count`` obstacles by the path meeting the module's placement rules, or None."""
    placed: list[Obstacle] = []
    blocked = np.zeros(len(path), dtype=bool)
    for _ in range(count):
        for _ in range(_TRIES):
            x, y, heading = path[int(rng.integers(len(path)))]  # offset along the normal
            offset = rng.uniform(*PATH_OFFSET_RANGE) * rng.choice((-1.0, 1.0))
            cx, cy = float(x - offset * math.sin(heading)), float(y + offset * math.cos(heading))
            r = float(rng.uniform(*OBSTACLE_RADIUS_RANGE))
            keep_out = r + robot
            dist = np.hypot(path[:, 0] - cx, path[:, 1] - cy)
            clear_start = dist[0] >= keep_out + start_clearance
            off_centre = dist.min() >= PATH_OFFSET_RANGE[0]
            apart = all(math.hypot(o.x - cx, o.y - cy) >= o.radius + r + 2 * robot for o in placed)
            now_blocked = blocked | (dist < keep_out)
            if clear_start and off_centre and apart and now_blocked.mean() <= MAX_BLOCKED_FRACTION:
                placed.append(Obstacle(cx, cy, r))
                blocked = now_blocked
                break
        else:
            return None
    return tuple(placed)
