"""The full-episode NLP bound (torchctrl.bound) against brute force, policies and failures."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
import torch

from torchctrl.bound import (
    BoundConfig,
    BoundNLP,
    compute_bound,
    format_bound_table,
    gap_to_bound,
    reference_guess,
    safety_margin,
    safety_reference_cost,
)
from torchctrl.cec import CECPolicy
from torchctrl.metrics import mean_stage_cost, mean_stage_cost_of
from torchctrl.model import dynamics
from torchctrl.policies import ProportionalPolicy
from torchctrl.scenario import ConfigError, Obstacle, Scenario, preset
from torchctrl.sim import min_clearance, simulate


def _costs(scenario: Scenario, controls: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Noise-free (mean stage cost [N], min clearance of x_1 … x_T [N]) of controls [N, T, 2]."""
    n, steps = controls.shape[:2]
    states = torch.empty(n, steps + 1, 3, dtype=torch.float64)
    states[:, 0] = torch.tensor(scenario.initial_state, dtype=torch.float64)
    for k in range(steps):
        states[:, k + 1] = dynamics(states[:, k], controls[:, k], scenario.dt, scenario.plant)
    clearance = min_clearance(states, scenario)[:, 1:].min(dim=1).values
    return mean_stage_cost_of(states, controls, scenario), clearance


def _brute_force(scenario: Scenario, steps: int, samples: int, margin: float) -> float:
    """Best feasible cost of uniform random controls, polished by a random local search
    (Gaussian steps around the best point, shrinking when none improves; random directions
    also creep along an active obstacle constraint, where a coordinate search would stall).
    Feasible: every x_1 … x_T at least ``margin`` clear of every keep-out disc."""
    gen = torch.Generator().manual_seed(1)
    low = torch.tensor(scenario.control_low, dtype=torch.float64)
    high = torch.tensor(scenario.control_high, dtype=torch.float64)

    def feasible_cost(u: torch.Tensor) -> torch.Tensor:
        cost, clear = _costs(scenario, u)
        return torch.where(clear >= margin, cost, torch.inf)

    u = low + (high - low) * torch.rand(samples, steps, 2, generator=gen, dtype=torch.float64)
    cost = feasible_cost(u)
    best_u, best = u[cost.argmin()], float(cost.min())
    scale = 0.1
    while scale > 1e-7:
        noise = torch.randn(4000, steps, 2, generator=gen, dtype=torch.float64)
        cand = torch.clamp(best_u + scale * noise, low, high)
        cost = feasible_cost(cand)
        if float(cost.min()) < best - 1e-15:
            best_u, best = cand[cost.argmin()], float(cost.min())
        else:
            scale *= 0.7
    return best


def _tiny(obstacles: tuple[Obstacle, ...]) -> Scenario:
    # starts 0.45 m off the reference and facing away from it, so the optimum is interior
    return preset("seed").replace(initial_state=(1.6, -0.3, 2.4), obstacles=obstacles)


@pytest.mark.parametrize(
    "obstacles", [(), (Obstacle(1.45, 0.67, 0.05),)], ids=["free", "one-obstacle"]
)
def test_tiny_episode_matches_brute_force(obstacles: tuple[Obstacle, ...]) -> None:
    scenario = _tiny(obstacles)
    steps = 3
    config = BoundConfig(steps=steps, draws=1, workers=1, restarts=2)
    result = compute_bound(config, scenario)
    nf = result.noise_free
    assert nf.success and nf.best is not None
    brute = _brute_force(scenario, steps, 100_000, config.keep_out_margin)
    # the NLP is at least as good as brute force, and brute force gets as close as it can
    assert nf.mean_stage_cost <= brute + 1e-7
    assert nf.mean_stage_cost == pytest.approx(brute, rel=2e-4)
    assert nf.mean_stage_cost == pytest.approx(nf.best.nlp_cost, abs=1e-7)
    if obstacles:  # the test is only meaningful if the constraint is active
        assert 0 <= nf.replay["min_clearance_m"] < 1e-4
        unconstrained = compute_bound(config, scenario.replace(obstacles=()))
        assert unconstrained.noise_free.mean_stage_cost < nf.mean_stage_cost - 1e-3
    # the safety reference: the same problem with the discs grown by z_(1−ε)·σ_p
    safety = result.safety
    assert safety is not None and safety.success and config.safety_risk is not None
    if not obstacles:
        assert safety is nf
        return
    margin = safety_margin(scenario, config.safety_risk)
    brute_safe = _brute_force(scenario, steps, 100_000, config.keep_out_margin + margin)
    assert safety.mean_stage_cost <= brute_safe + 1e-7
    assert safety.mean_stage_cost == pytest.approx(brute_safe, rel=2e-4)
    assert margin <= safety.replay["min_clearance_m"] < margin + 1e-4  # active at δ
    assert safety.mean_stage_cost > nf.mean_stage_cost + 1e-3
    rec = result.to_dict()["safety_reference"]
    assert rec["margin_m"] == pytest.approx(margin) and rec["collision_risk"] == 1e-5
    assert safety_reference_cost(result) == pytest.approx(safety.mean_stage_cost)
    assert "safety ref." in format_bound_table(result)


def test_safety_margin_is_the_one_step_noise_quantile(seed_scenario: Scenario) -> None:
    """δ_ε = z_(1−ε)·σ_p: twice the noise, twice the margin; a smaller risk, a larger one."""
    sigma = seed_scenario.position_sigma
    assert safety_margin(seed_scenario, 1e-5) == pytest.approx(4.2649 * sigma, rel=1e-4)
    noisier = seed_scenario.replace(noise_std=tuple(2 * s for s in seed_scenario.noise_std))
    assert safety_margin(noisier, 1e-5) == pytest.approx(2 * safety_margin(seed_scenario, 1e-5))
    assert safety_margin(seed_scenario, 1e-7) > safety_margin(seed_scenario, 1e-5)
    off = compute_bound(BoundConfig(steps=5, draws=1, workers=1, safety_risk=None), seed_scenario)
    assert off.safety is None and off.to_dict()["safety_reference"] is None
    assert safety_reference_cost(off) is None


@pytest.mark.slow
def test_safety_reference_goes_round_a_passage_the_margin_closes() -> None:
    """Random scenario 8: the noise-free optimum threads a passage between two keep-out discs
    that the margin closes, so the safety reference is the CEC's way round the cluster, far
    dearer, and it keeps the margin everywhere."""
    from torchctrl.random_scenario import random_scenario

    scenario = random_scenario(8)
    result = compute_bound(BoundConfig(draws=1, workers=1), scenario)
    rec = result.to_dict()
    safety, free = rec["safety_reference"], rec["noise_free"]
    assert safety["success"] and safety["best_start"] in ("cec", "perturbed0", "perturbed1")
    assert safety["mean_stage_cost"] > 3 * free["mean_stage_cost"]
    assert safety["min_clearance_m"] >= safety["margin_m"] - 1e-6
    assert free["min_clearance_m"] < 1e-4


def _replay_cost(scenario: Scenario, controls: np.ndarray, seed: int) -> float:
    table = torch.as_tensor(controls, dtype=torch.float64)
    rollout = simulate(scenario, lambda s, k: table[k], [seed], steps=len(controls))
    return float(mean_stage_cost(rollout)[0])


def _per_draw_below(scenario: Scenario, policy: object, steps: int, seed: int) -> None:
    """Per draw, min_u J(u; w) ≤ J(π; w) for a policy that keeps the disc clear (common
    random numbers); the reported per-draw cost is what the simulator gives for the bound's
    controls; a colliding policy seed is no comparison (it left the feasible set)."""
    config = BoundConfig(steps=steps, draws=3, first_seed=seed, workers=1, restarts=1)
    result = compute_bound(config, scenario)
    rec = result.to_dict()
    per_draw = rec["clairvoyant"]["mean_stage_cost"]["per_draw"]
    assert rec["clairvoyant"]["seeds"] == list(config.seeds) and None not in per_draw
    assert rec["clairvoyant"]["collision_steps"] == 0
    for draw, cost in zip(result.draws, per_draw, strict=True):
        assert draw.best is not None
        assert _replay_cost(scenario, draw.best.controls, draw.seed) == pytest.approx(cost)
    rollout = simulate(scenario, policy, list(config.seeds), steps=steps)  # type: ignore[arg-type]
    clear = (~rollout.collisions[:, 1:].any(dim=1)).tolist()
    assert all(clear)
    for bound, cost in zip(per_draw, mean_stage_cost(rollout).tolist(), strict=True):
        assert bound < cost
    assert gap_to_bound(float(mean_stage_cost(rollout).mean()), rec) > 1.0


def test_clairvoyant_below_the_cec(seed_scenario: Scenario) -> None:
    _per_draw_below(seed_scenario, CECPolicy(seed_scenario), steps=40, seed=5)


def test_clairvoyant_below_the_proportional_policy(seed_scenario: Scenario) -> None:
    # without obstacles: the proportional controller drives through them on the seed scenario
    free = seed_scenario.replace(obstacles=())
    _per_draw_below(free, ProportionalPolicy(free), steps=60, seed=11)


def test_failed_solves_are_reported_not_used(seed_scenario: Scenario) -> None:
    config = BoundConfig(steps=20, draws=2, workers=1, restarts=1, max_iter=1)
    result = compute_bound(config, seed_scenario)
    rec = result.to_dict()
    assert not result.noise_free.success
    assert rec["noise_free"]["mean_stage_cost"] is None
    assert rec["clairvoyant"]["mean_stage_cost"]["draws"] == 0
    assert rec["clairvoyant"]["mean_stage_cost"]["mean"] is None
    assert rec["clairvoyant"]["failed_seeds"] == [0, 1]
    assert rec["solver"]["failed_solves"] == rec["solver"]["solves"] == 2 + 2 * 2
    assert all(not s["success"] and s["nlp_cost"] is None for s in rec["noise_free"]["solves"])
    table = format_bound_table(result)
    assert "FAILED" in table and "seeds [0, 1]" in table
    with pytest.raises(ValueError, match="bound"):
        gap_to_bound(1.0, rec)
    json.dumps(rec)


def test_parallel_draws_are_deterministic(seed_scenario: Scenario) -> None:
    """Two worker processes give exactly the numbers of one process, in seed order."""
    config = BoundConfig(steps=20, draws=3, workers=1, restarts=1)
    one = compute_bound(config, seed_scenario).to_dict()
    two = compute_bound(BoundConfig(**{**config.__dict__, "workers": 2}), seed_scenario).to_dict()
    assert one["clairvoyant"]["mean_stage_cost"] == two["clairvoyant"]["mean_stage_cost"]
    assert one["clairvoyant"]["best_start"] == two["clairvoyant"]["best_start"]
    assert one["noise_free"]["mean_stage_cost"] == two["noise_free"]["mean_stage_cost"]


@pytest.mark.slow
def test_draws_on_ray_give_the_local_numbers(seed_scenario: Scenario) -> None:
    ray = pytest.importorskip("ray")
    config = BoundConfig(steps=20, draws=2, workers=2, restarts=0)
    local = compute_bound(config, seed_scenario).to_dict()
    try:
        on_ray = compute_bound(BoundConfig(**{**config.__dict__, "backend": "ray"}), seed_scenario)
    finally:
        ray.shutdown()
    remote = on_ray.to_dict()
    assert remote["clairvoyant"]["mean_stage_cost"] == local["clairvoyant"]["mean_stage_cost"]
    assert remote["noise_free"]["mean_stage_cost"] == local["noise_free"]["mean_stage_cost"]


def test_reference_guess_is_continuous(seed_scenario: Scenario) -> None:
    states, controls = reference_guess(seed_scenario, 240)
    assert states.shape == (241, 3) and controls.shape == (240, 2)
    assert np.allclose(states[0], seed_scenario.initial_state)
    assert np.abs(np.diff(states[1:, 2])).max() < 1.5  # unwrapped: no 2π jumps
    assert (controls >= np.array(seed_scenario.control_low)).all()
    assert (controls <= np.array(seed_scenario.control_high)).all()
    nlp = BoundNLP(seed_scenario, 240, BoundConfig())
    assert nlp.solve("reference", states, controls, np.zeros((240, 3))).success


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"draws": 0}, "draws"),
        ({"workers": 0}, "workers"),
        ({"steps": 0}, "steps"),
        ({"restart_std": -1.0}, "restart_std"),
        ({"tol": 0.0}, "tol"),
        ({"first_seed": -1}, "first_seed"),
        ({"safety_risk": 0.0}, "safety_risk"),
        ({"safety_risk": 0.5}, "safety_risk"),
        ({"safety_risk": "high"}, "safety_risk"),
    ],
)
def test_config_errors(kwargs: dict, field: str) -> None:
    with pytest.raises(ConfigError, match=f"^{field}:"):
        BoundConfig(**kwargs)


def test_unknown_scenario_names_the_field() -> None:
    with pytest.raises(ConfigError, match="^scenario:"):
        BoundConfig(scenario="nowhere").load_scenario()


@pytest.mark.slow
@pytest.mark.parametrize("name", ["seed", "course2025"])
def test_full_episode_reference_figures(name: str) -> None:
    """docs/problem.md, "How good it can get": 0.755 and 0.776 ± 0.015 (seed), within 5 %."""
    begin = time.perf_counter()
    rec = compute_bound(BoundConfig(scenario=name, draws=10)).to_dict()
    seconds = time.perf_counter() - begin
    nf, cv = rec["noise_free"], rec["clairvoyant"]["mean_stage_cost"]
    assert cv["draws"] == 10 and rec["noise_free"]["collision_steps"] == 0
    assert rec["clairvoyant"]["collision_steps"] == 0
    if name == "seed":
        assert nf["mean_stage_cost"] == pytest.approx(0.755, rel=0.05)
        assert cv["mean"] == pytest.approx(0.776, rel=0.05)
        assert nf["aligned"]["err_trans"] == pytest.approx(24.4, rel=0.05)
        assert seconds <= 180
        # the whole-episode CEC on the same ten seeds: above the bound on every draw
        rollout = simulate(preset(name), CECPolicy(preset(name)), list(range(10)))
        assert not bool(rollout.collisions.any())
        for bound, cec in zip(cv["per_draw"], mean_stage_cost(rollout).tolist(), strict=True):
            assert bound < cec
    else:
        assert 0.7 < nf["mean_stage_cost"] < cv["mean"] + 0.05


def test_the_guide_and_the_bound_share_their_problems_and_the_cache_changes_no_result() -> None:
    """The CEC's guide and the bound solve the same noise-free problem and safety reference:
    solved once per process, with the numbers of a fresh solve; fields that are not the
    NLP's (draws, workers) do not split the cache, solver fields do."""
    from torchctrl.bound import (
        BoundNLP,
        _solve_problem,
        noise_free_problem,
        safety_problem,
        safety_reference,
    )
    from torchctrl.cec import CECConfig
    from torchctrl.cec.controller import cec_guide

    pair = (Obstacle(0.0, 2.0, 0.5), Obstacle(2.0, 2.0, 0.5))
    scenario = preset("seed").replace(obstacles=pair, episode_steps=40)
    guide = cec_guide(scenario, CECConfig())
    assert guide is not None
    result = compute_bound(BoundConfig(draws=1, workers=1, first_seed=3), scenario)
    assert result.noise_free is noise_free_problem(scenario, BoundConfig(), 40)
    assert result.safety is safety_problem(scenario, BoundConfig(), 40)
    np.testing.assert_array_equal(guide[0], result.safety.best.states)
    config = BoundConfig()
    fresh = _solve_problem(BoundNLP(scenario, 40, config), config, None, None)
    assert fresh.best is not None and result.noise_free.best is not None
    np.testing.assert_array_equal(fresh.best.states, result.noise_free.best.states)
    optimum = (fresh.best.states, fresh.best.controls)
    again = safety_reference(scenario, config, 40, optimum).best
    assert again is not None
    np.testing.assert_array_equal(again.states, result.safety.best.states)
    with pytest.raises(ValueError, match="read-only"):
        result.noise_free.best.states[0, 0] = 1.0  # shared: nobody may write into it
    assert noise_free_problem(scenario, BoundConfig(restarts=0), 40) is not result.noise_free
