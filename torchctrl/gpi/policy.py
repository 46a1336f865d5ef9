"""The deployable GPI policy: a TorchScript :class:`TrackingPolicy` of kind ``"gpi-tabular"``.

It maps (state, k) to the error e = (x − rx_k, y − ry_k, wrap(θ − α_k)) and the layer k mod N,
then acts in one of two modes (``lookahead``, recorded in the file's metadata): **nearest cell**,
the greedy action of the nearest grid node (per axis, θ periodic, else the boundary node), or
**one-step lookahead**, u = argmin_u uᵀRu + γ·Ṽ_{k+1}(μ(x, u)) over the candidate controls
(default: the MDP's actions), μ the mean next error under the MDP's plant, Ṽ the multilinear
interpolation of V (blending into V_lost over one edge cell outside the grid, plus
``off_grid_slope`` per metre beyond, so a robot off the grid steers back).

On uniform axes (:meth:`GpiTabularPolicy.act_fused`) the collision charge is collision_cost ·
[Σ_{plant, obstacle} P(clearance of p⁺ < margin) + min_escape Σ_{plant, obstacle} P(clearance of
p⁺⁺ < margin)] under both plant models (the deployed plant may differ), p⁺ ~ N(mean step, σ²I),
p⁺⁺ ~ N(mean of a slow escape move (v_min, ω ∈ {ω_min, 0, ω_max}) after p⁺, 2σ²I): a candidate is
safe only if the robot can still get away. Non-uniform axes (:meth:`GpiTabularPolicy.act_generic`)
charge Σ_obstacle P(clearance of p⁺ < margin) under the MDP's plant. The module runs without
torchctrl: :func:`plant_step_mean` is its own copy of the mean plant step.
"""

import math

import torch
from torch import Tensor

from torchctrl.gpi.grid import Grid
from torchctrl.policies.base import TrackingPolicy
from torchctrl.scenario import Scenario


def _pad_nodes(nodes: Tensor) -> Tensor:
    """[n] axis nodes → [n + 2]: one more node on each side at the edge cells' spacing."""
    lo = nodes[:1] - (nodes[1:2] - nodes[:1])
    hi = nodes[-1:] + (nodes[-1:] - nodes[-2:-1])
    return torch.cat([lo, nodes, hi])


def plant_step_mean(state: Tensor, control: Tensor, dt: float, exact: bool) -> Tensor:
    """Noise-free plant step of :func:`torchctrl.model.dynamics` for [..., 3] states and [..., 2]
    controls: p⁺ = p + Δ·v·sinc(ωΔ/2)·[cos, sin](θ + ωΔ/2) if ``exact``, else p + Δ·v·[cos, sin]θ;
    θ⁺ = θ + Δω."""
    x, y, th = state[..., 0], state[..., 1], state[..., 2]
    v, w = control[..., 0], control[..., 1]
    if exact:
        half = 0.5 * w * dt
        small = torch.abs(half) < 1e-4
        safe = torch.where(small, torch.ones_like(half), half)
        h2 = half * half
        sinc = torch.where(small, 1.0 - h2 / 6.0 + h2 * h2 / 120.0, torch.sin(safe) / safe)
        gain = dt * v * sinc
        heading = th + half
    else:
        gain = dt * v
        heading = th
    return torch.stack(
        [x + gain * torch.cos(heading), y + gain * torch.sin(heading), th + dt * w], dim=-1
    )


def _uniform(nodes: Tensor) -> bool:
    """Whether the axis nodes are equally spaced (to 1e-9 of the spacing)."""
    d = nodes[1:] - nodes[:-1]
    return bool((d - d.mean()).abs().max() <= 1e-9 * float(d.mean().abs()))


def _collision_moves(scenario: Scenario, cand: Tensor) -> Tensor:
    """[C, P, J, 3] mean moves from the origin pose: P = 2 plant models (0 the scenario's, 1 the
    other), J = 1 + E: 0 the candidate's step, j ≥ 1 the candidate then the slow escape move
    (v_min, ω_j), ω_j ∈ {ω_min, 0, ω_max}."""
    c, dt, own_exact = cand.shape[0], float(scenario.dt), scenario.plant == "exact"
    low, high = scenario.control_low, scenario.control_high
    v_min = float(low[0])
    rows = [[v_min, float(low[1])], [v_min, 0.0], [v_min, float(high[1])]]
    escapes = torch.tensor(rows, dtype=torch.float64)
    e = escapes.shape[0]
    zero = torch.zeros(c, 3, dtype=torch.float64)
    moves = torch.zeros(c, 2, 1 + e, 3, dtype=torch.float64)
    for p, exact in enumerate((own_exact, not own_exact)):
        first = plant_step_mean(zero, cand, dt, exact)  # [C, 3]
        moves[:, p, 0] = first
        for j in range(e):
            moves[:, p, 1 + j] = plant_step_mean(first, escapes[j].expand(c, 2), dt, exact)
    return moves


class GpiTabularPolicy(TrackingPolicy):
    """Tabular GPI policy ``u[B, 2] = policy(state[B, 3] float32, k[B] int64)``.

    Buffers (float32 unless noted): ``x_mid``/``y_mid`` (axis-node midpoints), ``theta_mid``
    [Nθ + 1] (midpoints of the periodically extended heading nodes ``theta_ext`` [Nθ + 2]),
    ``actions`` [A, 2], ``table`` [N, Nx, Ny, Nθ] int16 greedy actions, ``values_pad``
    [N, Nx + 2, Ny + 2, Nθ] (V with one V_lost node each side of x and y at ``x_pad``/``y_pad``);
    the fused lookahead's in :meth:`_init_value_tables` and :meth:`_init_collision_tables`.
    """

    lookahead: bool
    use_next_collision: bool
    collision_cost: float
    collision_margin: float
    position_sigma: float
    gamma: float
    lost_value: float
    off_grid_slope: float
    n_theta: int
    fast: bool
    n_cand: int
    collision_scale: float
    actions: Tensor
    cand_dtheta: Tensor
    cand_effort: Tensor
    cand_effort_row: Tensor
    cand_gain: Tensor
    cand_turn: Tensor
    candidates: Tensor
    cell_inv: Tensor
    cell_period: Tensor
    cell_stride: Tensor
    cell_top: Tensor
    corner_base: Tensor
    corner_bits: Tensor
    corner_off: Tensor
    corner_sign: Tensor
    layer_row: Tensor
    move_xy: Tensor
    near_dist2: Tensor
    obs_centres: Tensor
    off_grid_scale: Tensor
    pad_top: Tensor
    obstacles: Tensor
    quarter_turn: Tensor
    risk_mix: Tensor
    risk_offset: Tensor
    risk_reach: Tensor
    risk_scale: Tensor
    step_const: Tensor
    step_cos: Tensor
    step_sin: Tensor
    swap_sign: Tensor
    table: Tensor
    theta_ext: Tensor
    theta_mid: Tensor
    values_ext: Tensor
    values_pad: Tensor
    x_mid: Tensor
    x_pad: Tensor
    y_mid: Tensor
    y_pad: Tensor

    def __init__(
        self,
        scenario: Scenario,
        grid: Grid,
        policy: Tensor,
        values: Tensor,
        gamma: float,
        lost_value: float,
        lookahead: bool = False,
        candidates: Tensor | None = None,
        next_collision: tuple[float, float] | None = None,
        off_grid_slope: float | None = None,
    ) -> None:
        super().__init__(scenario)
        n, s = grid.period, grid.n_states
        if tuple(policy.shape) != (n, s):
            raise ValueError(f"policy: expected shape {(n, s)}, got {tuple(policy.shape)}")
        if tuple(values.shape) not in ((n, s + 1), (n, s)):
            raise ValueError(f"values: expected shape {(n, s + 1)}, got {tuple(values.shape)}")
        nx, ny, nt = grid.shape
        f32 = torch.float32
        xs, ys, ts = grid.x_nodes, grid.y_nodes, grid.theta_nodes
        self.register_buffer("x_mid", (0.5 * (xs[1:] + xs[:-1])).to(f32))
        self.register_buffer("y_mid", (0.5 * (ys[1:] + ys[:-1])).to(f32))
        ext = torch.cat([ts[-1:] - 2 * math.pi, ts, ts[:1] + 2 * math.pi])
        self.register_buffer("theta_mid", (0.5 * (ext[1:] + ext[:-1])).to(f32))
        self.register_buffer("theta_ext", ext.to(f32))
        cand = self._init_candidates(scenario, grid, candidates)
        # the (x, y, θ) bits of the 8 corners of the interpolation
        bits = torch.tensor([[c >> 2 & 1, c >> 1 & 1, c & 1] for c in range(8)], dtype=torch.int64)
        self.register_buffer("corner_bits", bits)
        reach = [[o.x, o.y, o.radius + scenario.robot_radius] for o in scenario.obstacles]
        obs = torch.tensor(reach, dtype=f32).reshape(-1, 3)
        self.register_buffer("obstacles", obs)
        self.use_next_collision = next_collision is not None and obs.shape[0] > 0
        self.collision_cost = float(next_collision[0]) if next_collision is not None else 0.0
        self.collision_margin = float(next_collision[1]) if next_collision is not None else 0.0
        self.position_sigma = float(scenario.position_sigma)
        self.register_buffer("table", policy.to(torch.int16).reshape(n, nx, ny, nt).cpu())
        table_values = values[:, : grid.n_states].to(f32).reshape(n, nx, ny, nt).cpu()
        # one V_lost node each side of x and y: Ṽ blends into V_lost over one cell outside
        padded = torch.nn.functional.pad(table_values, (0, 0, 1, 1, 1, 1), value=float(lost_value))
        self.register_buffer("values_pad", padded)
        self.register_buffer("x_pad", _pad_nodes(xs).to(f32))
        self.register_buffer("y_pad", _pad_nodes(ys).to(f32))
        self.lookahead = bool(lookahead)
        self.gamma = float(gamma)
        self.lost_value = float(lost_value)
        # beyond the padded grid Ṽ = V_lost for every candidate: charge the distance beyond it
        # (default: lost_cost = (1 − γ)·V_lost per metre), so a robot off the grid steers back
        slope = (1.0 - gamma) * lost_value if off_grid_slope is None else off_grid_slope
        self.off_grid_slope = float(slope)
        self.n_theta = nt
        # the fused lookahead (act_fused) needs uniform axes and < 2²⁴ table entries
        uniform_theta = ts[0] + 2 * math.pi / nt * torch.arange(nt, dtype=torch.float64)
        theta_ok = nt >= 2 and bool((ts - uniform_theta).abs().max() < 1e-9)
        self.n_cand = cand.shape[0]
        moves = _collision_moves(scenario, cand)  # [C, P, J, 3]
        self._init_value_tables(grid, moves[:, 0, 0])
        self.fast = _uniform(xs) and _uniform(ys) and theta_ok and self.values_ext.numel() < 2**24
        self._init_collision_tables(moves[..., :2])
        self.register_buffer("cand_effort_row", self.cand_effort.view(1, -1).clone())

    def _init_candidates(self, scenario: Scenario, grid: Grid, candidates: Tensor | None) -> Tensor:
        """Register ``candidates`` [C, 2], ``actions`` [A, 2] and the candidates' constants of
        the mean plant step, p⁺ = p + gain·[cos, sin](θ + turn), θ⁺ = θ + dtheta, and effort
        uᵀRu; returns the candidates (float64, exactly feasible in float32)."""
        f32, f64 = torch.float32, torch.float64
        cand = grid.actions if candidates is None else torch.as_tensor(candidates, dtype=f64)
        if cand.dim() != 2 or cand.shape[1] != 2:
            raise ValueError(f"candidates: expected [C, 2] controls, got {tuple(cand.shape)}")
        low = torch.tensor(scenario.control_low, dtype=f64)
        high = torch.tensor(scenario.control_high, dtype=f64)
        for name, controls in (("candidates", cand), ("actions", grid.actions)):
            if not bool(((controls >= low - 1e-9) & (controls <= high + 1e-9)).all()):
                raise ValueError(f"{name}: every control must lie inside the control bounds")
        # forward() returns these rows unclamped: make them exactly feasible in float32
        low32, high32 = low.to(f32), high.to(f32)
        cand = torch.maximum(torch.minimum(cand.to(f32), high32), low32).double()
        self.register_buffer("candidates", cand.to(f32))
        actions = torch.maximum(torch.minimum(grid.actions.to(f32), high32), low32)
        self.register_buffer("actions", actions)
        zero = torch.zeros(cand.shape[0], 3, dtype=f64)
        unit = plant_step_mean(zero, cand, float(scenario.dt), scenario.plant == "exact")
        self.register_buffer("cand_gain", torch.hypot(unit[:, 0], unit[:, 1]).to(f32))
        self.register_buffer("cand_turn", torch.atan2(unit[:, 1], unit[:, 0]).to(f32))
        self.register_buffer("cand_dtheta", unit[:, 2].to(f32))
        effort = (cand * cand * torch.tensor(scenario.cost.R, dtype=f64)).sum(1)
        self.register_buffer("cand_effort", effort.to(f32))
        return cand

    def _init_value_tables(self, grid: Grid, own: Tensor) -> None:
        """The value part of the fused lookahead (C candidates, the MDP's plant, one step, in cell
        units). Plant steps are rotation-equivariant: from the pose (p, θ) a move lands at
        p + R(θ)·d, d its displacement from the origin pose (``own`` [C, 3]: (d_x, d_y, Δθ)), so
        the tables hold d and at run time only cos θ, sin θ are computed.

        * ``layer_row`` [N, 4, 1]: per layer k the bias of u = x·inv + bias, bias =
          −(r_{(k+1) mod N} + origin)·inv + pad (pad = 1 on x, y: the V_lost nodes), and the flat
          offset of layer k + 1 in ``values_ext``;
        * ``step_const``, ``step_cos``, ``step_sin`` [3, C]: u⁺ = u + const + cos θ·A + sin θ·B,
          A = inv ⊙ (d_x, d_y, 0), B = inv ⊙ (−d_y, d_x, 0), const = inv ⊙ (0, 0, Δθ);
        * ``values_ext``: γ·V [N, Nx + 2, Ny + 2, Nθ + 1] flattened, θ periodically extended by
          one column, so a cell's 8 corners are base + ``corner_off`` [8] (one ``take``);
        * ``cell_period``/``cell_top`` [3, 1]: u ← u − P·floor(u/P) (P = Nθ on θ, 2²⁰ on x, y,
          which sends u < 0 far past the top), clamped to the last cell (on x, y: V_lost).
        """
        f32, f64 = torch.float32, torch.float64
        xs, ys, ts = grid.x_nodes.double(), grid.y_nodes.double(), grid.theta_nodes.double()
        nx, ny, nt = xs.numel(), ys.numel(), ts.numel()
        dth = 2 * math.pi / nt
        spans = [(nx - 1) / float(xs[-1] - xs[0]), (ny - 1) / float(ys[-1] - ys[0]), 1.0 / dth]
        inv = torch.tensor(spans, dtype=f64)
        zeros_c = torch.zeros(own.shape[0], dtype=f64)
        a_rows = torch.stack([own[:, 0], own[:, 1], zeros_c]) * inv.view(3, 1)
        b_rows = torch.stack([-own[:, 1], own[:, 0], zeros_c]) * inv.view(3, 1)
        const = torch.stack([zeros_c, zeros_c, own[:, 2]]) * inv.view(3, 1)
        self.register_buffer("step_cos", a_rows.to(f32))
        self.register_buffer("step_sin", b_rows.to(f32))
        self.register_buffer("step_const", const.to(f32))
        self.register_buffer("quarter_turn", torch.tensor([0.0, -0.5 * math.pi], dtype=f32))
        n = self.period
        idx = torch.remainder(torch.arange(n) + 1, n)
        padded = self.values_pad  # [N, Nx + 2, Ny + 2, Nθ]
        ext = torch.cat([padded, padded[..., :1]], dim=3).contiguous()
        self.register_buffer("values_ext", (self.gamma * ext).reshape(-1))
        block = (nx + 2) * (ny + 2) * (nt + 1)
        strides = torch.tensor([(ny + 2) * (nt + 1), nt + 1, 1], dtype=f64)
        bits = torch.tensor([[b >> 2 & 1, b >> 1 & 1, b & 1] for b in range(8)], dtype=f64)
        self.register_buffer("corner_off", (bits @ strides).to(f32))
        self.register_buffer("cell_stride", strides.to(f32).view(3, 1))
        origin = torch.tensor([float(xs[0]), float(ys[0]), float(ts[0])], dtype=f64)
        pad = torch.tensor([1.0, 1.0, 0.0], dtype=f64)
        bias = -(self.reference[idx].double() + origin) * inv + pad
        row = torch.cat([bias, (idx.to(f64) * block).unsqueeze(1)], dim=1)
        self.register_buffer("layer_row", row.to(f32).unsqueeze(2))  # [N, 4, 1]
        self.register_buffer("cell_inv", inv.to(f32).view(3, 1))
        self.register_buffer("pad_top", torch.tensor([nx + 1.0, ny + 1.0], dtype=f32).view(1, 2, 1))
        scale = self.off_grid_slope / inv[:2]  # per cell unit beyond the padded grid
        self.register_buffer("off_grid_scale", scale.to(f32).view(1, 2, 1))
        far = float(2**20)
        period = torch.tensor([far, far, float(nt)], dtype=f32)
        self.register_buffer("cell_period", period.view(3, 1))
        top = 1e-4  # below the last node of the padded axis, so floor() stays inside the table
        tops = [nx + 1.0 - top, ny + 1.0 - top, nt - top]
        self.register_buffer("cell_top", torch.tensor(tops, dtype=f32).view(3, 1))
        # per-axis weight of corner bit β: (1 − f) for β = 0, f for β = 1 = (1 − β) + (2β − 1)·f
        bits32 = bits.t().reshape(3, 1, 8).to(f32).contiguous()
        self.register_buffer("corner_base", 1.0 - bits32)
        self.register_buffer("corner_sign", 2.0 * bits32 - 1.0)

    def _init_collision_tables(self, moves: Tensor) -> None:
        """The collision part of the fused lookahead; ``moves`` [C, P, J, 2] the D = C·P·J
        displacements from the origin pose (:func:`_collision_moves`), O obstacles.

        * ``move_xy`` [1, 2, D, 1]: the displacements d in the robot frame (the obstacle offsets
          q = R(θ)ᵀ(o − p) are rotated into it instead), dist = |d − q|;
        * ``risk_scale`` [D, 1], ``risk_offset`` [D, O]: erfc(dist·s_j − reach·s_j) =
          2·P(clearance < margin), s_j = 1/(σ_j√2) (σ after one step, σ√2 after two);
        * ``risk_mix`` [P·J·O, E]: ½·collision_cost · Σ over plants and obstacles of the column-0
          and column-j terms; the score takes the safest escape move (min over E);
        * ``near_dist2`` [1, O]: beyond it from every obstacle centre all scaled clearances
          exceed the clamp (6, erfc < 3e-17 per term): the same term for every candidate, skipped.
        """
        f32, f64 = torch.float32, torch.float64
        c, plants, j_count = moves.shape[0], moves.shape[1], moves.shape[2]
        e = j_count - 1
        obs = self.obstacles.double()  # [O, 3]: centre, radius + robot radius
        o = obs.shape[0]
        self.register_buffer("obs_centres", obs[:, :2].t().reshape(1, 2, o).to(f32))
        d_xy = moves.reshape(-1, 2)  # [D, 2], D ordered (c, p, j)
        self.register_buffer("move_xy", d_xy.t().reshape(1, 2, -1, 1).to(f32).contiguous())
        sigma = self.position_sigma
        self.collision_scale = 1.0 / (sigma * math.sqrt(2.0)) if sigma > 0 else 0.0
        col_scale = torch.full((j_count,), self.collision_scale / math.sqrt(2.0), dtype=f64)
        col_scale[0] = self.collision_scale
        scale = col_scale.repeat(c * plants).view(-1, 1)  # [D, 1]
        reach = (obs[:, 2] + self.collision_margin).reshape(1, o)
        self.register_buffer("risk_scale", scale.to(f32))
        self.register_buffer("risk_offset", (-scale * reach).to(f32))  # [D, O]
        self.register_buffer("risk_reach", reach.to(f32))
        mix = torch.zeros(plants, j_count, max(o, 1), e, dtype=f64)
        for j in range(e):
            mix[:, 0, :, j] = 1.0
            mix[:, 1 + j, :, j] = 1.0
        mix = (0.5 * self.collision_cost * mix[:, :, :o]).reshape(-1, e)
        self.register_buffer("risk_mix", mix.to(f32))
        clamp_z = 6.0
        min_scale = float(col_scale.min()) if sigma > 0 else float("inf")
        slack = clamp_z / min_scale if sigma > 0 else 0.0
        longest = float(d_xy.norm(dim=1).max())
        near = reach + longest + slack + 1e-3
        self.register_buffer("near_dist2", (near * near).to(f32))
        self.register_buffer("swap_sign", torch.tensor([1.0, -1.0], dtype=f32).view(1, 2, 1))

    # ----------------------------------------------------------------- nearest cell
    def nearest_indices(self, error: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Nearest node on each axis for errors [B, 3] (outside the grid: the edge node)."""
        ix = torch.searchsorted(self.x_mid, error[:, 0].contiguous())
        iy = torch.searchsorted(self.y_mid, error[:, 1].contiguous())
        e = torch.searchsorted(self.theta_mid, error[:, 2].contiguous())
        it = torch.remainder(e - 1, self.n_theta)
        return ix, iy, it

    # ----------------------------------------------------------------- lookahead
    def _axis(self, nodes: Tensor, mu: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Cell index, interpolation fraction and inside-mask of μ on a bounded axis."""
        n = nodes.size(0)
        i = torch.clamp(torch.searchsorted(nodes, mu.contiguous(), right=True) - 1, 0, n - 2)
        lo, hi = nodes[i], nodes[i + 1]
        t = torch.clamp((mu - lo) / (hi - lo), 0.0, 1.0)
        inside = (mu >= nodes[0]) & (mu <= nodes[n - 1])
        return i, t, inside

    def interpolate(self, layer: Tensor, mu: Tensor) -> Tensor:
        """Multilinear interpolation of V at errors mu [M, 3] on time layers ``layer`` [M], on the
        padded table: V inside the grid, a blend into V_lost over one edge cell, V_lost beyond.
        Corner (bx, by, bθ) has the flat index ((layer·(Nx + 2) + ix + bx)·(Ny + 2) + iy + by)·Nθ
        + iθ_{bθ}; the 8 corners are gathered at once."""
        ix, tx, inx = self._axis(self.x_pad, mu[:, 0])
        iy, ty, iny = self._axis(self.y_pad, mu[:, 1])
        two_pi = 2.0 * math.pi
        th = mu[:, 2] - two_pi * torch.floor((mu[:, 2] + math.pi) / two_pi)
        # periodic cell: ext nodes [θ_{n−1} − 2π, θ_0 … θ_{n−1}, θ_0 + 2π]
        e = torch.clamp(
            torch.searchsorted(self.theta_ext, th.contiguous(), right=True) - 1, 0, self.n_theta
        )
        t0 = self.theta_ext[e]
        tt = torch.clamp((th - t0) / (self.theta_ext[e + 1] - t0), 0.0, 1.0)
        nx, ny = self.values_pad.size(1), self.values_pad.size(2)
        bx, by, bt = self.corner_bits[:, 0], self.corner_bits[:, 1], self.corner_bits[:, 2]
        it = torch.remainder(e.unsqueeze(1) - 1 + bt, self.n_theta)
        flat = ((layer * nx + ix).unsqueeze(1) + bx) * ny + iy.unsqueeze(1) + by
        flat = flat * self.n_theta + it
        corner = self.values_pad.reshape(-1)[flat]  # [M, 8]
        fx, fy, ft = tx.unsqueeze(1), ty.unsqueeze(1), tt.unsqueeze(1)
        w = (
            torch.where(bx == 1, fx, 1.0 - fx)
            * torch.where(by == 1, fy, 1.0 - fy)
            * torch.where(bt == 1, ft, 1.0 - ft)
        )
        out = (w * corner).sum(dim=1)
        return torch.where(inx & iny, out, torch.full_like(out, self.lost_value))

    def act(self, state: Tensor, k: Tensor) -> Tensor:
        layer = torch.remainder(k, self.period)
        if not self.lookahead:
            error = self.error_state(state, k)
            ix, iy, it = self.nearest_indices(error)
            return self.actions[self.table[layer, ix, iy, it].long()]
        if self.fast:
            return self.act_fused(state, layer)
        return self.act_generic(state, layer)

    def forward(self, state: Tensor, k: Tensor) -> Tensor:
        """Checked inputs → :meth:`act`: a row of ``candidates`` or ``actions``, both inside the
        control bounds (checked at construction), so no clamp."""
        self.check_inputs(state, k)
        return self.act(state, k)

    def act_generic(self, state: Tensor, layer: Tensor) -> Tensor:
        """The lookahead on any axes (searchsorted cells; non-uniform axes), MDP plant only."""
        b, na = state.size(0), self.candidates.size(0)
        # mean next state for every candidate (plant_step_mean with per-candidate constants)
        k1 = torch.remainder(layer + 1, self.period)
        ref1 = self.reference[k1]  # [B, 3]
        heading = state[:, 2:3] + self.cand_turn
        px = state[:, 0:1] + self.cand_gain * torch.cos(heading)  # [B, C]
        py = state[:, 1:2] + self.cand_gain * torch.sin(heading)
        ex, ey = px - ref1[:, 0:1], py - ref1[:, 1:2]
        et = state[:, 2:3] + self.cand_dtheta - ref1[:, 2:3]
        mu = torch.stack([ex, ey, et], dim=2).reshape(b * na, 3)
        layers = k1.unsqueeze(1).expand(b, na).reshape(b * na)
        v = self.interpolate(layers, mu).reshape(b, na)
        score = self.cand_effort + self.gamma * v
        if self.off_grid_slope > 0:
            bx = torch.relu(self.x_pad[0] - ex) + torch.relu(ex - self.x_pad[-1])
            by = torch.relu(self.y_pad[0] - ey) + torch.relu(ey - self.y_pad[-1])
            score = score + self.off_grid_slope * (bx + by)
        if self.use_next_collision:
            dx = px.unsqueeze(2) - self.obstacles[:, 0]
            dy = py.unsqueeze(2) - self.obstacles[:, 1]
            d = torch.sqrt(dx * dx + dy * dy) - self.obstacles[:, 2]
            z = (self.collision_margin - d) / (self.position_sigma * math.sqrt(2.0))
            if self.position_sigma > 0:
                prob = 0.5 * torch.erfc(-z)
            else:
                prob = (d < self.collision_margin).to(d.dtype)
            score = score + self.collision_cost * torch.clamp(prob.sum(dim=2), max=1.0)
        return self.candidates[torch.argmin(score, dim=1)]

    def act_fused(self, state: Tensor, layer: Tensor) -> Tensor:
        """The lookahead in a few fused ops (uniform axes): :meth:`act_generic`'s argmin for the
        value part; the collision term under both plant models at p⁺ and at the safest slow
        escape move after it (module doc). Shapes (tables in :meth:`_init_fused`): next errors
        of the C candidates in cell units u⁺ [B, 3, C] (θ wrapped, clamped to the padded table);
        the 8 corners of γ·V by one ``take`` [B, C, 8] at flat indices exact in float32 (< 2²⁴
        entries); weights Π_axis (1 − β) + (2β − 1)·f. Collision: dist [B, D, O] between the D
        moves and the obstacles in the robot frame, erfc of the scaled clearances mixed by
        ``risk_mix`` into [B, C, E], minimised over E."""
        b = state.size(0)
        row = self.layer_row.index_select(0, layer)  # [B, 4, 1]
        rot = torch.cos(state.narrow(1, 2, 1) + self.quarter_turn).unsqueeze(2)  # [B, 2, 1]
        cos_t, sin_t = rot.narrow(1, 0, 1), rot.narrow(1, 1, 1)  # [B, 1, 1]
        u = torch.addcmul(row.narrow(1, 0, 3), state.unsqueeze(2), self.cell_inv) + self.step_const
        u = torch.addcmul(torch.addcmul(u, cos_t, self.step_cos), sin_t, self.step_sin)
        uxy = u.narrow(1, 0, 2)  # [B, 2, C]: beyond [0, N + 1] is beyond the padded grid
        beyond = torch.relu(uxy - self.pad_top) + torch.relu(-uxy)
        u = torch.clamp(torch.remainder(u, self.cell_period), max=self.cell_top)  # [B, 3, C]
        cell = torch.floor(u)
        frac = u - cell
        flat = (cell * self.cell_stride).sum(dim=1) + row.select(1, 3)  # [B, C]: integers
        corner = torch.take(self.values_ext, (flat.unsqueeze(2) + self.corner_off).long())
        w = torch.addcmul(self.corner_base, self.corner_sign, frac.unsqueeze(3)).prod(dim=1)
        score = (w * corner).sum(dim=2) + self.cand_effort_row  # [B, C]
        if self.off_grid_slope > 0:
            score = score + (beyond * self.off_grid_scale).sum(dim=1)
        if self.use_next_collision:
            offset = self.obs_centres - state.narrow(1, 0, 2).unsqueeze(2)  # [B, 2, O]: o − p
            if bool(((offset * offset).sum(dim=1) < self.near_dist2).any()):
                # q = R(θ)ᵀ(o − p): (c·w_x + s·w_y, c·w_y − s·w_x)
                swap = offset.flip(1) * self.swap_sign  # (w_y, −w_x)
                q = torch.addcmul(offset * cos_t, swap, sin_t)  # [B, 2, O]
                diff = self.move_xy - q.unsqueeze(2)  # [B, 2, D, O]
                dist = torch.hypot(diff.select(1, 0), diff.select(1, 1))  # [B, D, O]
                if self.collision_scale > 0:
                    # clamped: erfc of large arguments is ~0 and slow (denormals)
                    z = torch.addcmul(self.risk_offset, dist, self.risk_scale)
                    prob = torch.erfc(torch.clamp(z, max=6.0))
                else:
                    prob = 2.0 * (dist < self.risk_reach).to(dist.dtype)
                risk = torch.mm(prob.view(b * self.n_cand, -1), self.risk_mix)  # [B·C, E]
                score = score + risk.amin(dim=1).view(b, self.n_cand)
        return self.candidates.index_select(0, torch.argmin(score, dim=1))
