"""The task, defined once: a frozen, validated :class:`Scenario` of ``docs/problem.md``, the
presets ``"seed"`` (exact sinc plant) and ``"course2025"`` (Euler plant), TOML/JSON files (which
may start from a preset: ``base = "seed"``). Invalid values fail naming the field."""

import dataclasses
import hashlib
import json
import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from torchctrl._ops import ops_for
from torchctrl.io import atomic_write_text, check_keys, plain_config, read_config_file


class ConfigError(ValueError):
    """A configuration value is invalid; the message names the field."""


def require(ok: bool, field_name: str, message: str) -> None:
    """Raise ``ConfigError("field_name: message")`` unless ``ok`` (every config validates so)."""
    if not ok:
        raise ConfigError(f"{field_name}: {message}")


def require_int(value: Any, field_name: str, minimum: int) -> None:
    """Raise ``ConfigError`` unless ``value`` is an int (not a bool) ≥ ``minimum``."""
    ok = isinstance(value, int) and not isinstance(value, bool) and value >= minimum
    require(ok, field_name, f"must be an integer ≥ {minimum}, got {value!r}")


def _is_real(value: Any) -> bool:
    """A real number that is not a bool (``True`` is an int to Python, not a number here)."""
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def require_real(value: Any, field_name: str, minimum: float | None = None) -> float:
    """``value`` as a float; ``ConfigError`` unless it is a finite real (≥ ``minimum`` if given)."""
    ok = _is_real(value) and math.isfinite(value)
    require(ok, field_name, f"must be a finite number, got {value!r}")
    if minimum is not None:
        require(value >= minimum, field_name, f"must be ≥ {minimum:g}, got {value!r}")
    return float(value)


def require_reals(value: Any, field_name: str, count: int) -> tuple[float, ...]:
    """``value`` (a list, tuple or 1-D array of ``count`` finite reals) as a tuple of floats."""
    ok = isinstance(value, (list, tuple)) or (isinstance(value, np.ndarray) and value.ndim == 1)
    ok = ok and len(value) == count and all(_is_real(v) and math.isfinite(v) for v in value)
    require(ok, field_name, f"needs {count} finite numbers, got {value!r}")
    return tuple(float(v) for v in value)


@dataclass(frozen=True)
class LissajousReference:
    """r(t) = c + (A sin(a t + φx), B sin(b t + φy)), t = kΔ, heading α = atan2(ṙy, ṙx)."""

    kind: Literal["lissajous"] = "lissajous"
    """Discriminator for the reference type in files."""
    amplitude: tuple[float, float] = (2.0, 2.0)
    """(A, B) in metres."""
    frequency: tuple[float, float] = (2 * math.pi / 50, 3 * 2 * math.pi / 50)
    """(a, b) in rad/s."""
    phase: tuple[float, float] = (math.pi / 2, 0.0)
    """(φx, φy) in rad."""
    center: tuple[float, float] = (0.0, 0.0)
    """c = (cx, cy) in metres."""
    period_steps: int = 100
    """Reference period in control steps; the step index is taken modulo this."""

    def __post_init__(self) -> None:
        kind_ok = self.kind == "lissajous"
        require(kind_ok, "reference.kind", f"must be 'lissajous', got {self.kind!r}")
        for name in ("amplitude", "frequency", "phase", "center"):
            value = require_reals(getattr(self, name), f"reference.{name}", 2)
            object.__setattr__(self, name, value)
        require_int(self.period_steps, "reference.period_steps", 1)

    def check_period(self, dt: float) -> None:
        """Fail unless both sinusoids close exactly after ``period_steps`` steps of ``dt``."""
        for axis, freq in zip("xy", self.frequency, strict=True):
            cycles = freq * dt * self.period_steps / (2 * math.pi)
            message = (
                f"{self.period_steps} steps of {dt} s hold {cycles:.6g} cycles of the {axis} "
                f"sinusoid (frequency {freq:.6g} rad/s), not a whole number: the reference "
                "would not repeat"
            )
            require(abs(cycles - round(cycles)) < 1e-9, "reference.period_steps", message)

    def evaluate(self, k: Any, dt: float) -> tuple[Any, Any, Any]:
        """(rx, ry, α) at step ``k`` mod period (any back-end; shapes and dtype follow ``k``)."""
        ops = ops_for(k)
        n = float(self.period_steps)
        t = (k - n * ops.floor(k / n)) * dt
        (ax, ay), (fx, fy), (px, py) = self.amplitude, self.frequency, self.phase
        rx = self.center[0] + ax * ops.sin(fx * t + px)
        ry = self.center[1] + ay * ops.sin(fy * t + py)
        vx = ax * fx * ops.cos(fx * t + px)
        vy = ay * fy * ops.cos(fy * t + py)
        return rx, ry, ops.atan2(vy, vx)


@dataclass(frozen=True)
class Obstacle:
    """A static disc obstacle."""

    x: float
    """Centre x in metres."""
    y: float
    """Centre y in metres."""
    radius: float
    """Radius in metres (> 0)."""

    def __post_init__(self) -> None:
        for name in ("x", "y", "radius"):
            object.__setattr__(self, name, require_real(getattr(self, name), f"obstacles.{name}"))
        require(self.radius > 0, "obstacles.radius", f"must be > 0, got {self.radius!r}")


@dataclass(frozen=True)
class CostWeights:
    """Stage cost L(e, u) = p̃ᵀQp̃ + q(1 − cos θ̃)² + uᵀRu with diagonal Q and R."""

    Q: tuple[float, float] = (8.0, 8.0)
    """Diagonal of the position-error weight Q."""
    q: float = 5.0
    """Heading-error weight q."""
    R: tuple[float, float] = (1.0, 1.0)
    """Diagonal of the control weight R (on v and ω)."""

    def __post_init__(self) -> None:
        for name in ("Q", "R"):
            value = require_reals(getattr(self, name), f"cost.{name}", 2)
            require(min(value) >= 0, f"cost.{name}", f"must be ≥ 0, got {value!r}")
            object.__setattr__(self, name, value)
        object.__setattr__(self, "q", require_real(self.q, "cost.q", minimum=0.0))


@dataclass(frozen=True)
class Scenario:
    """One tracking task. Defaults are the ``seed`` preset of ``docs/problem.md``."""

    name: str = "seed"
    """A label for tables and file names."""
    dt: float = 0.5
    """Control period Δ in seconds."""
    episode_steps: int = 240
    """Number of control steps per episode."""
    initial_state: tuple[float, float, float] = (1.3, 0.0, math.pi / 2)
    """(x, y, θ) at step 0, metres and radians."""
    v_bounds: tuple[float, float] = (0.1, 1.0)
    """[v_min, v_max] in m/s."""
    w_bounds: tuple[float, float] = (-1.0, 1.0)
    """[ω_min, ω_max] in rad/s."""
    noise_std: tuple[float, float, float] = (0.04, 0.04, 0.004)
    """Standard deviations of the additive Gaussian motion noise on (x, y, θ)."""
    reference: LissajousReference = field(default_factory=LissajousReference)
    """The periodic reference trajectory."""
    obstacles: tuple[Obstacle, ...] = (Obstacle(-2.0, -2.0, 0.5), Obstacle(1.0, 2.0, 0.5))
    """Static disc obstacles."""
    robot_radius: float = 0.3
    """Radius of the robot disc; a collision is centre distance < obstacle + robot radius."""
    cost: CostWeights = field(default_factory=CostWeights)
    """Stage-cost weights."""
    plant: Literal["exact", "euler"] = "exact"
    """Plant discretisation: ``"exact"`` (sinc arc) or ``"euler"`` (the course simulator)."""

    def __post_init__(self) -> None:
        name_ok = isinstance(self.name, str) and self.name != ""
        require(name_ok, "name", f"must be a non-empty string, got {self.name!r}")
        object.__setattr__(self, "dt", require_real(self.dt, "dt"))
        require(self.dt > 0, "dt", f"must be > 0, got {self.dt!r}")
        require_int(self.episode_steps, "episode_steps", 1)
        initial = require_reals(self.initial_state, "initial_state", 3)
        object.__setattr__(self, "initial_state", initial)
        for name in ("v_bounds", "w_bounds"):
            lo_hi = require_reals(getattr(self, name), name, 2)
            ok = lo_hi[0] < lo_hi[1]
            require(ok, name, f"lower bound must be below the upper, got {lo_hi!r}")
            object.__setattr__(self, name, lo_hi)
        noise = require_reals(self.noise_std, "noise_std", 3)
        require(min(noise) >= 0, "noise_std", f"needs 3 finite values ≥ 0, got {noise!r}")
        object.__setattr__(self, "noise_std", noise)
        got = type(self.reference).__name__
        ok = isinstance(self.reference, LissajousReference)
        require(ok, "reference", f"must be a LissajousReference, got {got}")
        self.reference.check_period(self.dt)
        ok = isinstance(self.obstacles, (list, tuple))
        ok = ok and all(isinstance(o, Obstacle) for o in self.obstacles)
        require(ok, "obstacles", f"must be a list of Obstacle, got {self.obstacles!r}")
        object.__setattr__(self, "obstacles", tuple(self.obstacles))
        radius = require_real(self.robot_radius, "robot_radius", minimum=0.0)
        object.__setattr__(self, "robot_radius", radius)
        cost_ok = isinstance(self.cost, CostWeights)
        require(cost_ok, "cost", f"must be CostWeights, got {type(self.cost).__name__}")
        plant_ok = self.plant in ("exact", "euler")
        require(plant_ok, "plant", f"must be 'exact' or 'euler', got {self.plant!r}")
        x0, y0, _ = self.initial_state
        for i, o in enumerate(self.obstacles):  # the start must clear every keep-out disc
            distance = math.hypot(x0 - o.x, y0 - o.y)
            message = (
                f"the start ({x0:g}, {y0:g}) is {distance:.3g} m from the centre of obstacle {i} "
                f"at ({o.x:g}, {o.y:g}), inside its keep-out disc of radius "
                f"{o.radius:g} + {self.robot_radius:g} (obstacle + robot radius)"
            )
            require(distance >= o.radius + self.robot_radius, "initial_state", message)

    @property
    def period_steps(self) -> int:
        """Reference period in control steps."""
        return self.reference.period_steps

    @property
    def position_sigma(self) -> float:
        """σ_p = max(σ_x, σ_y): the larger per-step position noise std (m), the scale of every
        noise-derived margin."""
        return max(self.noise_std[0], self.noise_std[1])

    @property
    def half_turn_steps(self) -> int:
        """K = ⌊π / (max(|ω_min|, |ω_max|)·Δ)⌋, at least 1: the steps of a half turn at full
        turn rate, the horizon of the noise-derived back-offs."""
        turn_rate = max(abs(w) for w in self.w_bounds)
        return max(1, math.floor(math.pi / (turn_rate * self.dt) + 1e-9))

    @property
    def control_low(self) -> tuple[float, float]:
        """(v_min, ω_min)."""
        return (self.v_bounds[0], self.w_bounds[0])

    @property
    def control_high(self) -> tuple[float, float]:
        """(v_max, ω_max)."""
        return (self.v_bounds[1], self.w_bounds[1])

    def obstacle_array(self) -> np.ndarray:
        """Obstacles as float64 [n_obstacles, 3]: (x, y, radius)."""
        return np.array([[o.x, o.y, o.radius] for o in self.obstacles], dtype=float).reshape(-1, 3)

    def reference_table(self) -> np.ndarray:
        """(rx, ry, α) for one period, float64 [period_steps, 3]."""
        k = np.arange(self.period_steps, dtype=float)
        return np.stack(self.reference.evaluate(k, self.dt), axis=-1)

    def replace(self, **changes: Any) -> "Scenario":
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-compatible dict (lists for tuples); :meth:`from_dict` inverts it."""
        return plain_config(self)  # type: ignore[no-any-return]

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "Scenario":
        """From a dict like :meth:`to_dict`'s; ``base`` names a preset whose tables (``reference``,
        ``cost``) it updates and whose lists (``obstacles``, …) it replaces."""
        got = type(data).__name__
        ok = isinstance(data, Mapping)
        require(ok, "scenario", f"the top level must be a table/object of fields, got {got}")
        data = dict(data)
        base_name = data.pop("base", None)
        merged: dict[str, Any] = {}
        if base_name is not None:
            ok, known = isinstance(base_name, str), sorted(PRESETS)
            require(ok, "base", f"must be a preset name (one of {known}), got {base_name!r}")
            merged = preset(base_name).to_dict()
        for key, value in data.items():
            both_tables = isinstance(value, Mapping) and isinstance(merged.get(key), Mapping)
            merged[key] = {**merged[key], **value} if both_tables else value
        check_keys(merged, (f.name for f in dataclasses.fields(cls)), "scenario")
        if "reference" in merged:
            merged["reference"] = _build(LissajousReference, merged["reference"], "reference")
        if "obstacles" in merged:
            obstacles = merged["obstacles"]
            message = f"must be a list of tables with x, y and radius, got {obstacles!r}"
            require(isinstance(obstacles, (list, tuple)), "obstacles", message)
            merged["obstacles"] = tuple(_build(Obstacle, o, "obstacles") for o in obstacles)
        if "cost" in merged:
            merged["cost"] = _build(CostWeights, merged["cost"], "cost")
        return cls(**merged)

    def to_json(self) -> str:
        """The scenario as indented JSON text."""
        return json.dumps(self.to_dict(), indent=2)

    @classmethod
    def from_file(cls, path: str | Path) -> "Scenario":
        """A ``.toml``/``.json`` file of :meth:`from_dict`'s fields (``[[obstacles]]``: all)."""
        data = read_config_file(path, "scenario file")
        hint = 'give its fields, or base = "seed" to start from a preset'
        require(bool(data), "scenario file", f"{path} is empty; {hint}")
        try:
            return cls.from_dict(data)
        except ConfigError as exc:
            raise ConfigError(f"{exc} (in scenario file {path})") from None

    def to_file(self, path: str | Path) -> None:
        """Write the scenario as ``.toml`` or ``.json`` (by the suffix), atomically."""
        path = Path(path)
        if path.suffix not in (".toml", ".json"):
            raise ConfigError(f"scenario file: expected a .toml or .json file, got {path.name!r}")
        text = _to_toml(self.to_dict()) if path.suffix == ".toml" else self.to_json() + "\n"
        atomic_write_text(path, text)


def _build(cls: type, data: Any, field_name: str) -> Any:
    """``cls(**data)`` for a file's table, lists made tuples; unknown or missing keys refused."""
    require(isinstance(data, Mapping), field_name, f"must be a table/object, got {data!r}")
    fields = dataclasses.fields(cls)
    check_keys(data, (f.name for f in fields), field_name)
    required = [f.name for f in fields if f.default is f.default_factory is dataclasses.MISSING]
    missing = [name for name in required if name not in data]
    require(not missing, field_name, f"missing key(s) {missing} in {dict(data)!r}")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


def _to_toml(data: Mapping[str, Any]) -> str:
    """TOML of the scenario's shape (tables, arrays of tables; values as JSON, valid TOML)."""
    lines: list[str] = []
    tables: list[str] = []
    for key, value in data.items():
        if isinstance(value, Mapping):
            tables.append(f"\n[{key}]")
            tables.extend(f"{k} = {json.dumps(v)}" for k, v in value.items())
        elif isinstance(value, list) and value and isinstance(value[0], Mapping):
            for item in value:
                tables.append(f"\n[[{key}]]")
                tables.extend(f"{k} = {json.dumps(v)}" for k, v in item.items())
        else:
            lines.append(f"{key} = {json.dumps(value)}")
    return "\n".join(lines + tables) + "\n"


PRESETS: dict[str, Scenario] = {
    "seed": Scenario(),
    "course2025": Scenario(name="course2025", plant="euler"),
}
"""The shipped scenarios: ``seed`` (default) and ``course2025`` (Euler plant, Table I)."""


def preset(name: str) -> Scenario:
    """A shipped scenario by name; an unknown name lists the known ones."""
    if name not in PRESETS:
        raise ConfigError(f"preset: unknown scenario preset {name!r}; known: {sorted(PRESETS)}")
    return PRESETS[name]


def load_scenario(spec: str | Path) -> Scenario:
    """A preset name or a ``.toml``/``.json`` file, validated (a :class:`ConfigError` if not)."""
    spec_str = str(spec)
    if spec_str.endswith((".toml", ".json")) and spec_str not in PRESETS:
        return Scenario.from_file(spec_str)
    return preset(spec_str)


def scenario_digest(scenario: Scenario) -> str:
    """SHA-256 (hex) of :meth:`Scenario.to_dict` as JSON, sorted keys and no whitespace."""
    canonical = json.dumps(scenario.to_dict(), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canonical.encode()).hexdigest()
