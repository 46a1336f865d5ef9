"""The stochastic transition model P(e′ | k, e, u) and the stage cost L(k, e, u) of the MDP.

**Mean.** e′ = μ + w, μ = g(e, u, r_k, r_{k+1}) (:func:`torchctrl.model.error_dynamics`, the
scenario's plant, float64), w ~ N(0, diag(σx², σy², σθ²)) (``scenario.noise_std``).

**Per-axis distribution.** On a window of m nodes y_0 < … < y_{m−1} around μ (``window``; 2 =
the cell containing μ; with ``noise_window`` at least 1 + ⌈2σ/h⌉ on p̃x and p̃y), the map
X ↦ interp(clip(X, y_0, y_{m−1})) has the expected node weights

    E[r_t] = (G(y_t) − G(y_{t+1})) / (y_{t+1} − y_t),   G(a) = E[(X − a)₊] = σ(zΦ(z) + φ(z)),
    z = (μ − a)/σ,   w_0 = 1 − E[r_0],   w_t = E[r_{t−1}] − E[r_t],   w_{m−1} = E[r_{m−2}]

(r_t the ramp from y_t to y_{t+1}): they sum to 1, never underflow and reduce to the linear
interpolation of μ as σ → 0 (m = 2 on every axis: the 8-corner interpolation, noise-aware). The
heading axis is periodic (indices wrap, no loss).

**Lost state.** Where a position window touches the grid edge, the mass beyond the edge node,
Φ((y_0 − μ)/σ) or Φ((μ − y_last)/σ), goes to the absorbing lost state (column S), which costs
``lost_cost`` per step forever: V_lost = lost_cost / (1 − γ). P(lost) = 1 − (1 − l_x)(1 − l_y);
the grid weights are the outer product of the axes' times 1 − P(lost), so rows sum to 1. Entries
below ``prune_below`` are dropped and the row renormalised.

**Stage cost.** L = p̃ᵀQp̃ + q(1 − cos θ̃)² + uᵀRu (:func:`torchctrl.model.stage_cost`) plus
``collision_cost``, charged (``collision_mode="node"``) where the robot disc at p̃ + r_k is closer
than the margin m to an obstacle, or (``"next"``) as collision_cost · P(clearance of p⁺ < m),
p⁺ ~ N(μ_p + r_{k+1}, σ²I). m = z·max(σx, σy)·√n* + h/2 (:func:`mdp_margin`, z =
``margin_sigmas``: one step of noise crosses z·σ radially with probability 1 − Φ(z); n* with
``drift_margin``, the steps before the slowest motion outruns the noise, :func:`drift_steps`;
h the largest p̃x / p̃y node spacing, with ``cell_margin``: V is known at the nodes and
interpolated between them, so a node's penalty also stands for states half a cell nearer the
obstacle) unless ``collision_margin`` is set.

**Storage.** One CSR matrix per layer k (float32 values, int32 indices), rows s · A + a, columns
e′ of layer k + 1 (mod N) and the lost column S, built in chunks of ≤ ``chunk_rows`` rows.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from torchctrl.gpi.grid import Grid
from torchctrl.model import error_dynamics, obstacle_clearance, reference_state, stage_cost
from torchctrl.scenario import ConfigError, Scenario, require_int

_SQRT2 = math.sqrt(2.0)
_NOISE_WINDOW_MAX = 3
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)


@dataclass(frozen=True)
class MDPConfig:
    """How the MDP is built from the scenario and the grid."""

    window: tuple[int, int, int] = (2, 2, 2)
    """Nodes per axis (p̃x, p̃y, θ̃) that a transition spreads over; 2 = the cell around μ."""
    noise_window: bool = False
    """Widen each position axis's window to m = max(window, min(3, 1 + ⌈2σ/h⌉)) nodes (σ that
    axis's noise std, h its largest node spacing), so that it spans ±σ (:func:`position_windows`).
    The noise beyond a window is clipped onto its edge nodes: where σ > h/2, two nodes keep
    the mean but drop the spread that carries a robot into an obstacle over several steps.
    The same window wherever 2σ ≤ h (``seed``: 0.080 ≤ 0.082 m). On in the pipeline's GPI
    settings; it about doubles the MDP's memory where it widens both axes."""
    prune_below: float = 1e-12
    """Transition probabilities below this are dropped (the row is renormalised)."""
    lost_cost: float = 300.0
    """Stage cost per step of the lost state (left the grid), forever: V_lost = lost_cost/(1 − γ);
    above every stage cost on the grid (max p̃ᵀQp̃ + 4q + uᵀRu: 166 on the ±3 m grid)."""
    collision_cost: float = 1000.0
    """Penalty where the robot disc is within the margin of an obstacle (per unit probability in
    the "next" mode); larger than any tracking cost on the grid."""
    collision_margin: float | None = None
    """Clearance (m, robot disc to obstacle edge) below which the penalty applies. None:
    margin_sigmas · max(σx, σy), plus half a cell with ``cell_margin`` (:func:`mdp_margin`)."""
    margin_sigmas: float = 1.5
    """z of the derived margin z·σ_p (one step of noise crosses it radially with probability
    1 − Φ(z): 6.7 % at 1.5). Ignored when ``collision_margin`` is given."""
    cell_margin: bool = False
    """Widen the derived margin by h/2, h the largest spacing of the p̃x and p̃y nodes. V is
    known only at the nodes, and the lookahead interpolates it between them, so a node's
    penalty also stands for states up to half a cell nearer the obstacle. False: z·σ_p alone.
    The pipeline's GPI settings (``pipeline_gpi_config``, cells of a few σ_p over the derived
    range) turn it on; on a coarse fixed grid it costs tracking (README). Ignored when
    ``collision_margin`` is given."""
    drift_margin: bool = False
    """Scale the derived margin's z·σ_p by √n*, n* = clip((σ_p / (v_min·Δ))², 1, K), K =
    ⌊π / (max|ω|·Δ)⌋ a half turn (n* = K when v_min = 0): the steps before the slowest forward
    motion outruns the noise it accumulates (σ_p·√n = v_min·Δ·n), during which a robot turning
    away at v_min is carried by the noise. 1 wherever σ_p ≤ v_min·Δ (``seed``: 0.04 ≤ 0.05 m).
    On in the pipeline's GPI settings. Ignored when ``collision_margin`` is given."""
    collision_mode: str = "next"
    """Where the penalty is charged: ``"node"`` at the grid node (clearance of p̃ + r_k < margin),
    ``"next"`` collision_cost · P(next clearance < margin) from the continuous mean and noise."""
    chunk_rows: int = 1 << 21
    """Rows (state, action pairs) built per vectorised chunk: bounds the build's peak memory."""

    def __post_init__(self) -> None:
        window = tuple(int(v) for v in self.window)
        if len(window) != 3 or min(window) < 2:
            raise ConfigError(f"mdp.window: needs 3 integers ≥ 2, got {self.window!r}")
        object.__setattr__(self, "window", window)
        if not (0.0 <= self.prune_below < 1e-3):
            raise ConfigError(f"mdp.prune_below: must be in [0, 1e-3), got {self.prune_below!r}")
        for name in ("lost_cost", "collision_cost", "collision_margin", "margin_sigmas"):
            value = getattr(self, name)
            ok = isinstance(value, (int, float)) and math.isfinite(value) and value >= 0
            if not ok and not (value is None and name == "collision_margin"):
                raise ConfigError(f"mdp.{name}: must be finite and ≥ 0, got {value!r}")
        for name in ("cell_margin", "drift_margin", "noise_window"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"mdp.{name}: must be a bool, got {getattr(self, name)!r}")
        mode = self.collision_mode
        if mode not in ("node", "next"):
            raise ConfigError(f"mdp.collision_mode: must be 'node' or 'next', got {mode!r}")
        require_int(self.chunk_rows, "mdp.chunk_rows", 1)


def mdp_margin(scenario: Scenario, config: MDPConfig, grid: Grid) -> float:
    """The collision margin m in metres: ``collision_margin`` if given, else
    m = z·max(σx, σy)·√n* + h/2 (``margin_sigmas`` z; n* = :func:`drift_steps` with
    ``drift_margin``, else 1; h = the largest spacing of ``grid``'s p̃x and p̃y nodes, only with
    ``cell_margin``)."""
    if config.collision_margin is not None:
        return float(config.collision_margin)
    margin = config.margin_sigmas * scenario.position_sigma
    if config.drift_margin:
        margin *= math.sqrt(drift_steps(scenario))
    if config.cell_margin:
        margin += 0.5 * max_position_cell(grid)
    return margin


def position_windows(scenario: Scenario, config: MDPConfig, grid: Grid) -> tuple[int, int, int]:
    """The window per axis: ``window``, with ``noise_window`` each position axis widened to
    max(window, min(3, 1 + ⌈2σ/h⌉)) nodes (σ its noise std, h its largest node spacing), at
    most the axis's node count. The 3 bounds the MDP's memory at 9/4 of the 2-node one's."""
    if not config.noise_window:
        return config.window
    widened = []
    for m, nodes, sigma in zip(config.window[:2], (grid.x_nodes, grid.y_nodes),
                               scenario.noise_std[:2], strict=True):  # fmt: skip
        spacing = float(nodes.diff().max())
        need = min(1 + math.ceil(2.0 * sigma / spacing - 1e-9), _NOISE_WINDOW_MAX)
        widened.append(min(max(m, need), int(nodes.numel())))
    return (widened[0], widened[1], config.window[2])


def drift_steps(scenario: Scenario) -> float:
    """n* = clip((σ_p / (v_min·Δ))², 1, K), K = ⌊π / (max|ω|·Δ)⌋ (a half turn; n* = K when
    v_min = 0): the steps after which the noise accumulated, σ_p·√n, falls behind the slowest
    forward motion, v_min·Δ·n."""
    half_turn = scenario.half_turn_steps
    slowest = scenario.v_bounds[0] * scenario.dt
    if slowest <= 0:
        return float(half_turn)
    return min(max((scenario.position_sigma / slowest) ** 2, 1.0), float(half_turn))


def max_position_cell(grid: Grid) -> float:
    """h: the largest spacing (m) of the grid's p̃x and p̃y nodes."""
    return max(float(grid.x_nodes.diff().max()), float(grid.y_nodes.diff().max()))


def _phi_cdf(z: Tensor) -> Tensor:
    """Standard normal CDF Φ(z) (erfc: accurate in both tails)."""
    return 0.5 * torch.erfc(-z / _SQRT2)


def _ramp_mean(mu: Tensor, a: Tensor, sigma: float) -> Tensor:
    """G(a) = E[(X − a)₊] for X ~ N(μ, σ²); (μ − a)₊ for σ = 0."""
    d = mu - a
    if sigma == 0.0:
        return torch.clamp(d, min=0.0)
    z = d / sigma
    return sigma * (z * _phi_cdf(z) + _INV_SQRT_2PI * torch.exp(-0.5 * z * z))


def _tail(d: Tensor, sigma: float) -> Tensor:
    """P(X − μ > d) = Φ(−d/σ); the indicator d < 0 for σ = 0."""
    if sigma == 0.0:
        return (d < 0).to(d.dtype)
    return _phi_cdf(-d / sigma)


def axis_weights(
    mu: Tensor, nodes: Tensor, sigma: float, window: int, periodic: bool
) -> tuple[Tensor, Tensor, Tensor]:
    """Node indices idx [R, m] (int64), weights w [R, m] ≥ 0 and lost mass [R] (w.sum(1) + lost
    = 1) of X ~ N(μ, σ²) on one axis (module doc), for means ``mu`` [R] float64, strictly
    increasing ``nodes`` [n] (``periodic``: inside [−π, π), period 2π, indices wrap, no loss),
    σ ≥ 0 and a window of 2 ≤ m ≤ n nodes per row."""
    mu = mu.contiguous()
    n, m = int(nodes.numel()), int(window)
    if m > n:
        raise ConfigError(f"mdp.window: {m} nodes per axis but the axis has only {n}")
    offsets = torch.arange(m, device=mu.device)
    if periodic:
        period = 2.0 * math.pi
        mu = nodes[0] + torch.remainder(mu - nodes[0], period)
        j = torch.searchsorted(nodes, mu, right=True)  # 1 … n nodes ≤ μ

        def pos(i: Tensor) -> Tensor:
            return nodes[torch.remainder(i, n)] + period * torch.div(i, n, rounding_mode="floor")

    else:
        j = torch.searchsorted(nodes, mu, right=True)  # 0 … n

        def pos(i: Tensor) -> Tensor:
            return nodes[i.clamp(0, n - 1)]

    if m % 2 == 0:
        start = j - m // 2
    else:
        closer_left = (mu - pos(j - 1)) <= (pos(j) - mu)
        start = torch.where(closer_left, j - (m + 1) // 2, j - (m - 1) // 2)
    if not periodic:
        start = start.clamp(0, n - m)
    idx = start.unsqueeze(1) + offsets  # [R, m]
    y = pos(idx)  # [R, m]
    g = _ramp_mean(mu.unsqueeze(1), y, sigma)  # [R, m]
    ramps = (g[:, :-1] - g[:, 1:]) / (y[:, 1:] - y[:, :-1])  # E[r_t], [R, m − 1]
    w = torch.empty_like(y)
    w[:, 0] = 1.0 - ramps[:, 0]
    if m > 2:
        w[:, 1:-1] = ramps[:, :-1] - ramps[:, 1:]
    w[:, -1] = ramps[:, -1]
    lost = torch.zeros_like(mu)
    if periodic:
        idx = torch.remainder(idx, n)
    else:
        lo = torch.where(start == 0, _tail(mu - nodes[0], sigma), torch.zeros_like(mu))
        hi = torch.where(start == n - m, _tail(nodes[-1] - mu, sigma), torch.zeros_like(mu))
        w[:, 0] -= lo
        w[:, -1] -= hi
        lost = (lo + hi).clamp(0.0, 1.0)
    w = w.clamp(min=0.0)
    return idx, w, lost


def make_csr(crow: Tensor, col: Tensor, val: Tensor, shape: tuple[int, int]) -> Tensor:
    """A torch CSR tensor without the beta/invariant-check warnings (we build valid CSR)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(crow, col, val, size=shape, check_invariants=False)


@dataclass
class TransitionModel:
    """The built MDP: ``layers[k]`` [S·A, S + 1] CSR float32 (int32 indices), row s·A + a, column
    e′ of layer (k + 1) mod N, column S = lost; ``cost[k]`` [S·A] float32 L(k, e, u)."""

    grid: Grid
    scenario: Scenario
    config: MDPConfig
    layers: list[Tensor]
    cost: Tensor
    build_s: float = 0.0
    stats: dict[str, Any] = field(default_factory=dict)
    _scratch: Tensor | None = None

    @property
    def device(self) -> torch.device:
        return self.cost.device

    def scratch_f64(self, numel: int) -> Tensor:
        """A reused float64 buffer of ``numel`` elements (float64 backups widen P into it)."""
        if self._scratch is None or self._scratch.numel() < numel:
            self._scratch = torch.empty(numel, dtype=torch.float64, device=self.device)
        return self._scratch[:numel]

    @property
    def nnz(self) -> int:
        return int(sum(int(p.values().numel()) for p in self.layers))

    @property
    def nbytes(self) -> int:
        """Bytes of the stored MDP (CSR arrays + costs)."""
        arrays = [t for p in self.layers for t in (p.crow_indices(), p.col_indices(), p.values())]
        return int(sum(t.numel() * t.element_size() for t in [self.cost, *arrays]))

    def lost_value(self, gamma: float) -> float:
        """V of the absorbing lost state: lost_cost / (1 − γ)."""
        return self.config.lost_cost / (1.0 - gamma)

    def dense_layer(self, k: int) -> Tensor:
        """Layer k as a dense float64 [S·A, S + 1] matrix (tests, tiny grids only)."""
        return self.layers[k].to_dense().to(torch.float64)

    def global_csr(self) -> Tensor:
        """The one CSR matrix [N·S·A, N·S + 1], rows (k, e, u), columns k′·S + e′ of layer
        k′ = k + 1 (mod N), the lost state the last column N·S."""
        s, n = self.grid.n_states, self.grid.period
        crows, cols, vals = [torch.zeros(1, dtype=torch.int64, device=self.device)], [], []
        offset = 0
        for k, p in enumerate(self.layers):
            c = p.col_indices().to(torch.int64)
            cols.append(torch.where(c == s, n * s, c + (k + 1) % n * s))
            vals.append(p.values())
            crows.append(p.crow_indices()[1:].to(torch.int64) + offset)
            offset += int(p.values().numel())
        shape = (n * s * self.grid.n_actions, n * s + 1)
        return make_csr(torch.cat(crows), torch.cat(cols), torch.cat(vals), shape)


def _collision_penalty(
    scenario: Scenario, config: MDPConfig, margin: float, px: Tensor, py: Tensor
) -> Tensor:
    """``collision_cost`` where the robot disc's clearance is below ``margin``, else 0."""
    if not scenario.obstacles or config.collision_cost == 0.0:
        return torch.zeros_like(px)
    clearance = torch.stack(obstacle_clearance(px, py, scenario), dim=-1).min(dim=-1).values
    cost = torch.full_like(px, config.collision_cost)
    return torch.where(clearance < margin, cost, torch.zeros_like(px))


def _next_collision_cost(
    scenario: Scenario, config: MDPConfig, margin: float, px: Tensor, py: Tensor
) -> Tensor:
    """collision_cost · P(robot disc within ``margin`` of an obstacle at the next step): for
    p⁺ ~ N((px, py), σ²I), σ = max(σx, σy), Σ_obstacles Φ((margin − d)/σ) capped at 1, d the
    clearance of the mean (exact radially for a disc much larger than σ)."""
    shape = torch.broadcast_shapes(px.shape, py.shape)
    total = torch.zeros(shape, dtype=torch.float32, device=px.device)
    if not scenario.obstacles or config.collision_cost == 0.0:
        return total
    sigma = scenario.position_sigma
    px32, py32 = px.to(torch.float32), py.to(torch.float32)
    for obs in scenario.obstacles:
        # the squares are small broadcast factors; only their sum is full size
        dist = torch.sqrt((px32 - obs.x) ** 2 + (py32 - obs.y) ** 2)
        reach = margin + obs.radius + scenario.robot_radius  # penalised if dist < reach
        if sigma > 0:
            total += torch.special.ndtr((reach - dist) / sigma)
        else:
            total += (dist < reach).to(torch.float32)
    return config.collision_cost * total.clamp(max=1.0)


def _prune_axis(w: Tensor, lost: Tensor, threshold: float) -> tuple[Tensor, Tensor]:
    """Zero weights (and lost mass) below ``threshold``; rescale so w.sum(1) + lost = 1."""
    if threshold > 0.0:
        w = torch.where(w < threshold, 0.0, w)
        lost = torch.where(lost < threshold, 0.0, lost)
    total = w.sum(dim=1) + lost
    return w / total.unsqueeze(1), lost / total


def _interleave(dst: Tensor, src: Tensor, block: int = 8192) -> None:
    """dst[r, c] = src[c, r] for dst [R, W], src [W, R], in cache-sized row blocks."""
    for r0 in range(0, dst.shape[0], block):
        dst[r0 : r0 + block].t().copy_(src[:, r0 : r0 + block])


def separable_means(
    scenario: Scenario, grid: Grid, k: int, device: torch.device
) -> tuple[Tensor, Tensor, Tensor]:
    """μx [Nx, Nθ, A], μy [Ny, Nθ, A], μθ [Nθ, A] (float64, θ̃ wrapped): the mean next error per
    axis. The error dynamics separate by axis (μx depends on (p̃x, θ̃, u) only, μy on (p̃y, θ̃, u),
    μθ on (θ̃, u), for both plants), so :func:`torchctrl.model.error_dynamics` runs on these
    reduced sets, the other coordinate 0, instead of on all S·A rows."""
    f64 = torch.float64
    refs = reference_state(scenario, torch.tensor([k, k + 1], dtype=f64)).to(device)
    th = grid.theta_nodes.to(device)
    acts = grid.actions.to(device)
    nt, na = th.numel(), acts.shape[0]

    def means(pos: Tensor, axis: int) -> Tensor:
        npos = pos.numel()
        e = torch.zeros(npos, nt, na, 3, dtype=f64, device=device)
        e[..., axis] = pos.view(-1, 1, 1)
        e[..., 2] = th.view(1, -1, 1)
        u = acts.view(1, 1, na, 2).expand(npos, nt, na, 2).reshape(-1, 2)
        ref, ref_next = refs[0].expand(u.shape[0], 3), refs[1].expand(u.shape[0], 3)
        mu = error_dynamics(e.reshape(-1, 3), u, ref, ref_next, scenario.dt, scenario.plant)
        return mu.reshape(e.shape)

    mx = means(grid.x_nodes.to(device), 0)
    my = means(grid.y_nodes.to(device), 1)
    return mx[..., 0], my[..., 1], mx[0, :, :, 2]


def _check_sizes(grid: Grid, config: MDPConfig) -> None:
    """Refuse windows wider than an axis and layers too large for int32 CSR indices."""
    nx, ny, nt = grid.shape
    mx, my, mt = config.window
    for name, m, size in (("x", mx, nx), ("y", my, ny), ("theta", mt, nt)):
        if m > size:
            raise ConfigError(f"mdp.window: {m} nodes on the {name} axis, which has only {size}")
    rows = grid.n_states * grid.n_actions
    if grid.n_states + 1 >= 2**31 or rows * (mx * my * mt + 1) >= 2**31:
        raise ConfigError("grid: a time layer is too large for int32 CSR indices")


def _fill_layer(
    vals: Tensor,
    cols: Tensor,
    scenario: Scenario,
    grid: Grid,
    config: MDPConfig,
    k: int,
    scratch: tuple[Tensor, Tensor],
) -> tuple[Tensor, Tensor]:
    """Write layer k's rows vals, cols [rows, corners + 1] (last: the lost column); returns μx
    [Nx, Nθ, A], μy [Ny, Nθ, A]. The heading factor (θ, a only) is folded into the x factor on the
    small arrays (ta = Nθ·A): x·θ weights ``wxt`` / columns ``cxt`` [mx, mθ, Nx, ta], y ones
    ``wy`` / ``cy`` [my, Ny, ta], lost mass ``lx`` [Nx, 1, ta], ``ly`` [1, Ny, ta]; per chunk of
    x-slabs (≤ ``chunk_rows`` rows) the corners go corner-major into the scratch buffers, then
    into the rows by a cache-blocked transposing copy."""
    f32, i32 = torch.float32, torch.int32
    nx, ny, nt = grid.shape
    mx, my, mt = config.window
    sig_x, sig_y, sig_t = scenario.noise_std
    device = vals.device
    mux, muy, mut = separable_means(scenario, grid, k, device)
    ix, wx, lx = axis_weights(mux.reshape(-1), grid.x_nodes.to(device), sig_x, mx, False)
    iy, wy, ly = axis_weights(muy.reshape(-1), grid.y_nodes.to(device), sig_y, my, False)
    it, wt, lt = axis_weights(mut.reshape(-1), grid.theta_nodes.to(device), sig_t, mt, True)
    wx, lx = _prune_axis(wx, lx, config.prune_below)
    wy, ly = _prune_axis(wy, ly, config.prune_below)
    wt, _ = _prune_axis(wt, lt, config.prune_below)
    ta = nt * grid.n_actions
    wxt = (wx.view(nx, ta, mx, 1) * wt.view(1, ta, 1, mt)).permute(2, 3, 0, 1).to(f32).contiguous()
    cxt = ix.view(nx, ta, mx, 1) * (ny * nt) + it.view(1, ta, 1, mt)
    cxt = cxt.permute(2, 3, 0, 1).to(i32).contiguous()
    wy = wy.view(ny, ta, my).permute(2, 0, 1).to(f32).contiguous()
    cy = (iy * nt).view(ny, ta, my).permute(2, 0, 1).to(i32).contiguous()
    lx, ly = lx.to(f32).view(nx, 1, ta), ly.to(f32).view(1, ny, ta)
    corners = mx * my * mt
    width = corners + 1
    slab_rows = ny * ta
    xs_per_chunk = max(1, config.chunk_rows // slab_rows)
    v_scratch, c_scratch = scratch
    for x0 in range(0, nx, xs_per_chunk):
        x1 = min(nx, x0 + xs_per_chunk)
        chunk = (x1 - x0) * slab_rows
        v_cm = v_scratch[: width * chunk].view(width, x1 - x0, ny, ta)
        c_cm = c_scratch[: width * chunk].view(width, x1 - x0, ny, ta)
        for corner, (ax, ay, at) in enumerate(itertools.product(range(mx), range(my), range(mt))):
            w_part = wxt[ax, at, x0:x1].unsqueeze(1)
            torch.mul(w_part, wy[ay].unsqueeze(0), out=v_cm[corner])
            torch.add(cxt[ax, at, x0:x1].unsqueeze(1), cy[ay].unsqueeze(0), out=c_cm[corner])
        lxc = lx[x0:x1]
        torch.sub(lxc + ly, lxc * ly, out=v_cm[corners])
        c_cm[corners] = grid.n_states
        r0 = x0 * slab_rows
        _interleave(vals[r0 : r0 + chunk], v_cm.view(width, chunk))
        _interleave(cols[r0 : r0 + chunk], c_cm.view(width, chunk))
    return mux, muy


def build_transitions(
    scenario: Scenario,
    grid: Grid,
    config: MDPConfig | None = None,
    device: str | torch.device = "cpu",
    progress: Callable[[int], None] | None = None,
) -> TransitionModel:
    """Build the per-layer transition matrices and stage costs (module doc) on ``device``,
    calling ``progress(1)`` after each layer. Every row stores mx·my·mθ corners + the lost column
    (explicit zeros where pruned), so the build is a pure broadcast, one layer at a time."""
    config = config or MDPConfig()
    config = dataclasses.replace(config, window=position_windows(scenario, config, grid))
    device = torch.device(device)
    start_time = time.perf_counter()
    _check_sizes(grid, config)
    f64, f32, i32 = torch.float64, torch.float32, torch.int32
    (nx, ny, nt), a_count, n = grid.shape, grid.n_actions, grid.period
    s_count = grid.n_states
    width = config.window[0] * config.window[1] * config.window[2] + 1
    rows = s_count * a_count
    states = grid.states().to(device)  # [S, 3]
    refs = reference_state(scenario, torch.arange(n, dtype=f64)).to(device)  # [N, 3]
    crow = torch.arange(0, rows * width + 1, width, dtype=i32, device=device)  # shared by layers
    no_state = torch.zeros(a_count, 3, dtype=f64, device=device)
    control_cost = stage_cost(no_state, grid.actions.to(device), scenario.cost)  # [A]
    no_control = torch.zeros(s_count, 2, dtype=f64, device=device)
    margin = mdp_margin(scenario, config, grid)
    track_cost = stage_cost(states, no_control, scenario.cost)  # [S]
    slab_rows = ny * nt * a_count
    scratch_size = width * min(rows, max(1, config.chunk_rows // slab_rows) * slab_rows)
    scratch = (
        torch.empty(scratch_size, dtype=f32, device=device),
        torch.empty(scratch_size, dtype=i32, device=device),
    )
    values_all = torch.empty(n, rows, width, dtype=f32, device=device)
    cols_all = torch.empty(n, rows, width, dtype=i32, device=device)
    cost = torch.empty(n, rows, dtype=f32, device=device)
    layers: list[Tensor] = []
    for k in range(n):
        mux, muy = _fill_layer(values_all[k], cols_all[k], scenario, grid, config, k, scratch)
        if config.collision_mode == "node":
            pos_x, pos_y = states[:, 0] + refs[k, 0], states[:, 1] + refs[k, 1]
            penalty = _collision_penalty(scenario, config, margin, pos_x, pos_y)
            total = (track_cost + penalty).unsqueeze(1) + control_cost.unsqueeze(0)
            cost[k] = total.reshape(-1).to(f32)
        else:
            base = (track_cost.unsqueeze(1) + control_cost.unsqueeze(0)).view(nx, ny, nt, a_count)
            k1 = (k + 1) % n
            px = (mux + refs[k1, 0]).view(nx, 1, nt, a_count)
            py = (muy + refs[k1, 1]).view(1, ny, nt, a_count)
            collision = _next_collision_cost(scenario, config, margin, px, py)
            cost[k] = (base.to(f32) + collision).reshape(-1)
        csr = make_csr(crow, cols_all[k].view(-1), values_all[k].view(-1), (rows, s_count + 1))
        layers.append(csr)
        if progress is not None:
            progress(1)
    build_s = time.perf_counter() - start_time
    model = TransitionModel(grid, scenario, config, layers, cost, build_s)
    model.stats = {
        "nnz": model.nnz,
        "rows": n * rows,
        "row_width": width,
        "mdp_bytes": model.nbytes,
    }
    return model
