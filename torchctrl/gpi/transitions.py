"""The stochastic transition model P(e′ | k, e, u) and the stage cost L(k, e, u) of the MDP.

**Mean.** For every time layer k, grid state e and action u the mean next error is
μ = g(e, u, r_k, r_{k+1}) from :func:`torchctrl.model.error_dynamics` (the scenario's plant
model, float64); the noise is w ~ N(0, diag(σx², σy², σθ²)) (``scenario.noise_std``), so
e′ = μ + w with independent axes.

**Per-axis distribution.** On one axis with nodes y_0 < … < y_{m−1} (a window of m nodes
around μ, ``MDPConfig.window``, default 2 = the cell that contains μ), the next coordinate X is
mapped to the nodes by linear interpolation after clipping it into the window,
X ↦ interp(clip(X, y_0, y_{m−1})). Its expected node weights are closed-form:

    E[r_t] = (G(y_t) − G(y_{t+1})) / (y_{t+1} − y_t),   G(a) = E[(X − a)₊] = σ(zΦ(z) + φ(z)),
    z = (μ − a)/σ,   w_0 = 1 − E[r_0],   w_t = E[r_{t−1}] − E[r_t],   w_{m−1} = E[r_{m−2}],

with r_t the ramp from y_t to y_{t+1}. The weights sum to 1 (telescoping), are never
underflowing Gaussian point densities (G and Φ are differences of CDFs), reduce exactly to
linear interpolation of the mean as σ → 0 (G(a) → (μ − a)₊), and spread mass over the window as
σ grows (for σ ≫ cell the window's end nodes take the tails). With m = 2 on every axis this is
the multilinear interpolation of the mean over the 8 corners, made noise-aware. The heading
axis is periodic (node indices wrap, no ±π duplicate, no loss).

**Lost state.** On a position axis whose window touches the grid edge, the probability that
X falls beyond the edge node, Φ((y_0 − μ)/σ) or Φ((μ − y_last)/σ), is taken off the edge node
and given to the absorbing "lost" state (column S of every layer): the robot left the grid.
The lost state costs ``lost_cost`` per step forever, V_lost = lost_cost / (1 − γ) (6000 at the
defaults γ = 0.95, 300 per step), more than any state inside the grid. Per row, with
l_x, l_y the per-axis losses: P(lost) = 1 − (1 − l_x)(1 − l_y), the grid weights are the outer
product of the per-axis weights scaled to 1 − P(lost), so every row sums to 1 (in float64;
float32 storage rounds it by < 1e-6). Entries below ``prune_below`` are dropped and the row is
renormalised (it avoids float32 subnormals; their mass is < 1e-11 per row).

**Stage cost.** L(k, e, u) = p̃ᵀQp̃ + q(1 − cos θ̃)² + uᵀRu (:func:`torchctrl.model.stage_cost`)
plus a large collision penalty ``collision_cost`` (default 1000, i.e. more than any tracking
cost on the grid and ~1/6 of the lost state's value), charged either (``collision_mode="node"``)
when the robot disc at the node, p = p̃ + r_k, is closer than the margin m to an obstacle
(clearance from :func:`torchctrl.model.obstacle_clearance`), or (``"next"``) in expectation at
the next step: collision_cost · P(clearance of p⁺ < m) with p⁺ ~ N(μ_p + r_{k+1}, σ²I),
evaluated from the continuous mean so the grid resolution does not blur the obstacle.

**Margin.** m backs the penalty off for the noise (:func:`mdp_margin`): m = z·σ_p with
σ_p = max(σx, σy) and z = ``margin_sigmas`` (default 1.5), the clearance that one step of
position noise crosses in the radial direction with probability ε = 1 − Φ(z) (6.7 % at 1.5);
so the margin grows with the scenario's noise. ``collision_margin`` (metres) overrides it.

**Storage.** One CSR matrix per time layer k (float32 values, int32 indices), rows
(e, u) ↦ s · A + a, columns e′ of layer k + 1 (mod N) plus the lost column S; together they are
the block rows of the global matrix with rows (k, e, u) and columns (k + 1, e′)
(:meth:`TransitionModel.global_csr`). It is built vectorised in chunks of at most
``chunk_rows`` rows, so the peak memory of the build is bounded by the chunk, not the MDP.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import torch

from torchctrl.gpi.grid import Grid
from torchctrl.model import error_dynamics, obstacle_clearance, reference_state, stage_cost
from torchctrl.scenario import ConfigError, Scenario, require_int

__all__ = [
    "separable_means",
    "MDPConfig",
    "TransitionModel",
    "axis_weights",
    "build_transitions",
    "make_csr",
    "mdp_margin",
]

_SQRT2 = math.sqrt(2.0)
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)


@dataclass(frozen=True)
class MDPConfig:
    """How the MDP is built from the scenario and the grid."""

    window: tuple[int, int, int] = (2, 2, 2)
    """Nodes per axis (p̃x, p̃y, θ̃) that a transition spreads over; 2 = the cell around μ."""
    prune_below: float = 1e-12
    """Transition probabilities below this are dropped (the row is renormalised)."""
    lost_cost: float = 300.0
    """Stage cost per step of the absorbing lost state (left the grid), forever: V_lost =
    lost_cost/(1 − γ). It must exceed every stage cost on the grid (max p̃ᵀQp̃ + 4q + uᵀRu, 166
    on the ±3 m grid), so that leaving the grid never looks cheaper than staying on it."""
    collision_cost: float = 1000.0
    """Penalty added to the stage cost where the robot disc is within the margin of an obstacle
    (per unit probability in the "next" mode); larger than any tracking cost on the grid."""
    collision_margin: float | None = None
    """Clearance (metres, robot disc to obstacle edge) below which the collision penalty
    applies. None: derived from the noise, margin_sigmas · max(σx, σy) (:func:`mdp_margin`)."""
    margin_sigmas: float = 1.5
    """z of the derived margin z·σ_p: one step of position noise crosses it (radially) with
    probability 1 − Φ(z) (1.5: 6.7 %). Ignored when ``collision_margin`` is given."""
    collision_mode: str = "next"
    """Where the collision penalty is charged: ``"node"`` = at the current grid node (clearance
    of p̃ + r_k < margin), ``"next"`` = in expectation at the next step, collision_cost ·
    P(clearance of the next position < margin) from the continuous mean next position and
    the position noise (Φ of the signed radial distance), which the grid does not blur."""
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
            if value is None and name == "collision_margin":
                continue
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ConfigError(f"mdp.{name}: must be finite and ≥ 0, got {value!r}")
        if self.collision_mode not in ("node", "next"):
            raise ConfigError(
                f"mdp.collision_mode: must be 'node' or 'next', got {self.collision_mode!r}"
            )
        require_int(self.chunk_rows, "mdp.chunk_rows", 1)

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


def mdp_margin(scenario: Scenario, config: MDPConfig) -> float:
    """The collision margin m in metres: ``collision_margin`` if given, else z·max(σx, σy)."""
    if config.collision_margin is not None:
        return float(config.collision_margin)
    return config.margin_sigmas * max(scenario.noise_std[0], scenario.noise_std[1])


def _phi_cdf(z: torch.Tensor) -> torch.Tensor:
    """Standard normal CDF Φ(z), accurate in both tails (erfc)."""
    return 0.5 * torch.erfc(-z / _SQRT2)


def _ramp_mean(mu: torch.Tensor, a: torch.Tensor, sigma: float) -> torch.Tensor:
    """G(a) = E[(X − a)₊] for X ~ N(μ, σ²); (μ − a)₊ for σ = 0."""
    d = mu - a
    if sigma == 0.0:
        return torch.clamp(d, min=0.0)
    z = d / sigma
    return sigma * (z * _phi_cdf(z) + _INV_SQRT_2PI * torch.exp(-0.5 * z * z))


def _tail(d: torch.Tensor, sigma: float) -> torch.Tensor:
    """P(X − μ > d) = Φ(−d/σ); the indicator d < 0 for σ = 0."""
    if sigma == 0.0:
        return (d < 0).to(d.dtype)
    return _phi_cdf(-d / sigma)


def axis_weights(
    mu: torch.Tensor, nodes: torch.Tensor, sigma: float, window: int, periodic: bool
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Node indices, weights and lost mass of X ~ N(μ, σ²) on one axis (see the module doc).

    Args:
        mu: [R] float64 means.
        nodes: [n] float64 strictly increasing nodes (for ``periodic``: inside [−π, π) and
            period 2π).
        sigma: noise standard deviation (≥ 0).
        window: m ≥ 2 nodes per row (≤ n).
        periodic: wrap indices (heading axis); no mass is lost.

    Returns:
        idx [R, m] int64 node indices, w [R, m] float64 weights ≥ 0, lost [R] float64 with
        w.sum(1) + lost = 1.
    """
    mu = mu.contiguous()
    n = int(nodes.numel())
    m = int(window)
    if m > n:
        raise ConfigError(f"mdp.window: {m} nodes per axis but the axis has only {n}")
    offsets = torch.arange(m, device=mu.device)
    if periodic:
        period = 2.0 * math.pi
        mu = nodes[0] + torch.remainder(mu - nodes[0], period)
        j = torch.searchsorted(nodes, mu, right=True)  # 1 … n nodes ≤ μ

        def pos(i: torch.Tensor) -> torch.Tensor:
            return nodes[torch.remainder(i, n)] + period * torch.div(i, n, rounding_mode="floor")

    else:
        j = torch.searchsorted(nodes, mu, right=True)  # 0 … n

        def pos(i: torch.Tensor) -> torch.Tensor:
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


def make_csr(
    crow: torch.Tensor, col: torch.Tensor, val: torch.Tensor, shape: tuple[int, int]
) -> torch.Tensor:
    """A torch CSR tensor without the beta/invariant-check warnings (we build valid CSR)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(crow, col, val, size=shape, check_invariants=False)


@dataclass
class TransitionModel:
    """The built MDP: per-layer CSR transitions and float32 stage costs.

    ``layers[k]`` is [S·A, S + 1] CSR float32 (int32 indices): row s·A + a, column e′ of
    layer (k + 1) mod N, column S = lost. ``cost[k]`` is [S·A] float32 L(k, e, u).
    """

    grid: Grid
    scenario: Scenario
    config: MDPConfig
    layers: list[torch.Tensor]
    cost: torch.Tensor
    build_s: float = 0.0
    stats: dict[str, Any] = field(default_factory=dict)

    _scratch: torch.Tensor | None = None

    @property
    def device(self) -> torch.device:
        return self.cost.device

    def scratch_f64(self, numel: int) -> torch.Tensor:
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
        total = self.cost.numel() * self.cost.element_size()
        for p in self.layers:
            for t in (p.crow_indices(), p.col_indices(), p.values()):
                total += t.numel() * t.element_size()
        return int(total)

    def lost_value(self, gamma: float) -> float:
        """V of the absorbing lost state: lost_cost / (1 − γ)."""
        return self.config.lost_cost / (1.0 - gamma)

    def dense_layer(self, k: int) -> torch.Tensor:
        """Layer k as a dense float64 [S·A, S + 1] matrix (tests, tiny grids only)."""
        return self.layers[k].to_dense().to(torch.float64)

    def global_csr(self) -> torch.Tensor:
        """The one CSR matrix [N·S·A, N·S + 1], rows (k, e, u), columns (k + 1, e′) + lost.

        Column of (k′, e′) = k′·S + e′; the lost state is the last column N·S.
        """
        s = self.grid.n_states
        n = self.grid.period
        crows, cols, vals = [torch.zeros(1, dtype=torch.int64, device=self.device)], [], []
        offset = 0
        for k, p in enumerate(self.layers):
            c = p.col_indices().to(torch.int64)
            k1 = (k + 1) % n
            cols.append(torch.where(c == s, n * s, c + k1 * s))
            vals.append(p.values())
            crows.append(p.crow_indices()[1:].to(torch.int64) + offset)
            offset += int(p.values().numel())
        crow = torch.cat(crows)
        return make_csr(
            crow, torch.cat(cols), torch.cat(vals), (n * s * self.grid.n_actions, n * s + 1)
        )


def _collision_penalty(
    scenario: Scenario, config: MDPConfig, pos_x: torch.Tensor, pos_y: torch.Tensor
) -> torch.Tensor:
    """``collision_cost`` where the robot disc's clearance is below the margin, else 0."""
    if not scenario.obstacles or config.collision_cost == 0.0:
        return torch.zeros_like(pos_x)
    clearance = torch.stack(obstacle_clearance(pos_x, pos_y, scenario), dim=-1).min(dim=-1).values
    return torch.where(
        clearance < mdp_margin(scenario, config),
        torch.full_like(pos_x, config.collision_cost),
        torch.zeros_like(pos_x),
    )


def _expected_next_collision(
    scenario: Scenario, config: MDPConfig, px: torch.Tensor, py: torch.Tensor
) -> torch.Tensor:
    """collision_cost · P(robot disc within the margin of an obstacle at the next step).

    The next position is N((px, py), σ²I) with σ = the larger position noise; per obstacle the
    probability is Φ((margin − d)/σ) with d the clearance of the mean (exact in the radial
    direction for a disc much larger than σ), summed over obstacles and capped at 1.
    """
    shape = torch.broadcast_shapes(px.shape, py.shape)
    if not scenario.obstacles or config.collision_cost == 0.0:
        return torch.zeros(shape, dtype=torch.float32, device=px.device)
    sigma = max(scenario.noise_std[0], scenario.noise_std[1])
    total = torch.zeros(shape, dtype=torch.float32, device=px.device)
    px32, py32 = px.to(torch.float32), py.to(torch.float32)
    margin = mdp_margin(scenario, config)
    for obs in scenario.obstacles:
        # the squares are small broadcast factors; only their sum is full size
        dist = torch.sqrt((px32 - obs.x) ** 2 + (py32 - obs.y) ** 2)
        reach = margin + obs.radius + scenario.robot_radius  # penalised if dist < reach
        if sigma > 0:
            total += torch.special.ndtr((reach - dist) / sigma)
        else:
            total += (dist < reach).to(torch.float32)
    return config.collision_cost * total.clamp(max=1.0)


def _prune_axis(
    w: torch.Tensor, lost: torch.Tensor, threshold: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Zero weights (and lost mass) below ``threshold``; rescale so w.sum(1) + lost = 1."""
    if threshold > 0.0:
        w = torch.where(w < threshold, 0.0, w)
        lost = torch.where(lost < threshold, 0.0, lost)
    total = w.sum(dim=1) + lost
    return w / total.unsqueeze(1), lost / total


def _interleave(dst: torch.Tensor, src: torch.Tensor, block: int = 8192) -> None:
    """dst[r, c] = src[c, r] for dst [R, W], src [W, R], in cache-sized row blocks."""
    rows = dst.shape[0]
    for r0 in range(0, rows, block):
        r1 = min(rows, r0 + block)
        dst[r0:r1].t().copy_(src[:, r0:r1])


def separable_means(
    scenario: Scenario, grid: Grid, k: int, device: torch.device
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The mean next error per axis, using that the error dynamics separate by axis.

    μx depends on (p̃x, θ̃, u) only, μy on (p̃y, θ̃, u), μθ on (θ̃, u) (for both plants: the
    position update depends on the heading, never on the other coordinate). Each is
    evaluated with :func:`torchctrl.model.error_dynamics` on the reduced set, with the
    other coordinate 0, instead of on all S·A rows.

    Returns:
        μx [Nx, Nθ, A], μy [Ny, Nθ, A], μθ [Nθ, A] (float64, θ̃ wrapped).
    """
    f64 = torch.float64
    refs = reference_state(scenario, torch.tensor([k, k + 1], dtype=f64)).to(device)
    th = grid.theta_nodes.to(device)
    acts = grid.actions.to(device)
    nt, na = th.numel(), acts.shape[0]

    def means(pos: torch.Tensor, axis: int) -> torch.Tensor:
        npos = pos.numel()
        e = torch.zeros(npos, nt, na, 3, dtype=f64, device=device)
        e[..., axis] = pos.view(-1, 1, 1)
        e[..., 2] = th.view(1, -1, 1)
        u = acts.view(1, 1, na, 2).expand(npos, nt, na, 2)
        shape = e.shape
        mu = error_dynamics(
            e.reshape(-1, 3),
            u.reshape(-1, 2),
            refs[0].expand(e.numel() // 3, 3),
            refs[1].expand(e.numel() // 3, 3),
            scenario.dt,
            scenario.plant,
        )
        return mu.reshape(shape)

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


@dataclass
class _LayerFactors:
    """The separable factors of one time layer's rows (ta = Nθ·A).

    ``wxt``/``cxt`` [mx, mθ, Nx, ta]: the x·θ corner weights (float32) and column offsets
    (int32), ``wy``/``cy`` [my, Ny, ta] the y ones, ``lx`` [Nx, 1, ta] and ``ly`` [1, Ny, ta]
    the per-axis lost mass, ``mux`` [Nx, Nθ, A] and ``muy`` [Ny, Nθ, A] the mean next errors.
    """

    wxt: torch.Tensor
    cxt: torch.Tensor
    wy: torch.Tensor
    cy: torch.Tensor
    lx: torch.Tensor
    ly: torch.Tensor
    mux: torch.Tensor
    muy: torch.Tensor


def _layer_factors(
    scenario: Scenario, grid: Grid, config: MDPConfig, k: int, device: torch.device
) -> _LayerFactors:
    """Per-axis weights of layer k, the heading factor folded into the x factor.

    The heading factor depends on (θ, a) only: folding it into the x factor on the small
    [Nx, θ·A] arrays first makes each corner of a row cost one multiply (value) and one add
    (column) over the big array.
    """
    f32, i32 = torch.float32, torch.int32
    nx, ny, nt = grid.shape
    mx, my, mt = config.window
    sig_x, sig_y, sig_t = scenario.noise_std
    mux, muy, mut = separable_means(scenario, grid, k, device)
    ix, wx, lx = axis_weights(mux.reshape(-1), grid.x_nodes.to(device), sig_x, mx, False)
    iy, wy, ly = axis_weights(muy.reshape(-1), grid.y_nodes.to(device), sig_y, my, False)
    it, wt, lt = axis_weights(mut.reshape(-1), grid.theta_nodes.to(device), sig_t, mt, True)
    wx, lx = _prune_axis(wx, lx, config.prune_below)
    wy, ly = _prune_axis(wy, ly, config.prune_below)
    wt, _ = _prune_axis(wt, lt, config.prune_below)
    ta = nt * grid.n_actions
    wxt = wx.view(nx, ta, mx, 1) * wt.view(1, ta, 1, mt)
    cxt = ix.view(nx, ta, mx, 1) * (ny * nt) + it.view(1, ta, 1, mt)
    return _LayerFactors(
        wxt=wxt.permute(2, 3, 0, 1).to(f32).contiguous(),
        cxt=cxt.permute(2, 3, 0, 1).to(i32).contiguous(),
        wy=wy.view(ny, ta, my).permute(2, 0, 1).to(f32).contiguous(),
        cy=(iy * nt).view(ny, ta, my).permute(2, 0, 1).to(i32).contiguous(),
        lx=lx.to(f32).view(nx, 1, ta),
        ly=ly.to(f32).view(1, ny, ta),
        mux=mux,
        muy=muy,
    )


def _fill_layer(
    vals: torch.Tensor,
    cols: torch.Tensor,
    f: _LayerFactors,
    grid: Grid,
    config: MDPConfig,
    scratch: tuple[torch.Tensor, torch.Tensor],
) -> None:
    """Write one layer's rows: vals, cols [rows, corners + 1] (the last entry: the lost column).

    In chunks of whole x-slabs (≤ ``chunk_rows`` rows), corners are computed corner-major into
    the contiguous scratch buffers (fast, vectorised) and interleaved into the rows by a
    cache-blocked transposing copy.
    """
    nx, ny, nt = grid.shape
    mx, my, mt = config.window
    corners = mx * my * mt
    width = corners + 1
    ta = nt * grid.n_actions
    slab_rows = ny * ta
    xs_per_chunk = max(1, config.chunk_rows // slab_rows)
    v_scratch, c_scratch = scratch
    for x0 in range(0, nx, xs_per_chunk):
        x1 = min(nx, x0 + xs_per_chunk)
        chunk = (x1 - x0) * slab_rows
        v_cm = v_scratch[: width * chunk].view(width, x1 - x0, ny, ta)
        c_cm = c_scratch[: width * chunk].view(width, x1 - x0, ny, ta)
        corner = 0
        for ax in range(mx):
            for ay in range(my):
                for at in range(mt):
                    wxt, cxt = f.wxt[ax, at, x0:x1].unsqueeze(1), f.cxt[ax, at, x0:x1].unsqueeze(1)
                    torch.mul(wxt, f.wy[ay].unsqueeze(0), out=v_cm[corner])
                    torch.add(cxt, f.cy[ay].unsqueeze(0), out=c_cm[corner])
                    corner += 1
        lxc = f.lx[x0:x1]
        torch.sub(lxc + f.ly, lxc * f.ly, out=v_cm[corners])
        c_cm[corners] = grid.n_states
        r0 = x0 * slab_rows
        _interleave(vals[r0 : r0 + chunk], v_cm.view(width, chunk))
        _interleave(cols[r0 : r0 + chunk], c_cm.view(width, chunk))


def _layer_cost(
    scenario: Scenario,
    config: MDPConfig,
    grid: Grid,
    k: int,
    refs: torch.Tensor,
    f: _LayerFactors,
    tracking: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
) -> torch.Tensor:
    """L(k, e, u) [S·A] float32: tracking and control cost plus the collision penalty.

    ``tracking`` = (states [S, 3], the state part of the stage cost [S], the control part [A]).
    """
    nx, ny, nt = grid.shape
    a_count = grid.n_actions
    states, track_cost, control_cost = tracking
    if config.collision_mode == "node":
        penalty = _collision_penalty(
            scenario, config, states[:, 0] + refs[k, 0], states[:, 1] + refs[k, 1]
        )
        total = (track_cost + penalty).unsqueeze(1) + control_cost.unsqueeze(0)
        return total.reshape(-1).to(torch.float32)
    base = (track_cost.unsqueeze(1) + control_cost.unsqueeze(0)).view(nx, ny, nt, a_count)
    k1 = (k + 1) % grid.period
    px = (f.mux + refs[k1, 0]).view(nx, 1, nt, a_count)
    py = (f.muy + refs[k1, 1]).view(1, ny, nt, a_count)
    return (base.to(torch.float32) + _expected_next_collision(scenario, config, px, py)).reshape(-1)


def build_transitions(
    scenario: Scenario,
    grid: Grid,
    config: MDPConfig | None = None,
    device: str | torch.device = "cpu",
    progress: Callable[[int], None] | None = None,
) -> TransitionModel:
    """Build the per-layer transition matrices and stage costs (see the module doc).

    Every row stores a fixed number of entries, mx·my·mθ grid corners + the lost column
    (9 at the default window), so the build is a pure broadcast over
    [Nx, Ny, Nθ, A, corners] with no compaction pass; pruned weights and a zero lost mass
    are stored as explicit zeros. One time layer (at most ``chunk_rows`` rows at a time) is
    in flight at once, which bounds the transient memory.

    Args:
        scenario: the task (plant, Δ, reference, σ, obstacles, cost weights).
        grid: the discretisation.
        config: build options (window, pruning, lost/collision penalties, chunking).
        device: where to build and keep the tensors ("cpu" or "cuda").
        progress: called with 1 after every finished time layer (e.g. a tqdm ``update``).
    """
    config = config or MDPConfig()
    device = torch.device(device)
    start_time = time.perf_counter()
    _check_sizes(grid, config)
    f64, f32, i32 = torch.float64, torch.float32, torch.int32
    s_count, a_count, n = grid.n_states, grid.n_actions, grid.period
    width = config.window[0] * config.window[1] * config.window[2] + 1
    rows = s_count * a_count
    states = grid.states().to(device)  # [S, 3]
    refs = reference_state(scenario, torch.arange(n, dtype=f64)).to(device)  # [N, 3]
    crow = torch.arange(0, rows * width + 1, width, dtype=i32, device=device)  # shared by layers
    control_cost = stage_cost(
        torch.zeros(a_count, 3, dtype=f64, device=device), grid.actions.to(device), scenario.cost
    )
    track_cost = stage_cost(
        states, torch.zeros(s_count, 2, dtype=f64, device=device), scenario.cost
    )
    slab_rows = grid.shape[1] * grid.shape[2] * a_count
    scratch_size = width * min(rows, max(1, config.chunk_rows // slab_rows) * slab_rows)
    scratch = (
        torch.empty(scratch_size, dtype=f32, device=device),
        torch.empty(scratch_size, dtype=i32, device=device),
    )
    values_all = torch.empty(n, rows, width, dtype=f32, device=device)
    cols_all = torch.empty(n, rows, width, dtype=i32, device=device)
    cost = torch.empty(n, rows, dtype=f32, device=device)
    layers: list[torch.Tensor] = []
    for k in range(n):
        factors = _layer_factors(scenario, grid, config, k, device)
        _fill_layer(values_all[k], cols_all[k], factors, grid, config, scratch)
        cost[k] = _layer_cost(
            scenario, config, grid, k, refs, factors, (states, track_cost, control_cost)
        )
        layers.append(
            make_csr(crow, cols_all[k].view(-1), values_all[k].view(-1), (rows, s_count + 1))
        )
        if progress is not None:
            progress(1)
    model = TransitionModel(
        grid=grid,
        scenario=scenario,
        config=config,
        layers=layers,
        cost=cost,
        build_s=time.perf_counter() - start_time,
    )
    model.stats = {
        "nnz": model.nnz,
        "rows": n * rows,
        "row_width": width,
        "mdp_bytes": model.nbytes,
    }
    return model
