"""GPI: grid, transition model, solvers against a dense NumPy value iteration, checkpoints."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from tests.conftest import GPI_PERIOD, GPI_TINY_GRID, gpi_tiny_model, gpi_tiny_scenario
from torchctrl.gpi import (
    CheckpointMismatch,
    Grid,
    GridConfig,
    MDPConfig,
    SolverConfig,
    axis_weights,
    bellman_residual,
    build_transitions,
    check_compatible,
    graded_nodes,
    load_checkpoint,
    save_checkpoint,
    solve,
)
from torchctrl.gpi.grid import auto_xy_range, auto_xy_ranges, planned_error_reach
from torchctrl.gpi.train import GpiConfig, lookahead_margin, make_policy
from torchctrl.gpi.transitions import (
    drift_steps,
    mdp_margin,
    position_windows,
    separable_means,
)
from torchctrl.model import error_dynamics, reference_state, stage_cost
from torchctrl.scenario import ConfigError, LissajousReference, Obstacle, preset


# --------------------------------------------------------------------------- axis weights
def test_axis_weights_sum_to_one_and_reduce_to_interpolation():
    nodes = torch.linspace(-3, 3, 29, dtype=torch.float64)
    mu = torch.linspace(-3.5, 3.5, 1001, dtype=torch.float64)
    for sigma in (0.0, 1e-6, 0.04, 0.5, 5.0):
        idx, w, lost = axis_weights(mu, nodes, sigma, 2, periodic=False)
        assert torch.all(w >= 0) and torch.all(lost >= 0)
        assert torch.allclose(w.sum(1) + lost, torch.ones_like(mu), atol=1e-12)
    # σ = 0: exactly linear interpolation inside, all mass lost outside
    idx, w, lost = axis_weights(mu, nodes, 0.0, 2, periodic=False)
    recon = (nodes[idx] * w).sum(1)
    inside = (mu >= -3) & (mu <= 3)
    assert torch.allclose(recon[inside], mu[inside], atol=1e-12)
    assert torch.all(lost[~inside] == 1.0) and torch.all(lost[inside] == 0.0)


def test_axis_weights_small_noise_never_degrades_to_nearest_point():
    # heading: σ = 0.004 on 0.31 rad bins; the report's Gaussian weights underflowed here
    nodes = -math.pi + 2 * math.pi * torch.arange(20, dtype=torch.float64) / 20
    mu = torch.tensor([0.1, 1.0, -2.0, 3.1], dtype=torch.float64)
    idx, w, _ = axis_weights(mu, nodes, 0.004, 2, periodic=True)
    assert torch.all(w.min(dim=1).values > 0.05)  # two real neighbours, as interpolation says
    # the mean is preserved (interpolation of the mean, unwrapped around μ)
    pos = nodes[idx]
    pos = torch.where(pos - mu.unsqueeze(1) > math.pi, pos - 2 * math.pi, pos)
    pos = torch.where(pos - mu.unsqueeze(1) < -math.pi, pos + 2 * math.pi, pos)
    assert torch.allclose((pos * w).sum(1), mu, atol=1e-6)


def test_axis_weights_noise_spreads_mass_and_wraps():
    nodes = -math.pi + 2 * math.pi * torch.arange(8, dtype=torch.float64) / 8
    at_node = nodes[3:4].clone()
    _, w0, _ = axis_weights(at_node, nodes, 0.0, 2, periodic=True)
    _, w1, _ = axis_weights(at_node, nodes, 0.3, 2, periodic=True)
    assert w0.max() == pytest.approx(1.0)
    assert w1.max() < 0.9  # noise moves mass to the neighbour
    idx, w, lost = axis_weights(torch.tensor([math.pi - 1e-3]), nodes, 0.01, 2, periodic=True)
    assert set(idx.flatten().tolist()) == {7, 0} and float(lost) == 0.0  # ±π wraps, no duplicate


def test_graded_and_explicit_axes():
    nodes = graded_nodes(-3, 3, 29, 2.0)
    steps = np.diff(nodes)
    assert nodes[0] == -3 and nodes[-1] == 3 and steps[14] < steps[0] / 2
    sc = preset("seed")
    g = Grid(GridConfig(x_nodes=(-3, -1, -0.3, 0, 0.3, 1, 3), y_points=5, theta_bins=6), sc)
    assert g.shape == (7, 5, 6)
    with pytest.raises(ConfigError, match="grid.x_nodes"):
        GridConfig(x_nodes=(0.0, -1.0, 2.0))
    with pytest.raises(ConfigError, match="grid.theta_nodes"):
        GridConfig(theta_nodes=(-math.pi, 0.0, math.pi))


# --------------------------------------------------------------------------- the MDP
def test_separable_means_equal_full_error_dynamics():
    sc = gpi_tiny_scenario()
    grid = Grid(GPI_TINY_GRID, sc)
    for plant in ("exact", "euler"):
        sc_p = sc.replace(plant=plant)
        for k in (0, GPI_PERIOD - 1):
            mx, my, mt = separable_means(sc_p, grid, k, torch.device("cpu"))
            e = grid.states()
            s, a = e.shape[0], grid.n_actions
            ee = e.repeat_interleave(a, 0)
            uu = grid.actions.repeat(s, 1)
            ref = reference_state(sc_p, torch.tensor([k, k + 1]))
            full = error_dynamics(
                ee, uu, ref[0].expand_as(ee), ref[1].expand_as(ee), sc_p.dt, plant
            )
            nx, ny, nt = grid.shape
            full = full.view(nx, ny, nt, a, 3)
            assert torch.allclose(
                full[..., 0], mx.view(nx, 1, nt, a).expand(nx, ny, nt, a), atol=1e-12
            )
            assert torch.allclose(
                full[..., 1], my.view(1, ny, nt, a).expand(nx, ny, nt, a), atol=1e-12
            )
            assert torch.allclose(
                full[..., 2], mt.view(1, 1, nt, a).expand(nx, ny, nt, a), atol=1e-12
            )


def test_rows_sum_to_one_and_lost_column():
    model = gpi_tiny_model()
    s = model.grid.n_states
    for k in range(GPI_PERIOD):
        dense = model.dense_layer(k)
        assert dense.shape == (s * model.grid.n_actions, s + 1)
        assert torch.all(dense >= 0)
        assert torch.allclose(
            dense.sum(1), torch.ones(dense.shape[0], dtype=torch.float64), atol=1e-6
        )
    # some mass is lost from the edge of this small grid, none from its centre
    lost = torch.cat([model.dense_layer(k)[:, s] for k in range(GPI_PERIOD)])
    assert float(lost.max()) > 0.5 and float(lost.min()) == 0.0
    # the global matrix has rows (k, e, u) and columns (k + 1, e') + lost
    g = model.global_csr().to_dense()
    assert g.shape == (GPI_PERIOD * s * model.grid.n_actions, GPI_PERIOD * s + 1)
    assert torch.allclose(g.sum(1).double(), torch.ones(g.shape[0], dtype=torch.float64), atol=1e-6)
    block = g[: s * model.grid.n_actions, s : 2 * s]  # layer 0 → layer 1
    assert torch.allclose(block, model.dense_layer(0)[:, :s].float())


def _deterministic_interp(model, k):
    """Independent NumPy construction of the σ = 0 model: trilinear weights of the mean."""
    sc, grid = model.scenario, model.grid
    e = grid.states().numpy()
    a = grid.n_actions
    ee = np.repeat(e, a, axis=0)
    uu = np.tile(grid.actions.numpy(), (e.shape[0], 1))
    ref = reference_state(sc, np.array([k, k + 1]))
    mu = error_dynamics(ee, uu, ref[0], ref[1], sc.dt, sc.plant)
    xs, ys, ts = (t.numpy() for t in (grid.x_nodes, grid.y_nodes, grid.theta_nodes))
    nx, ny, nt = grid.shape
    out = np.zeros((ee.shape[0], grid.n_states + 1))

    def lin(v, nodes):
        if v < nodes[0] or v > nodes[-1]:
            return None
        i = min(np.searchsorted(nodes, v, side="right") - 1, len(nodes) - 2)
        t = (v - nodes[i]) / (nodes[i + 1] - nodes[i])
        return [(i, 1 - t), (i + 1, t)]

    for r in range(ee.shape[0]):
        wx, wy = lin(mu[r, 0], xs), lin(mu[r, 1], ys)
        th = (mu[r, 2] - ts[0]) % (2 * np.pi)
        j = int(th // (2 * np.pi / nt))
        t = (th - j * 2 * np.pi / nt) / (2 * np.pi / nt)
        wt = [(j % nt, 1 - t), ((j + 1) % nt, t)]
        if wx is None or wy is None:
            out[r, -1] = 1.0
            continue
        for ix, px in wx:
            for iy, py in wy:
                for it, pt in wt:
                    out[r, (ix * ny + iy) * nt + it] += px * py * pt
    return out


def test_zero_noise_is_the_deterministic_model():
    model = gpi_tiny_model(noise=(0.0, 0.0, 0.0))
    near = gpi_tiny_model(noise=(1e-9, 1e-9, 1e-9))
    for k in range(GPI_PERIOD):
        expected = _deterministic_interp(model, k)
        assert np.allclose(model.dense_layer(k).numpy(), expected, atol=1e-6)
        assert torch.allclose(near.dense_layer(k), model.dense_layer(k), atol=1e-6)


def test_noise_changes_the_values():
    cfg = SolverConfig(tol=1e-6, precision="float64", gamma=0.9)
    v0 = solve(gpi_tiny_model(noise=(0.0, 0.0, 0.0)), cfg).values
    v1 = solve(gpi_tiny_model(), cfg).values
    v2 = solve(gpi_tiny_model(noise=(0.3, 0.3, 0.2)), cfg).values
    assert float((v1 - v0).abs().max()) > 1e-3
    assert float((v2 - v1).abs().max()) > 1.0


def test_stage_cost_and_collision_penalty():
    mdp = MDPConfig(collision_mode="node", collision_cost=1000.0, collision_margin=0.1)
    model = gpi_tiny_model(mdp=mdp)
    sc, grid = model.scenario, model.grid
    e = grid.states()
    a = grid.n_actions
    for k in range(GPI_PERIOD):
        ref = reference_state(sc, torch.tensor(float(k)))
        base = stage_cost(e.repeat_interleave(a, 0), grid.actions.repeat(e.shape[0], 1), sc.cost)
        px = (e[:, 0] + ref[0]).repeat_interleave(a)
        py = (e[:, 1] + ref[1]).repeat_interleave(a)
        clear = (
            torch.stack(
                [torch.hypot(px - o.x, py - o.y) - o.radius - sc.robot_radius for o in sc.obstacles]
            )
            .min(0)
            .values
        )
        expected = base + torch.where(clear < 0.1, 1000.0, 0.0)
        assert torch.allclose(model.cost[k].double(), expected, rtol=1e-6, atol=1e-4)
    assert float(model.cost.max()) > 1000.0  # the tiny grid does reach an obstacle


def test_expected_next_step_collision_penalty():
    mdp = MDPConfig(collision_mode="next", collision_cost=1000.0, collision_margin=0.05)
    model = gpi_tiny_model(mdp=mdp)
    sc, grid = model.scenario, model.grid
    e = grid.states()
    a = grid.n_actions
    ee, uu = e.repeat_interleave(a, 0), grid.actions.repeat(e.shape[0], 1)
    for k in range(GPI_PERIOD):
        ref = reference_state(sc, torch.tensor([k, (k + 1) % GPI_PERIOD]))
        mu = error_dynamics(ee, uu, ref[0].expand_as(ee), ref[1].expand_as(ee), sc.dt, sc.plant)
        px, py = mu[:, 0] + ref[1, 0], mu[:, 1] + ref[1, 1]
        prob = torch.zeros_like(px)
        for o in sc.obstacles:
            d = torch.hypot(px - o.x, py - o.y) - o.radius - sc.robot_radius
            prob += 0.5 * torch.erfc(-(0.05 - d) / 0.04 / math.sqrt(2))
        expected = stage_cost(ee, uu, sc.cost) + 1000.0 * prob.clamp(max=1.0)
        assert torch.allclose(model.cost[k].double(), expected, rtol=1e-6, atol=1e-3)


def test_derived_mdp_margin_adds_half_a_cell_in_the_built_costs():
    # the tiny MDP built with the derived margin equals the one built with that margin given
    # explicitly, and the cell term moves the costs (the tiny grid's cells are 1 m)
    derived = gpi_tiny_model(mdp=MDPConfig(cell_margin=True))
    sc, grid = derived.scenario, derived.grid
    h = max(float(grid.x_nodes.diff().max()), float(grid.y_nodes.diff().max()))
    given = gpi_tiny_model(mdp=MDPConfig(collision_margin=1.5 * 0.04 + h / 2))
    flat = gpi_tiny_model()
    assert mdp_margin(sc, MDPConfig(cell_margin=True), grid) == pytest.approx(1.5 * 0.04 + h / 2)
    assert torch.equal(derived.cost, given.cost)
    assert float((derived.cost - flat.cost).min()) >= 0.0
    assert float((derived.cost - flat.cost).max()) > 100.0


# --------------------------------------------------------------------------- solvers
def dense_value_iteration(model, gamma, tol=1e-12, max_iter=100000):
    """Independent dense NumPy value iteration on the same P (float32 widened) and L."""
    n, s, a = model.grid.period, model.grid.n_states, model.grid.n_actions
    P = [model.dense_layer(k).numpy() for k in range(n)]
    L = model.cost.double().numpy().reshape(n, s, a)
    v_lost = model.lost_value(gamma)
    V = np.zeros((n, s))
    for _ in range(max_iter):
        ext = np.concatenate([V, np.full((n, 1), v_lost)], axis=1)
        Q = np.stack([L[k] + gamma * (P[k] @ ext[(k + 1) % n]).reshape(s, a) for k in range(n)])
        new = Q.min(axis=2)
        if np.abs(new - V).max() < tol:
            return new, Q
        V = new
    raise AssertionError("dense value iteration did not converge")


@pytest.mark.parametrize(
    "cfg",
    [
        SolverConfig(method="vi", gamma=0.9, tol=1e-9, precision="float64"),
        SolverConfig(method="gpi", gamma=0.9, tol=1e-9, precision="float64", eval_sweeps=3),
        SolverConfig(method="pi", gamma=0.9, tol=1e-9, precision="float64", pi_eval_tol=1e-10),
        SolverConfig(method="gpi", gamma=0.9, tol=1e-9, precision="float64", gauss_seidel=False),
        SolverConfig(method="gpi", gamma=0.9, tol=1e-7, precision="mixed"),
    ],
    ids=["vi", "gpi", "pi", "gpi-jacobi", "gpi-mixed"],
)
def test_solvers_match_dense_numpy_value_iteration(cfg):
    model = gpi_tiny_model()
    v_ref, q_ref = dense_value_iteration(model, cfg.gamma)
    res = solve(model, cfg)
    assert res.converged
    s = model.grid.n_states
    assert np.abs(res.values[:, :s].numpy() - v_ref).max() < 1e-6
    # greedy policies agree (up to actions tied within 1e-6 in the reference Q)
    pol = res.policy.numpy()
    chosen = np.take_along_axis(q_ref, pol[..., None], axis=2)[..., 0]
    assert np.abs(chosen - q_ref.min(axis=2)).max() < 1e-6
    srt = np.sort(q_ref, axis=2)
    clear = (srt[..., 1] - srt[..., 0]) > 1e-6
    assert np.array_equal(pol[clear], q_ref.argmin(axis=2)[clear])
    assert bellman_residual(model, res.values, cfg.gamma) <= max(cfg.tol, 1e-6)


def test_default_precision_meets_tolerance_in_float64():
    model = gpi_tiny_model()
    res = solve(model, SolverConfig(tol=1e-3))
    assert res.converged and res.residual <= 1e-3
    assert bellman_residual(model, res.values, 0.95) <= 1e-3
    kinds = [h.kind for h in res.history]
    assert kinds[-1] == "improve64" and "eval" in kinds


def test_iteration_cap_is_a_guard_not_the_stop_rule():
    model = gpi_tiny_model()
    res = solve(model, SolverConfig(method="vi", max_sweeps=1))
    assert not res.converged and res.improvements == 1


def test_solver_config_validation():
    with pytest.raises(ConfigError, match="solver.gamma"):
        SolverConfig(gamma=1.0)
    with pytest.raises(ConfigError, match="solver.method"):
        SolverConfig(method="dp")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="solver.tol"):
        SolverConfig(tol=0.0, rel_tol=0.0)
    with pytest.raises(ConfigError, match="mdp.window"):
        MDPConfig(window=(1, 2, 2))


def test_wider_window_stays_a_distribution():
    model = gpi_tiny_model(noise=(0.5, 0.5, 0.3), mdp=MDPConfig(window=(3, 3, 3)))
    assert model.stats["row_width"] == 28
    dense = model.dense_layer(1)
    assert torch.allclose(dense.sum(1), torch.ones(dense.shape[0], dtype=torch.float64), atol=1e-6)


# --------------------------------------------------------------------------- any scenario
def _scenario_60(obstacles):
    """A Lissajous with a 60-step period (x: one cycle, y: two) and the given obstacles."""
    a = 2 * math.pi / (60 * 0.5)
    ref = LissajousReference(frequency=(a, 2 * a), period_steps=60, amplitude=(1.5, 1.0))
    return preset("seed").replace(reference=ref, obstacles=tuple(obstacles), name="p60")


@pytest.mark.parametrize("plant", ["exact", "euler"])
@pytest.mark.parametrize(
    "obstacles",
    [(), (Obstacle(0.0, 1.0, 0.3), Obstacle(-1.5, 0.0, 0.4), Obstacle(0.6, -0.8, 0.25))],
    ids=["no-obstacles", "three-obstacles"],
)
def test_tiny_mdp_on_any_scenario_matches_dense_value_iteration(obstacles, plant):
    sc = _scenario_60(obstacles).replace(plant=plant)
    grid = Grid(GPI_TINY_GRID, sc)
    model = build_transitions(sc, grid, MDPConfig(collision_mode="next"))
    assert len(model.layers) == 60 and grid.period == 60
    dense = model.dense_layer(59)  # the last layer goes to layer 0 (k mod 60)
    assert torch.allclose(dense.sum(1), torch.ones(dense.shape[0], dtype=torch.float64), atol=1e-6)
    states, a = grid.states(), grid.n_actions
    base = stage_cost(
        states.repeat_interleave(a, 0), grid.actions.repeat(states.shape[0], 1), sc.cost
    )
    if not obstacles:  # no collision term at all: the cost is the stage cost
        assert torch.allclose(model.cost.double(), base.expand(60, -1), rtol=1e-6, atol=1e-4)
    else:  # the penalty is charged somewhere in every obstacle's neighbourhood
        assert float((model.cost.double() - base).max()) > 100.0
    cfg = SolverConfig(gamma=0.9, tol=1e-9, precision="float64")
    res = solve(model, cfg)
    v_ref, _ = dense_value_iteration(model, cfg.gamma)
    assert res.converged
    assert np.abs(res.values[:, : grid.n_states].numpy() - v_ref).max() < 1e-6
    for lookahead in (False, True):
        policy = torch.jit.script(make_policy(model, res, 0.9, lookahead, (3, 3), 0.08))
        ref = torch.tensor(sc.reference_table(), dtype=torch.float32)
        k = torch.arange(0, 120, 7)
        u = policy(ref[k % 60] + 0.1, k)
        assert u.shape == (k.numel(), 2) and bool(torch.isfinite(u).all())
        low, high = torch.tensor(sc.control_low), torch.tensor(sc.control_high)
        assert bool(((u >= low - 1e-6) & (u <= high + 1e-6)).all())


def test_derived_margins_and_range_grow_with_the_noise():
    seed = preset("seed")
    noisy = seed.replace(noise_std=(0.08, 0.08, 0.008))
    # at σ = 0.04 m: 1.5σ, plus half the largest node spacing h with cell_margin, and 2σ
    fixed = Grid(GridConfig(xy_range=1.25), seed)  # 29 nodes on ±1.25 m: h = 2.5 / 28
    cell = MDPConfig(cell_margin=True)
    assert mdp_margin(seed, MDPConfig(), fixed) == pytest.approx(0.06)
    assert mdp_margin(seed, cell, fixed) == pytest.approx(0.06 + 1.25 / 28)
    assert lookahead_margin(GpiConfig(), seed) == pytest.approx(0.08)
    assert mdp_margin(noisy, MDPConfig(), fixed) == pytest.approx(0.12)
    assert mdp_margin(noisy, cell, fixed) == pytest.approx(0.12 + 1.25 / 28)
    assert lookahead_margin(GpiConfig(), noisy) == pytest.approx(0.16)
    # the coarser axis sets h: 15 y nodes on ±1.25 m
    coarse_y = Grid(GridConfig(xy_range=1.25, y_points=15), seed)
    assert mdp_margin(seed, cell, coarse_y) == pytest.approx(0.06 + 1.25 / 14)
    # the pipeline's GPI turns it on
    from torchctrl.pipeline.config import pipeline_gpi_config

    assert pipeline_gpi_config().mdp.cell_margin and not GpiConfig().mdp.cell_margin
    from torchctrl.pipeline.config import PipelineConfig

    assert PipelineConfig().gpi_settings().mdp.cell_margin
    assert not PipelineConfig(quick=True).gpi_settings().mdp.cell_margin
    # explicit values override the derivation
    assert mdp_margin(noisy, MDPConfig(collision_margin=0.05), fixed) == 0.05
    assert lookahead_margin(GpiConfig(lookahead_margin=0.1), noisy) == 0.1
    # auto range: keep-out radius 0.8 + turn drift + 3σ, one guard cell; grows with σ by 3Δσ
    r, r2 = auto_xy_range(seed, 29), auto_xy_range(noisy, 29)
    assert 0.8 + 3 * 0.04 < r < 1.5
    assert r2 - r == pytest.approx(3 * 0.04 * 28 / 26)
    grid = Grid(GridConfig(xy_range="auto"), seed)
    assert float(grid.x_nodes[-1]) == pytest.approx(r) and float(grid.y_nodes[0]) == -r
    assert float(Grid(GridConfig(xy_range=1.25), seed).x_nodes[0]) == -1.25
    # no obstacle the reference enters: the initial error dominates
    assert auto_xy_range(seed.replace(obstacles=()), 29) < r
    with pytest.raises(ConfigError, match="grid.planned_range"):
        GridConfig(planned_range="yes")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="grid.xy_range"):
        GridConfig(xy_range=-1.0)
    with pytest.raises(ConfigError, match="grid.xy_range"):
        GridConfig(xy_range="wide")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="mdp.margin_sigmas"):
        MDPConfig(margin_sigmas=-1.0)
    with pytest.raises(ConfigError, match="mdp.cell_margin"):
        MDPConfig(cell_margin="yes")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="mdp.drift_margin"):
        MDPConfig(drift_margin=1)  # type: ignore[arg-type]


def test_drift_margin_covers_the_noise_the_slowest_motion_cannot_outrun():
    seed = preset("seed")  # σ_p = 0.04 ≤ v_min·Δ = 0.05 m: n* = 1, the margin is unchanged
    fixed = Grid(GridConfig(xy_range=1.25), seed)
    drift = MDPConfig(drift_margin=True)
    assert drift_steps(seed) == 1.0
    assert mdp_margin(seed, drift, fixed) == mdp_margin(seed, MDPConfig(), fixed)
    # σ_p = 0.08: n* = (0.08 / 0.05)² = 2.56 steps, z·σ_p·√n* = 1.5·0.08·1.6
    noisy = seed.replace(noise_std=(0.08, 0.08, 0.008))
    assert drift_steps(noisy) == pytest.approx(2.56)
    assert mdp_margin(noisy, drift, fixed) == pytest.approx(1.5 * 0.08 * 1.6)
    both = MDPConfig(drift_margin=True, cell_margin=True)
    assert mdp_margin(noisy, both, fixed) == pytest.approx(1.5 * 0.08 * 1.6 + 1.25 / 28)
    # capped at a half turn, ⌊π / (1·0.5)⌋ = 6 steps; v_min = 0 takes the cap
    assert drift_steps(seed.replace(noise_std=(0.5, 0.5, 0.01))) == 6.0
    assert drift_steps(seed.replace(v_bounds=(0.0, 1.0))) == 6.0
    assert mdp_margin(noisy, MDPConfig(drift_margin=True, collision_margin=0.05), fixed) == 0.05
    # the full pipeline turns it on; the quick grid and GpiConfig() leave it off
    from torchctrl.pipeline.config import PipelineConfig

    assert PipelineConfig().gpi_settings().mdp.drift_margin and not GpiConfig().mdp.drift_margin
    assert not PipelineConfig(quick=True).gpi_settings().mdp.drift_margin


def test_noise_window_spans_the_noise_where_it_is_wider_than_half_a_cell():
    seed = preset("seed")
    grid = Grid(GridConfig(xy_range=1.25), seed)  # h = 2.5 / 28 = 0.089 m
    widen = MDPConfig(noise_window=True)
    # 2σ = 0.08 ≤ h: unchanged; 2σ = 0.16 > h: 3 nodes on both position axes, not on θ
    assert position_windows(seed, widen, grid) == (2, 2, 2)
    noisy = seed.replace(noise_std=(0.08, 0.05, 0.008))
    assert position_windows(noisy, widen, grid) == (3, 3, 2)
    assert position_windows(noisy, MDPConfig(), grid) == (2, 2, 2)
    # capped at 3 nodes (memory) but never below an explicit window
    very = seed.replace(noise_std=(0.3, 0.3, 0.01))
    assert position_windows(very, widen, grid) == (3, 3, 2)
    assert position_windows(very, MDPConfig(window=(4, 2, 3), noise_window=True), grid) == (4, 3, 3)
    # the built MDP uses it: 3·3·2 corners + the lost column per row
    model = gpi_tiny_model(noise=(0.6, 0.6, 0.004), mdp=widen)  # the tiny grid's cells are 1 m
    assert model.config.window == (3, 3, 2) and model.stats["row_width"] == 19
    sums = [float(layer.to_dense().sum(1).sub(1).abs().max()) for layer in model.layers]
    assert max(sums) < 1e-5
    # why: two nodes clip the noise onto the cell; three keep more of its spread
    nodes = torch.arange(-5.0, 6.0, dtype=torch.float64)
    means = torch.linspace(0.0, 1.0, 21, dtype=torch.float64)

    def spread(window: int) -> float:
        idx, w, _ = axis_weights(means, nodes, 0.8, window, False)
        y = nodes[idx]
        centre = (w * y).sum(1, keepdim=True)
        return float((w * (y - centre) ** 2).sum(1).mean())

    assert spread(2) < 0.3 < spread(3) < spread(10)
    # the full pipeline turns it on; the quick grid and GpiConfig() leave it off
    from torchctrl.pipeline.config import PipelineConfig

    assert PipelineConfig().gpi_settings().mdp.noise_window and not GpiConfig().mdp.noise_window
    assert not PipelineConfig(quick=True).gpi_settings().mdp.noise_window
    with pytest.raises(ConfigError, match="mdp.noise_window"):
        MDPConfig(noise_window="on")  # type: ignore[arg-type]


def test_planned_range_holds_the_noise_free_cec_where_the_way_round_is_long():
    from torchctrl.random_scenario import random_scenario

    # seed: the CEC's noise-free loop stays well inside the geometric range, which is kept
    seed = preset("seed")
    r = auto_xy_range(seed, 29)
    assert max(planned_error_reach(seed)) + 3 * seed.position_sigma < r
    assert auto_xy_ranges(seed, 29, planned=True) == (r, r)
    # random-8: four obstacles; the way round the cluster is further than one keep-out rim
    cluttered = random_scenario(8)
    r = auto_xy_range(cluttered, 29)
    reach_x, reach_y = planned_error_reach(cluttered)
    assert reach_x > r  # the CEC's plan leaves the geometric grid
    margin, guard = 3 * cluttered.position_sigma, 28 / 26
    rx, ry = (reach_x + margin) * guard, max(r, (reach_y + margin) * guard)
    grid = Grid(GridConfig(xy_range="auto"), cluttered)
    assert (float(grid.x_nodes[-1]), float(grid.y_nodes[0])) == pytest.approx((rx, -ry))
    assert (float(grid.x_nodes[0]), float(grid.y_nodes[-1])) == pytest.approx((-rx, ry))
    flat = Grid(GridConfig(xy_range="auto", planned_range=False), cluttered)
    assert float(flat.x_nodes[-1]) == pytest.approx(r) == float(flat.y_nodes[-1])


@pytest.mark.slow
def test_gpi_on_a_cluster_collides_less_with_the_planned_range(tmp_path):
    """random-8: with the geometric range the robot leaves the grid going round the cluster
    and drives into it seeing only V_lost; with the planned range it stays clear."""
    from torchctrl.evaluate import evaluate_policy
    from torchctrl.export import load_policy
    from torchctrl.gpi.train import train
    from torchctrl.random_scenario import random_scenario

    cluttered = random_scenario(8)
    path = tmp_path / "r8.json"
    path.write_text(json.dumps(cluttered.to_dict()))
    colliding = {}
    for planned in (False, True):
        config = GpiConfig(
            scenario=str(path),
            grid=GridConfig(xy_range="auto", planned_range=planned),
            solver=SolverConfig(gamma=0.9),
            out=str(tmp_path / f"gpi_{planned}.pt"),
            logdir=str(tmp_path / "runs"),
            seeds=0,
            progress=False,
            compare_lookahead=False,
        )
        train(config)
        policy = load_policy(config.out).module
        records, _ = evaluate_policy(policy, [cluttered], list(range(30)), latency_calls=0)
        colliding[planned] = records[0]["collisions"]["seeds"]
    assert colliding[True] == 0 and colliding[False] >= 10, colliding


def test_gpi_evaluates_on_its_own_scenario_and_its_twin(tmp_path):
    from torchctrl.evaluate import other_plant_twin, scenarios_from_arg
    from torchctrl.gpi.train import train

    tiny = gpi_tiny_scenario()
    path = tmp_path / "tiny.json"
    path.write_text(json.dumps(tiny.to_dict()))
    config = GpiConfig(
        scenario=str(path),
        grid=GPI_TINY_GRID,
        out=str(tmp_path / "gpi.pt"),
        logdir=str(tmp_path / "runs"),
        seeds=2,
        progress=False,
        compare_lookahead=False,
    )
    assert config.eval_scenarios == "auto"
    summary = train(config)
    assert set(summary["metrics"]["lookahead"]) == {"tiny", "tiny-euler"}
    assert "tiny-euler" in summary["table"] and "course2025" not in summary["table"]
    # the default scenario's pair is unchanged; "both" still names the presets
    assert [sc.name for sc in scenarios_from_arg("auto", preset("seed"))] == ["seed", "course2025"]
    assert [sc.name for sc in scenarios_from_arg("both")] == ["seed", "course2025"]
    assert other_plant_twin(tiny).plant == "euler"
    with pytest.raises(ValueError, match="auto"):
        scenarios_from_arg("auto")


# --------------------------------------------------------------------------- checkpoints
def test_checkpoint_round_trip_and_refusals(tmp_path):
    model = gpi_tiny_model()
    res = solve(model, SolverConfig())
    path = tmp_path / "gpi.state.pt"
    save_checkpoint(
        path,
        values=res.values,
        policy=res.policy,
        grid=model.grid,
        scenario=model.scenario,
        config={"a": 1},
        solve={"residual": res.residual},
    )
    ckpt = load_checkpoint(path)
    assert torch.equal(ckpt["values"], res.values) and torch.equal(
        ckpt["policy"].long(), res.policy
    )
    check_compatible(ckpt, model.grid, model.scenario)
    # resuming from the solution converges at once
    again = solve(model, SolverConfig(), values=ckpt["values"], policy=ckpt["policy"].long())
    assert again.converged and again.improvements <= 2
    other_grid = Grid(
        GridConfig(x_points=7, y_points=5, theta_bins=4, v_actions=2, w_actions=2), model.scenario
    )
    with pytest.raises(CheckpointMismatch, match="different grid"):
        check_compatible(ckpt, other_grid, model.scenario)
    with pytest.raises(CheckpointMismatch, match="differ in"):
        check_compatible(ckpt, model.grid, model.scenario.replace(noise_std=(0.1, 0.1, 0.01)))
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointMismatch, match="not a readable GPI checkpoint"):
        load_checkpoint(tmp_path / "junk.pt")
