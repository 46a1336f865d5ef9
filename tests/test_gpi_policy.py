"""GPI: the exported TorchScript policy, the CLI, and (slow) the full-grid closed loop."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import torch

from tests.conftest import gpi_tiny_model
from torchctrl.cli import main
from torchctrl.export import load_policy, policy_meta, save_policy
from torchctrl.gpi import GpiConfig, SolverConfig, make_policy, solve, train
from torchctrl.gpi.policy import GpiTabularPolicy, plant_step_mean
from torchctrl.model import dynamics


@pytest.fixture(scope="module")
def solved():
    model = gpi_tiny_model()
    res = solve(model, SolverConfig())
    return model, res


def _lookahead(model, res, candidates, next_collision=None):
    """A GpiTabularPolicy in lookahead mode (γ = 0.95) with the given candidate controls."""
    return GpiTabularPolicy(
        model.scenario,
        model.grid,
        res.policy,
        res.values,
        0.95,
        model.lost_value(0.95),
        lookahead=True,
        candidates=candidates,
        next_collision=next_collision,
    )


@pytest.mark.parametrize("plant", ["exact", "euler"])
def test_plant_step_copy_matches_the_model(plant):
    gen = torch.Generator().manual_seed(0)
    state = torch.randn(200, 3, generator=gen, dtype=torch.float64) * 2
    control = torch.rand(200, 2, generator=gen, dtype=torch.float64) * torch.tensor(
        [0.9, 2.0]
    ) + torch.tensor([0.1, -1.0])
    control[:5, 1] = 0.0  # the sinc branch at ω = 0
    ours = torch.jit.script(plant_step_mean)(state, control, 0.5, plant == "exact")
    assert torch.allclose(ours, dynamics(state, control, 0.5, plant), atol=1e-12)


def test_nearest_cell_policy_matches_an_independent_lookup(solved):
    model, res = solved
    grid = model.grid
    policy = torch.jit.script(make_policy(model, res, 0.95, lookahead=False))
    sc = model.scenario
    gen = torch.Generator().manual_seed(1)
    ref = torch.tensor(sc.reference_table())
    k = torch.randint(0, 50, (300,), generator=gen)
    err = torch.rand(300, 3, generator=gen, dtype=torch.float64) * torch.tensor(
        [5.0, 5.0, 2 * math.pi]
    ) - torch.tensor([2.5, 2.5, math.pi])
    state = (ref[k % sc.period_steps] + err).float()
    u = policy(state, k)
    # independent NumPy nearest-node lookup
    e = state.double().numpy() - ref[k % sc.period_steps].numpy()
    e[:, 2] = (e[:, 2] + np.pi) % (2 * np.pi) - np.pi
    xs, ys, ts = (t.numpy() for t in (grid.x_nodes, grid.y_nodes, grid.theta_nodes))
    ix = np.abs(e[:, :1] - xs[None]).argmin(1)
    iy = np.abs(e[:, 1:2] - ys[None]).argmin(1)
    dth = (e[:, 2:3] - ts[None] + np.pi) % (2 * np.pi) - np.pi
    it = np.abs(dth).argmin(1)
    nx, ny, nt = grid.shape
    table = res.policy.numpy().reshape(-1, nx, ny, nt)
    a = table[k.numpy() % sc.period_steps, ix, iy, it]
    assert np.allclose(u.numpy(), grid.actions.numpy()[a], atol=1e-6)
    # one row alone gives the same answer as inside the batch
    assert torch.equal(policy(state[7:8], k[7:8]), u[7:8])


def test_lookahead_policy_interpolates_the_values(solved):
    model, res = solved
    eager = make_policy(model, res, 0.95, lookahead=True)
    policy = torch.jit.script(eager)
    grid = model.grid
    # at grid nodes the interpolation returns the node values; off the grid: the lost value
    e = grid.states().float()
    layer = torch.full((e.shape[0],), 2, dtype=torch.int64)
    v = policy.interpolate(layer, e)
    assert torch.allclose(v, res.values[2, : grid.n_states].float(), rtol=1e-5)
    far = torch.tensor([[9.0, 0.0, 0.0]])
    lost = model.lost_value(0.95)
    assert float(policy.interpolate(torch.tensor([0]), far)) == pytest.approx(lost)
    # half a cell past the last x node: halfway between that node's value and V_lost
    xs = grid.x_nodes
    half = float(xs[-1] + 0.5 * (xs[-1] - xs[-2]))
    node = torch.tensor([[float(xs[-1]), float(grid.y_nodes[1]), float(grid.theta_nodes[2])]])
    edge = float(policy.interpolate(torch.tensor([0]), node))
    beyond = node.clone()
    beyond[0, 0] = half
    assert float(policy.interpolate(torch.tensor([0]), beyond)) == pytest.approx(
        0.5 * (edge + lost), rel=1e-5
    )
    state = torch.tensor([[1.0, 0.5, 0.3], [-1.0, 2.0, -3.0]])
    u = policy(state, torch.tensor([0, 3]))
    assert u.shape == (2, 2) and torch.all(u[:, 0] >= 0.1) and torch.all(u[:, 0] <= 1.0)


def test_lookahead_action_matches_an_eager_reference(solved):
    """The fast TorchScript lookahead equals argmin uᵀRu + γ·Ṽ(error of the model's mean step)."""
    model, res = solved
    sc = model.scenario
    cand = torch.cartesian_prod(
        torch.linspace(0.1, 1.0, 4, dtype=torch.float64),
        torch.linspace(-1, 1, 5, dtype=torch.float64),
    )
    policy = torch.jit.script(_lookahead(model, res, cand))
    gen = torch.Generator().manual_seed(2)
    ref = torch.tensor(sc.reference_table())
    k = torch.randint(0, 40, (50,), generator=gen)
    state = (
        ref[k % sc.period_steps] + torch.randn(50, 3, generator=gen, dtype=torch.float64) * 0.6
    ).float()
    u = policy(state, k)
    r = torch.tensor(sc.cost.R, dtype=torch.float64)
    for i in range(50):
        nxt = dynamics(state[i].double().expand(cand.shape[0], 3), cand, sc.dt, sc.plant)
        k1 = int(k[i] + 1) % sc.period_steps
        err = nxt - ref[k1]
        err[:, 2] = torch.remainder(err[:, 2] + math.pi, 2 * math.pi) - math.pi
        v = policy.interpolate(torch.full((cand.shape[0],), k1), err.float()).double()
        score = (cand * cand * r).sum(1) + 0.95 * v
        best = score.min()
        chosen = score[(cand.float() == u[i]).all(1)]
        assert float(chosen.min() - best) <= 1e-3 * max(1.0, float(best.abs()))


def _fused_and_generic(model, res, margin=None):
    cand = torch.cartesian_prod(
        torch.linspace(0.1, 1.0, 5, dtype=torch.float64),
        torch.linspace(-1, 1, 7, dtype=torch.float64),
    )
    nc = None if margin is None else (1000.0, margin)
    mods = []
    for fast in (True, False):
        m = _lookahead(model, res, cand, nc)
        assert m.fast  # the tiny grid is uniform
        m.fast = fast
        mods.append(torch.jit.script(m))
    return cand, mods


def test_fused_lookahead_equals_the_generic_path(solved):
    """Uniform axes: the fused lookahead's value part equals the searchsorted implementation,
    also for unwrapped headings and next errors off the grid (the lost value)."""
    model, res = solved
    _, (fused, generic) = _fused_and_generic(model, res)
    gen = torch.Generator().manual_seed(5)
    ref = torch.tensor(model.scenario.reference_table(), dtype=torch.float32)
    k = torch.randint(0, 400, (500,), generator=gen)
    state = ref[k % model.scenario.period_steps] + torch.randn(500, 3, generator=gen) * 1.5
    state[:, 2] += 2 * math.pi * torch.randint(-3, 4, (500,), generator=gen)
    uf, ug = fused(state, k), generic(state, k)
    assert (uf == ug).all(1).float().mean() >= 0.995  # float32 ties aside
    assert torch.equal(fused(state[3:4], k[3:4]), uf[3:4])


def test_lookahead_off_the_grid_steers_back_toward_it(solved):
    """Beyond the padded grid every candidate's Ṽ is V_lost: the distance charge must make
    both lookahead paths pick the candidate whose next error is least far off the grid."""
    model, res = solved
    cand, (fused, generic) = _fused_and_generic(model, res)
    sc = model.scenario
    ref = torch.tensor(sc.reference_table(), dtype=torch.float64)
    k = torch.arange(8)
    offset = torch.tensor([[6.0, 0.0, 0.0], [0.0, -7.0, 1.0], [-6.5, 6.5, 3.0], [8.0, 8.0, -2.0]])
    state = (ref[k % sc.period_steps] + offset.repeat(2, 1)).float()
    x_hi, y_hi = float(model.grid.x_nodes[-1]), float(model.grid.y_nodes[-1])
    pad_x, pad_y = (
        x_hi + (x_hi - float(model.grid.x_nodes[-2])),
        y_hi + (y_hi - float(model.grid.y_nodes[-2])),
    )
    for module in (fused, generic):
        u = module(state, k)
        for b in range(k.numel()):
            nxt = dynamics(
                state[b : b + 1].double().expand(cand.shape[0], 3), cand, sc.dt, sc.plant
            )
            err = nxt[:, :2] - ref[(k[b] + 1) % sc.period_steps, :2]
            beyond = (err[:, 0].abs() - pad_x).clamp(min=0) + (err[:, 1].abs() - pad_y).clamp(min=0)
            chosen = int((cand.float() == u[b]).all(1).nonzero()[0])
            assert float(beyond[chosen]) <= float(beyond.min()) + 1e-3


@pytest.mark.parametrize("where", ["near", "anywhere"])
def test_fused_lookahead_charges_collisions_under_both_plant_models(solved, where):
    """The fused score is uᵀRu + γ·Ṽ(exact-model error) + cost·[Σ_plant,obstacle P(clearance
    of p⁺ < margin) + min_escape Σ_plant,obstacle P(clearance of p⁺⁺ < margin)], p⁺ ~ N(mean
    step of that plant, σ²I), p⁺⁺ ~ N(mean of a slow escape move (v_min, ω ∈ {−1, 0, 1}) after
    it, 2σ²I), plus lost_cost per metre of the next error beyond the padded grid, checked
    against an eager reference built on torchctrl.model.dynamics that always
    computes the collision term (the fused path skips it far from every obstacle)."""
    model, res = solved
    sc = model.scenario
    margin = 0.1
    cand, (fused, _) = _fused_and_generic(model, res, margin)
    sigma = max(sc.noise_std[:2])
    r = torch.tensor(sc.cost.R, dtype=torch.float64)
    ref = torch.tensor(sc.reference_table())
    obs = torch.tensor(
        [[o.x, o.y, o.radius + sc.robot_radius] for o in sc.obstacles], dtype=torch.float64
    )
    gen = torch.Generator().manual_seed(6)
    n = 40
    ang = torch.rand(n, generator=gen, dtype=torch.float64) * 2 * math.pi
    if where == "near":  # close to the first obstacle so that the collision term matters
        dist = obs[0, 2] + 0.1 + 0.5 * torch.rand(n, generator=gen, dtype=torch.float64)
    else:  # 0 … 3 m outside it: both sides of the distance where the term is skipped
        dist = obs[0, 2] + 3.0 * torch.rand(n, generator=gen, dtype=torch.float64)
    xy = obs[0, :2] + dist.unsqueeze(1) * torch.stack([ang.cos(), ang.sin()], 1)
    th = torch.rand(n, generator=gen, dtype=torch.float64) * 2 * math.pi
    state = torch.cat([xy, th.unsqueeze(1)], 1).float()
    k = torch.randint(0, 20, (n,), generator=gen)
    u = fused(state, k)
    for i in range(n):  # one state alone: the skip decision is per call
        assert torch.equal(fused(state[i : i + 1], k[i : i + 1]), u[i : i + 1])
    charged = 0
    for i in range(n):
        s = state[i].double().expand(cand.shape[0], 3)
        k1 = int(k[i] + 1) % sc.period_steps
        err = dynamics(s, cand, sc.dt, "exact") - ref[k1]
        err[:, 2] = torch.remainder(err[:, 2] + math.pi, 2 * math.pi) - math.pi
        v = fused.interpolate(torch.full((cand.shape[0],), k1), err.float()).double()
        risk = torch.zeros(cand.shape[0], dtype=torch.float64)
        second = torch.zeros(3, cand.shape[0], dtype=torch.float64)
        for plant in ("exact", "euler"):
            x1 = dynamics(s, cand, sc.dt, plant)
            d = torch.cdist(x1[:, :2], obs[:, :2]) - obs[:, 2]
            risk += (0.5 * torch.erfc((d - margin) / (sigma * math.sqrt(2)))).sum(1)
            # two-step check: slow escape moves after the candidate, noise σ√2
            for j, w in enumerate((sc.w_bounds[0], 0.0, sc.w_bounds[1])):
                esc = torch.tensor([[sc.v_bounds[0], w]], dtype=torch.float64).expand_as(cand)
                d2 = torch.cdist(dynamics(x1, esc, sc.dt, plant)[:, :2], obs[:, :2]) - obs[:, 2]
                second[j] += (0.5 * torch.erfc((d2 - margin) / (2 * sigma))).sum(1)
        risk += second.min(0).values  # the safest escape move for both plants
        # off the padded grid: lost_cost = (1 − γ)·V_lost per metre beyond it
        xp, yp = fused.x_pad.double(), fused.y_pad.double()
        beyond = (xp[0] - err[:, 0]).clamp(min=0) + (err[:, 0] - xp[-1]).clamp(min=0)
        beyond += (yp[0] - err[:, 1]).clamp(min=0) + (err[:, 1] - yp[-1]).clamp(min=0)
        off_grid = model.config.lost_cost * beyond
        score = (cand * cand * r).sum(1) + 0.95 * v + 1000.0 * risk + off_grid
        charged += int(risk.max() > 1e-3)
        chosen = score[(cand.float() == u[i]).all(1)]
        assert float(chosen.min() - score.min()) <= 1e-3 * max(1.0, float(score.min().abs()))
    assert charged >= (n // 4 if where == "near" else 1)  # the collision term is exercised


def test_candidates_outside_the_bounds_are_refused(solved):
    """forward() returns candidate rows unclamped, so they must be feasible."""
    model, res = solved
    bad = torch.tensor([[0.5, 0.0], [1.5, 0.0]], dtype=torch.float64)
    with pytest.raises(ValueError, match="control bounds"):
        _lookahead(model, res, bad)


def test_policy_rejects_bad_inputs(solved):
    model, res = solved
    policy = torch.jit.script(make_policy(model, res, 0.95, lookahead=False))
    with pytest.raises(Exception, match="shape"):
        policy(torch.zeros(3), torch.zeros(3, dtype=torch.int64))
    with pytest.raises(Exception, match="float32"):
        policy(torch.zeros(2, 3, dtype=torch.float64), torch.zeros(2, dtype=torch.int64))
    with pytest.raises(Exception, match="int64"):
        policy(torch.zeros(2, 3), torch.zeros(2, dtype=torch.int32))


def test_exported_file_loads_in_a_fresh_process(solved, tmp_path):
    model, res = solved
    path = tmp_path / "gpi.pt"
    meta = policy_meta("gpi-tabular", model.scenario, {"mode": "nearest"}, {})
    save_policy(make_policy(model, res, 0.95, lookahead=False), path, meta)
    code = (
        "import json, torch\n"
        f"extra = {{'meta.json': ''}}\n"
        f"p = torch.jit.load({str(path)!r}, _extra_files=extra)\n"
        "meta = json.loads(extra['meta.json'])\n"
        "u = p(torch.tensor([[1.3, 0.0, 1.5708]]), torch.tensor([0]))\n"
        "print(json.dumps({'kind': meta['kind'], 'u': u.tolist()}))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    )
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["kind"] == "gpi-tabular" and len(result["u"][0]) == 2


def test_cli_trains_exports_resumes_and_refuses(tmp_path, capsys):
    # a small real grid on the seed scenario (the reference period is 100 layers)
    cfg = tmp_path / "gpi.toml"
    cfg.write_text(
        "seeds = 2\ncompare_lookahead = false\n"
        "[grid]\nx_points = 7\ny_points = 7\ntheta_bins = 6\nv_actions = 2\nw_actions = 3\n"
        "[solver]\ntol = 1e-3\n"
    )
    out = tmp_path / "gpi.pt"
    base = [
        "gpi",
        "--config",
        str(cfg),
        "--out",
        str(out),
        "--logdir",
        str(tmp_path / "runs"),
        "--no-progress",
    ]
    assert main(base + ["--run-name", "r1", "--first-seed", "3"]) == 0
    text = capsys.readouterr().out
    assert "converged=True" in text and "course2025" in text
    loaded = load_policy(out)
    assert loaded.kind == "gpi-tabular"
    assert loaded.meta["training"]["solve"]["converged"] is True
    mode = loaded.meta["training"]["mode"]
    assert mode == "lookahead"
    assert loaded.meta["metrics"][mode]["course2025"]["course"]["err_trans"]["mean"] > 0
    assert loaded.meta["metrics"]["seeds"] == [3, 4]
    state = tmp_path / "gpi.state.pt"
    assert state.is_file()
    run_dir = tmp_path / "runs" / "r1"
    assert (run_dir / "convergence.png").stat().st_size > 1000
    assert any(p.name.startswith("events.out.tfevents") for p in run_dir.iterdir())
    # resume from the checkpoint: converges in one or two improvement sweeps
    assert main(base + ["--run-name", "r2", "--resume", str(state), "--seeds", "0"]) == 0
    meta = load_policy(out).meta
    assert meta["training"]["solve"]["improvements"] <= 2
    # a checkpoint of another grid is refused with a clear message
    code = main(
        base + ["--run-name", "r3", "--grid.x-points", "9", "--resume", str(state), "--seeds", "0"]
    )
    assert code == 2
    assert "different grid" in capsys.readouterr().err


@pytest.fixture(scope="module")
def full_grid_summary(tmp_path_factory):
    """The default configuration trained and evaluated from the exported file (100 seeds)."""
    tmp = tmp_path_factory.mktemp("gpi_full")
    return train(
        GpiConfig(out=str(tmp / "gpi.pt"), logdir=str(tmp / "runs"), progress=False, seeds=100)
    )


@pytest.mark.slow
def test_full_grid_closed_loop(full_grid_summary):
    """What the default policy achieves on course2025 (course metric, seeds 0–99)."""
    summary = full_grid_summary
    assert summary["solve"]["converged"]
    assert summary["solve"]["bellman_residual_float64"] <= 1e-3
    course = summary["metrics"][summary["mode"]]["course2025"]
    assert course["collisions"]["seeds"] == 0
    assert course["course"]["err_rot"]["mean"] <= 75
    # regression bound on the report-grid default (the shipped ±1.25 m grid tracks better)
    assert course["course"]["err_trans"]["mean"] <= 91
