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
