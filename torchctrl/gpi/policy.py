"""The deployable GPI policy: a TorchScript :class:`TrackingPolicy` of kind ``"gpi-tabular"``.

At run time the module maps (state, k) to the error state e = (x − rx_k, y − ry_k,
wrap(θ − α_k)) and the time layer k mod N, then acts in one of two modes (``lookahead``,
recorded in the file's metadata):

* **nearest cell** (``lookahead=False``): the greedy action of the nearest grid node (nearest
  on every axis, non-uniform axes included, the heading axis periodic; a state outside the
  grid uses the nearest boundary node);
* **one-step lookahead** (``lookahead=True``): u = argmin_u uᵀRu + γ·Ṽ_{k+1}(μ(x, u)) over the
  action set, with μ the mean next error of the plant model the MDP was built on and Ṽ the
  multilinear interpolation of the solved values (the lost value outside the grid). The state
  part of the stage cost does not depend on u, so it drops out of the argmin; with the MDP's
  ``collision_mode="next"`` the expected next-step collision penalty (which does depend on u)
  is added for each candidate. The candidate
  controls default to the MDP's action set and may be a finer set inside the bounds.

On uniform axes (the default grid) the lookahead runs as :meth:`GpiTabularPolicy.act_fused`:
the same argmin for the value part in ~50 tensor ops (per-layer tables, θ-extended γ·V, one
``take`` for the 8 corners of all candidates), about half the single-state latency of the
generic path. Its collision term is charged under both plant models ("exact" and "euler",
because the deployed plant may differ from the MDP's) and two steps ahead:
collision_cost · [Σ_{plant, obstacle} P(clearance of p⁺ < margin) + min_escape Σ_{plant,
obstacle} P(clearance of p⁺⁺ < margin)], p⁺ ~ N(mean step, σ²I), p⁺⁺ ~ N(mean of a slow
escape move (v_min, ω ∈ {ω_min, 0, ω_max}) after p⁺, 2σ²I): a candidate is safe only if the
robot can still get away at the next step (one-step checks let the noise push a robot that
sat at the margin into an obstacle it could not turn from, an Euler step moves along the old
heading). Non-uniform axes use :meth:`GpiTabularPolicy.act_generic`
(searchsorted cells, the MDP's plant only).

The module holds its own TorchScript copy of the mean plant step (it must run without
torchctrl); ``tests/test_gpi_policy.py`` checks it against :func:`torchctrl.model.dynamics`.
"""

import math

import torch

from torchctrl.gpi.grid import Grid
from torchctrl.policies.base import TrackingPolicy
from torchctrl.scenario import Scenario

__all__ = ["GpiTabularPolicy", "plant_step_mean"]


def plant_step_mean(
    state: torch.Tensor, control: torch.Tensor, dt: float, exact: bool
) -> torch.Tensor:
    """Noise-free plant step for [..., 3] states and [..., 2] controls (broadcasting).

    ``exact``: p⁺ = p + Δ·v·sinc(ωΔ/2)·[cos, sin](θ + ωΔ/2); else Euler p⁺ = p + Δ·v·[cos, sin](θ).
    θ⁺ = θ + Δω. Mirrors :func:`torchctrl.model.dynamics` (sinc Taylor branch below 1e-4).
    """
    x = state[..., 0]
    y = state[..., 1]
    th = state[..., 2]
    v = control[..., 0]
    w = control[..., 1]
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
    nx = x + gain * torch.cos(heading)
    ny = y + gain * torch.sin(heading)
    nt = th + dt * w
    return torch.stack([nx, ny, nt], dim=-1)


class GpiTabularPolicy(TrackingPolicy):
    """Tabular GPI policy ``u[B, 2] = policy(state[B, 3] float32, k[B] int64)``.

    Buffers (float32 unless noted): ``x_nodes`` [Nx], ``y_nodes`` [Ny], ``theta_nodes`` [Nθ],
    ``x_mid``/``y_mid`` (midpoints, for the nearest node), ``theta_mid`` [Nθ + 1] (midpoints
    of the periodically extended heading nodes), ``actions`` [A, 2], ``table`` [N, Nx, Ny, Nθ]
    int16 greedy action indices, ``values`` [N, Nx, Ny, Nθ] (lookahead), ``r_diag`` [2].
    """

    lookahead: bool
    use_next_collision: bool
    collision_cost: float
    collision_margin: float
    position_sigma: float
    gamma: float
    lost_value: float
    dt: float
    exact_plant: bool
    n_theta: int
    fast: bool
    n_cand: int
    collision_scale: float

    def __init__(
        self,
        scenario: Scenario,
        grid: Grid,
        policy: torch.Tensor,
        values: torch.Tensor,
        gamma: float,
        lost_value: float,
        lookahead: bool = False,
        candidates: torch.Tensor | None = None,
        next_collision: tuple[float, float] | None = None,
    ) -> None:
        super().__init__(scenario)
        nx, ny, nt = grid.shape
        n = grid.period
        if tuple(policy.shape) != (n, grid.n_states):
            raise ValueError(
                f"policy: expected shape {(n, grid.n_states)}, got {tuple(policy.shape)}"
            )
        if tuple(values.shape) != (n, grid.n_states + 1) and tuple(values.shape) != (
            n,
            grid.n_states,
        ):
            raise ValueError(
                f"values: expected shape {(n, grid.n_states + 1)}, got {tuple(values.shape)}"
            )
        f32 = torch.float32
        xs, ys, ts = grid.x_nodes, grid.y_nodes, grid.theta_nodes
        self.register_buffer("x_nodes", xs.to(f32))
        self.register_buffer("y_nodes", ys.to(f32))
        self.register_buffer("theta_nodes", ts.to(f32))
        self.register_buffer("x_mid", (0.5 * (xs[1:] + xs[:-1])).to(f32))
        self.register_buffer("y_mid", (0.5 * (ys[1:] + ys[:-1])).to(f32))
        ext = torch.cat([ts[-1:] - 2 * math.pi, ts, ts[:1] + 2 * math.pi])
        self.register_buffer("theta_mid", (0.5 * (ext[1:] + ext[:-1])).to(f32))
        self.register_buffer("theta_ext", ext.to(f32))
        self.register_buffer("actions", grid.actions.to(f32))
        cand = (
            grid.actions if candidates is None else torch.as_tensor(candidates, dtype=torch.float64)
        )
        if cand.dim() != 2 or cand.shape[1] != 2:
            raise ValueError(f"candidates: expected [C, 2] controls, got {tuple(cand.shape)}")
        self.register_buffer("candidates", cand.to(f32))
        # per-candidate constants of the mean plant step: p⁺ = p + gain·[cos, sin](θ + turn)
        zero = torch.zeros(cand.shape[0], 3, dtype=torch.float64)
        unit = plant_step_mean(zero, cand, float(scenario.dt), scenario.plant == "exact")
        self.register_buffer("cand_gain", torch.hypot(unit[:, 0], unit[:, 1]).to(f32))
        self.register_buffer("cand_turn", torch.atan2(unit[:, 1], unit[:, 0]).to(f32))
        self.register_buffer("cand_dtheta", unit[:, 2].to(f32))
        self.register_buffer(
            "cand_effort",
            (cand * cand * torch.tensor(scenario.cost.R, dtype=torch.float64)).sum(1).to(f32),
        )
        # corner offsets of the 8-corner interpolation (x, y, θ bits)
        bits = torch.tensor([[c >> 2 & 1, c >> 1 & 1, c & 1] for c in range(8)], dtype=torch.int64)
        self.register_buffer("corner_bits", bits)
        # the MDP's expected next-step collision penalty (collision_mode="next"), if any
        obs = torch.tensor(
            [[o.x, o.y, o.radius + scenario.robot_radius] for o in scenario.obstacles], dtype=f32
        ).reshape(-1, 3)
        self.register_buffer("obstacles", obs)
        self.use_next_collision = next_collision is not None and obs.shape[0] > 0
        self.collision_cost = float(next_collision[0]) if next_collision is not None else 0.0
        self.collision_margin = float(next_collision[1]) if next_collision is not None else 0.0
        self.position_sigma = float(max(scenario.noise_std[0], scenario.noise_std[1]))
        self.register_buffer("table", policy.to(torch.int16).reshape(n, nx, ny, nt).cpu())
        self.register_buffer(
            "values", values[:, : grid.n_states].to(f32).reshape(n, nx, ny, nt).cpu()
        )
        self.register_buffer("r_diag", torch.tensor(scenario.cost.R, dtype=f32))
        self.lookahead = bool(lookahead)
        self.gamma = float(gamma)
        self.lost_value = float(lost_value)
        self.dt = float(scenario.dt)
        self.exact_plant = scenario.plant == "exact"
        self.n_theta = nt
        self._init_fused(grid, cand, scenario)

    def _init_fused(self, grid: Grid, cand: torch.Tensor, scenario: Scenario) -> None:
        """Tables of the fused lookahead (:meth:`act_fused`, uniform axes only).

        * ``step_gain``, ``step_phase`` [3, 2C, 1]: the next state under both plant models,
          x⁺ = x + gain·[cos(θ + turn), cos(θ + turn − π/2), 1 (ω·Δ)]; columns 0…C−1 are the
          MDP's plant model (used for the value), C…2C−1 the other model ("exact" ↔ "euler",
          used only for the worst-case collision check).
        * ``layer_row`` [N, 4, 1]: r_{(k+1) mod N} + the axis origins, and the flat offset of
          layer k + 1 in ``values_ext``.
        * ``values_ext``: γ·V [N, Nx, Ny, Nθ + 1] flattened, the θ axis periodically extended
          by one column, so the 8 corners of a cell are base + ``corner_off`` [8] (one gather).
        * ``axis_inv``/``axis_max``/``cell_max``/``axis_stride`` [3, 1, 1]: uniform-axis maps
          to cell units u = (μ − origin)·inv, their bounds and the flat strides.
        """
        f32 = torch.float32
        xs, ys, ts = grid.x_nodes.double(), grid.y_nodes.double(), grid.theta_nodes.double()
        nx, ny, nt = xs.numel(), ys.numel(), ts.numel()

        def uniform(nodes: torch.Tensor) -> bool:
            d = nodes[1:] - nodes[:-1]
            return bool((d - d.mean()).abs().max() <= 1e-9 * float(d.mean().abs()))

        dth = 2 * math.pi / nt
        theta_ok = nt >= 2 and bool(
            (ts - (ts[0] + dth * torch.arange(nt, dtype=torch.float64))).abs().max() < 1e-9
        )
        self.fast = uniform(xs) and uniform(ys) and theta_ok
        c = cand.shape[0]
        self.n_cand = c
        zero = torch.zeros(c, 3, dtype=torch.float64)
        exact = plant_step_mean(zero, cand, float(scenario.dt), True)
        euler = plant_step_mean(zero, cand, float(scenario.dt), False)
        own, other = (exact, euler) if scenario.plant == "exact" else (euler, exact)
        both = torch.cat([own, other], 0)  # [2C, 3]
        gain = torch.hypot(both[:, 0], both[:, 1])
        turn = torch.atan2(both[:, 1], both[:, 0])
        gains = torch.stack([gain, gain, both[:, 2]]).to(f32)
        self.register_buffer("step_gain", gains.unsqueeze(2))  # [3, 2C, 1]
        phase = torch.stack([turn, turn - 0.5 * math.pi, 0.0 * turn]).to(f32)
        self.register_buffer("step_phase", phase.unsqueeze(2))
        self.register_buffer("theta_mult", torch.tensor([1.0, 1.0, 0.0], dtype=f32).view(3, 1, 1))
        self.register_buffer("cand_effort_col", self.cand_effort.view(-1, 1).clone())
        self.register_buffer("lost_scaled", torch.tensor(self.gamma * self.lost_value, dtype=f32))
        n = self.period
        idx = torch.remainder(torch.arange(n) + 1, n)
        block = nx * ny * (nt + 1)
        ext = torch.cat([self.values, self.values[..., :1]], dim=3).contiguous()
        self.fast = self.fast and ext.numel() < 2**24  # flat indices exact in float32
        self.register_buffer("values_ext", (self.gamma * ext).reshape(-1))
        strides = torch.tensor([ny * (nt + 1), nt + 1, 1], dtype=torch.int64)
        off = (
            torch.tensor([[b >> 2 & 1, b >> 1 & 1, b & 1] for b in range(8)], dtype=torch.int64)
            @ strides
        )
        self.register_buffer("corner_off", off.to(f32))
        self.register_buffer("axis_stride", strides.reshape(3, 1, 1).to(f32))
        origin = torch.tensor([float(xs[0]), float(ys[0]), float(ts[0])], dtype=torch.float64)
        row = torch.cat(
            [
                self.reference[idx].double() + origin,
                (idx.to(torch.float64) * block).unsqueeze(1),
            ],
            dim=1,
        )
        self.register_buffer("layer_row", row.to(f32).unsqueeze(2))
        ix = (nx - 1) / float(xs[-1] - xs[0])
        iy = (ny - 1) / float(ys[-1] - ys[0])

        self.register_buffer("axis_inv", torch.tensor([ix, iy, 1.0 / dth]).to(f32).view(3, 1, 1))
        self.register_buffer(
            "axis_max", torch.tensor([nx - 1.0, ny - 1.0, float(nt)], dtype=f32).view(3, 1, 1)
        )
        self.register_buffer(
            "cell_max", torch.tensor([nx - 2.0, ny - 2.0, nt - 1.0], dtype=f32).view(3, 1, 1)
        )
        self.register_buffer("axis_zero", torch.zeros(3, 1, 1, dtype=f32))
        far = float(2**20)
        self.register_buffer(
            "axis_period", torch.tensor([far, far, float(nt)], dtype=f32).view(3, 1, 1)
        )
        # per-axis weight of corner bit β: (1 − f) for β = 0, f for β = 1 = (1 − β) + (2β − 1)·f
        bits = torch.tensor([[b >> 2 & 1, b >> 1 & 1, b & 1] for b in range(8)], dtype=f32)
        bits = bits.t().reshape(3, 1, 8).contiguous()
        self.register_buffer("corner_base", 1.0 - bits)
        self.register_buffer("corner_sign", 2.0 * bits - 1.0)
        # obstacles as [2, 1, O] centres and [1, O] inflated radii (+ margin)
        obs = self.obstacles
        self.register_buffer("obs_xy", obs[:, :2].t().reshape(2, 1, -1).contiguous())  # [2, 1, O]
        self.register_buffer("obs_reach", (obs[:, 2] + self.collision_margin).reshape(1, -1))
        sigma = self.position_sigma
        self.collision_scale = 1.0 / (sigma * math.sqrt(2.0)) if sigma > 0 else 0.0
        # two-step check: escape moves (v_min, ω ∈ {ω_min, 0, ω_max}) after each candidate,
        # with the candidate's plant model; column 0 (gain 0) is p⁺ itself
        v_min = float(scenario.control_low[0])
        esc = torch.tensor(
            [
                [v_min, float(scenario.control_low[1])],
                [v_min, 0.0],
                [v_min, float(scenario.control_high[1])],
            ],
            dtype=torch.float64,
        )
        zero_e = torch.zeros(esc.shape[0], 3, dtype=torch.float64)
        e_own = plant_step_mean(zero_e, esc, float(scenario.dt), scenario.plant == "exact")
        e_other = plant_step_mean(zero_e, esc, float(scenario.dt), scenario.plant != "exact")
        e_gain = torch.stack([torch.hypot(e[:, 0], e[:, 1]) for e in (e_own, e_other)])  # [2, E]
        e_turn = torch.stack([torch.atan2(e[:, 1], e[:, 0]) for e in (e_own, e_other)])
        half = torch.cat([torch.zeros(c, dtype=torch.long), torch.ones(c, dtype=torch.long)])
        gain2 = torch.cat([torch.zeros(2 * c, 1, dtype=torch.float64), e_gain[half]], 1)
        phase = both[:, 2:3] + torch.cat(
            [torch.zeros(2 * c, 1, dtype=torch.float64), e_turn[half]], 1
        )
        self.register_buffer("escape_gain", gain2.to(f32).unsqueeze(0))  # [1, 2C, 1 + E]
        self.register_buffer(
            "escape_phase", torch.stack([phase, phase - 0.5 * math.pi]).to(f32)
        )  # [2, 2C, 1 + E]
        self.register_buffer("obs_xy5", self.obs_xy.view(2, 1, 1, -1).clone())
        scale = torch.full((1 + esc.shape[0], 1), self.collision_scale / math.sqrt(2.0))
        scale[0] = self.collision_scale
        self.register_buffer("escape_scale", scale.to(f32))  # [1 + E, 1]
        self.register_buffer("escape_offset", (-scale * self.obs_reach.double()).to(f32))

    # ----------------------------------------------------------------- nearest cell
    def nearest_indices(
        self, error: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Nearest node on each axis for errors [B, 3] (outside the grid: the edge node)."""
        ix = torch.searchsorted(self.x_mid, error[:, 0].contiguous())
        iy = torch.searchsorted(self.y_mid, error[:, 1].contiguous())
        e = torch.searchsorted(self.theta_mid, error[:, 2].contiguous())
        it = torch.remainder(e - 1, self.n_theta)
        return ix, iy, it

    # ----------------------------------------------------------------- lookahead
    def _axis(
        self, nodes: torch.Tensor, mu: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Cell index, interpolation fraction and inside-mask of μ on a bounded axis."""
        n = nodes.size(0)
        i = torch.clamp(torch.searchsorted(nodes, mu.contiguous(), right=True) - 1, 0, n - 2)
        lo = nodes[i]
        hi = nodes[i + 1]
        t = torch.clamp((mu - lo) / (hi - lo), 0.0, 1.0)
        inside = (mu >= nodes[0]) & (mu <= nodes[n - 1])
        return i, t, inside

    def interpolate(self, layer: torch.Tensor, mu: torch.Tensor) -> torch.Tensor:
        """Multilinear interpolation of V at errors mu [M, 3] on time layers ``layer`` [M].

        The 8 corners are gathered at once: flat index of corner (bx, by, bθ) =
        ((layer·Nx + ix + bx)·Ny + iy + by)·Nθ + iθ_{bθ}; outside the position grid: V_lost.
        """
        ix, tx, inx = self._axis(self.x_nodes, mu[:, 0])
        iy, ty, iny = self._axis(self.y_nodes, mu[:, 1])
        two_pi = 2.0 * math.pi
        th = mu[:, 2] - two_pi * torch.floor((mu[:, 2] + math.pi) / two_pi)
        # periodic cell: ext nodes [θ_{n−1} − 2π, θ_0 … θ_{n−1}, θ_0 + 2π]
        e = torch.clamp(
            torch.searchsorted(self.theta_ext, th.contiguous(), right=True) - 1, 0, self.n_theta
        )
        t0 = self.theta_ext[e]
        tt = torch.clamp((th - t0) / (self.theta_ext[e + 1] - t0), 0.0, 1.0)
        nx = self.values.size(1)
        ny = self.values.size(2)
        bx = self.corner_bits[:, 0]
        by = self.corner_bits[:, 1]
        bt = self.corner_bits[:, 2]
        it = torch.remainder(e.unsqueeze(1) - 1 + bt, self.n_theta)
        flat = ((layer * nx + ix).unsqueeze(1) + bx) * ny + iy.unsqueeze(1) + by
        flat = flat * self.n_theta + it
        corner = self.values.view(-1)[flat]  # [M, 8]
        fx = tx.unsqueeze(1)
        fy = ty.unsqueeze(1)
        ft = tt.unsqueeze(1)
        w = (
            torch.where(bx == 1, fx, 1.0 - fx)
            * torch.where(by == 1, fy, 1.0 - fy)
            * torch.where(bt == 1, ft, 1.0 - ft)
        )
        out = (w * corner).sum(dim=1)
        return torch.where(inx & iny, out, torch.full_like(out, self.lost_value))

    def act(self, state: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        layer = torch.remainder(k, self.period)
        if not self.lookahead:
            error = self.error_state(state, k)
            ix, iy, it = self.nearest_indices(error)
            a = self.table[layer, ix, iy, it].long()
            return self.actions[a]
        if self.fast:
            return self.act_fused(state, layer)
        return self.act_generic(state, layer)

    def act_generic(self, state: torch.Tensor, layer: torch.Tensor) -> torch.Tensor:
        """The lookahead on any axes (searchsorted cells; non-uniform axes), MDP plant only."""
        b = state.size(0)
        na = self.candidates.size(0)
        # mean next state for every candidate (plant_step_mean with per-candidate constants)
        k1 = torch.remainder(layer + 1, self.period)
        ref1 = self.reference[k1]  # [B, 3]
        heading = state[:, 2:3] + self.cand_turn
        px = state[:, 0:1] + self.cand_gain * torch.cos(heading)  # [B, C]
        py = state[:, 1:2] + self.cand_gain * torch.sin(heading)
        ex = px - ref1[:, 0:1]
        ey = py - ref1[:, 1:2]
        et = state[:, 2:3] + self.cand_dtheta - ref1[:, 2:3]
        mu = torch.stack([ex, ey, et], dim=2).reshape(b * na, 3)
        layers = k1.unsqueeze(1).expand(b, na).reshape(b * na)
        v = self.interpolate(layers, mu).reshape(b, na)
        score = self.cand_effort + self.gamma * v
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
        a = torch.argmin(score, dim=1)
        return self.candidates[a]

    def act_fused(self, state: torch.Tensor, layer: torch.Tensor) -> torch.Tensor:
        """The lookahead in a few fused ops (uniform axes): the same argmin as
        :meth:`act_generic` for the value part; the collision term is charged under both plant
        models (the MDP's and the other one: the deployed plant may be either) at p⁺ and at
        the safest slow escape move after it (see the module docstring).

        Shapes: B states, C candidates, O obstacles. x⁺ = x + g ⊙ cos(θ·m + φ) [B, 3, 2C]
        (rows x, y, θ; ``step_gain``, ``step_phase`` [3, 2C], m = (1, 1, 0)); next errors in
        cell units u = (x⁺ − r_{k+1} − origin)·inv [B, 3, C], wrapped on θ by
        u − P·floor(u/P) (P = Nθ; P = 2²⁰ on x, y, which maps u < 0 far outside); the 8
        corner values of γ·V are one ``take`` [B, C, 8] at flat indices computed exactly in
        float32 (the table has < 2²⁴ entries); multilinear weights Π_axis (1 − f) + bit·(2f − 1).
        """
        c = self.n_cand
        b = state.size(0)
        row = self.layer_row.index_select(0, layer)  # [B, 4, 1]: r_{k+1} + origin, offset
        th = state.select(1, 2).view(b, 1, 1, 1)
        arg = torch.addcmul(self.step_phase, th, self.theta_mult)
        nxt = torch.addcmul(state.view(b, 3, 1, 1), self.step_gain, torch.cos(arg))
        u = (nxt.narrow(2, 0, c) - row.narrow(1, 0, 3).unsqueeze(3)) * self.axis_inv  # [B, 3, C, 1]
        u = torch.remainder(u, self.axis_period)  # θ wrapped; x, y < 0 sent far outside
        uc = torch.clamp(u, min=self.axis_zero, max=self.axis_max)
        inside = (uc == u).all(dim=1)  # [B, C, 1]
        cell = torch.clamp(torch.floor(uc), max=self.cell_max)
        frac = uc - cell
        flat = (cell * self.axis_stride).sum(dim=1) + row.narrow(1, 3, 1)  # [B, C, 1], integers
        corner = torch.take(self.values_ext, (flat + self.corner_off).long())  # [B, C, 8]
        w = torch.addcmul(self.corner_base, self.corner_sign, frac).prod(dim=1)  # [B, C, 8]
        v = torch.where(inside, (w * corner).sum(dim=2, keepdim=True), self.lost_scaled)
        score = v + self.cand_effort_col  # [B, C, 1]
        if self.use_next_collision:
            # p⁺ (column 0) and the two-step positions p⁺⁺_e of the escape moves e (v_min,
            # ω_e) after it, same plant: [B, 2, 2C, 1 + E]
            pos = torch.addcmul(
                nxt.narrow(1, 0, 2), self.escape_gain, torch.cos(th + self.escape_phase)
            )
            diff = pos.unsqueeze(4) - self.obs_xy5  # [B, 2, 2C, 1 + E, O]
            dist = torch.hypot(diff.select(1, 0), diff.select(1, 1))  # [B, 2C, 1 + E, O]
            if self.collision_scale > 0:
                # 2·P(clearance < margin): σ after one step, σ√2 after two
                prob = torch.erfc(torch.addcmul(self.escape_offset, dist, self.escape_scale))
            else:
                prob = 2.0 * (dist < self.obs_reach).to(dist.dtype)
            # Σ over plants and obstacles: [B, C, 1 + E]
            prob = prob.view(b, 2, c, prob.size(2), prob.size(3)).sum(dim=(1, 4))
            risk = prob.narrow(2, 0, 1) + prob.narrow(2, 1, prob.size(2) - 1).amin(
                2, keepdim=True
            )  # [B, C, 1]
            score = torch.add(score, risk, alpha=0.5 * self.collision_cost)
        return self.candidates.index_select(0, torch.argmin(score.view(b, c), dim=1))
