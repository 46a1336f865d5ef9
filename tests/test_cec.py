"""Tests of the CEC: NLP model, tracking, robustness, fallbacks and the policy interface."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from torchctrl.cec import CECNLP, STATUSES, CECConfig, CECController, CECPolicy
from torchctrl.model import dynamics, error_state, reference_state
from torchctrl.scenario import ConfigError, Obstacle, Scenario, preset
from torchctrl.sim import simulate


def straight_window(x0: float, y0: float, heading: float, speed: float, dt: float, n: int):
    """n reference points on a straight line, moving at ``speed`` along ``heading``."""
    s = speed * dt * np.arange(n)
    return np.stack(
        [x0 + s * math.cos(heading), y0 + s * math.sin(heading), np.full(n, heading)], axis=1
    )


@pytest.mark.parametrize("plant", ["exact", "euler"])
def test_nlp_dynamics_match_the_simulator(plant: str) -> None:
    scenario = preset("seed").replace(plant=plant)
    nlp = CECNLP(scenario, CECConfig(model="plant"))
    rng = np.random.default_rng(0)
    T = nlp.horizon
    x0 = np.array([0.3, -0.7, 2.0])
    controls = np.column_stack([rng.uniform(0.1, 1.0, T), rng.uniform(-1.0, 1.0, T)])
    controls[3, 1] = 0.0  # the sinc branch at ω = 0
    controls[4, 1] = 1e-6  # and just beside it
    # roll out with the simulator's plant (torch, float64): x_{k+1} = dynamics(x_k, u_k)
    states = [torch.tensor(x0, dtype=torch.float64)]
    for u in controls:
        states.append(dynamics(states[-1], torch.tensor(u), scenario.dt, scenario.plant))
    sim_states = torch.stack(states[1:]).numpy()
    # the NLP's own model function and its rollout
    np.testing.assert_allclose(nlp.rollout(x0, controls), sim_states, rtol=0, atol=1e-12)
    # and the multiple-shooting gap constraints vanish on the simulator's trajectory
    w = nlp.assemble(x0, controls, sim_states)
    p = nlp.parameters(x0, straight_window(0, 0, 0, 0.5, scenario.dt, T + 1))
    g = np.asarray(nlp.constraints(w, p)).ravel()
    assert np.abs(g[nlp.idx_gap.ravel()]).max() < 1e-12
    # a wrong model would not: perturb one control and the gap opens
    w_bad = w.copy()
    w_bad[nlp.idx_u[2, 1]] += 0.1
    g_bad = np.asarray(nlp.constraints(w_bad, p)).ravel()
    assert np.abs(g_bad[nlp.idx_gap.ravel()]).max() > 1e-3


def test_default_prediction_model_is_the_exact_arc_even_on_the_euler_plant() -> None:
    nlp = CECNLP(preset("course2025"), CECConfig())
    x, u = np.array([0.0, 0.0, 0.3]), np.array([1.0, 1.0])
    expected = dynamics(x, u, 0.5, "exact")
    np.testing.assert_allclose(np.asarray(nlp.f(x, u)).ravel(), expected, atol=1e-12)


@pytest.mark.parametrize("solver", ["fatrop", "ipopt"])
def test_straight_reference_without_obstacles_tracks_with_near_zero_error(solver: str) -> None:
    scenario = preset("seed").replace(obstacles=())
    cfg = CECConfig(solver=solver, fallback_solver="none", tol=1e-8, max_iter=200)
    nlp = CECNLP(scenario, cfg)
    T, dt, speed, heading = nlp.horizon, scenario.dt, 0.6, 0.4
    ctrl = CECController(scenario, cfg)  # only for its warm-start-free cold guess layout
    steps = 40
    ref = straight_window(-1.0, 0.5, heading, speed, dt, steps + T + 1)
    # start 0.3 m to the side of the line, heading 0.3 rad off
    x = ref[0] + np.array([-0.3 * math.sin(heading), 0.3 * math.cos(heading), 0.3])
    errors = []
    w0 = nlp.assemble(
        x, np.tile([speed, 0.0], (T, 1)), nlp.rollout(x, np.tile([speed, 0.0], (T, 1)))
    )
    for t in range(steps):
        p = nlp.parameters(x, ref[t : t + T + 1])
        raw = nlp.solve(solver, p, w0)
        assert raw.success, raw.return_status
        u = raw.w[nlp.idx_u[0]]
        x = np.asarray(dynamics(x, u, dt, "exact"))
        errors.append(np.asarray(error_state(x, ref[t + 1])))
        w0 = raw.w
    errors = np.array(errors)
    errors[:, 2] = np.abs(errors[:, 2])
    assert np.abs(errors[0, :2]).max() > 0.05  # it did start off the line
    # and converged onto it: near-zero error. What remains is the optimal lag of the defined
    # cost (uᵀRu makes slowing down by δ cost first-order, falling behind only second-order),
    # about 3 mm along the line here, nothing across it and no heading error.
    along = np.array([math.cos(heading), math.sin(heading)])
    across = np.array([-math.sin(heading), math.cos(heading)])
    assert np.abs(errors[-10:, :2] @ along).max() < 5e-3
    assert np.abs(errors[-10:, :2] @ across).max() < 1e-4
    assert errors[-10:, 2].max() < 1e-4
    assert ctrl.horizon == T


def test_fatrop_and_ipopt_find_the_same_solution() -> None:
    scenario = preset("seed")
    # near the reference where it turns (k = 30), clear of the obstacles: the NLP has one
    # minimum there, so both interior-point solvers must find the same plan (nearer the
    # obstacles a cold start may end in different local minima)
    k = 30
    state = np.asarray(reference_state(scenario, k)) + np.array([0.1, -0.1, 0.1])
    sols = {}
    for solver in ("fatrop", "ipopt"):
        ctrl = CECController(
            scenario, CECConfig(solver=solver, fallback_solver="none", tol=1e-8, max_iter=300)
        )
        sols[solver] = ctrl.solve(state, k)
        assert sols[solver].status == "ok"
    np.testing.assert_allclose(sols["fatrop"].u, sols["ipopt"].u, atol=1e-4)
    np.testing.assert_allclose(sols["fatrop"].plan_x, sols["ipopt"].plan_x, atol=1e-3)


@pytest.mark.parametrize("distance", [0.0, 0.3, 0.6, 0.79])
def test_state_inside_the_inflated_obstacle_gives_a_bounded_control_and_a_reported_violation(
    distance: float,
) -> None:
    scenario = preset("seed")
    obstacle = scenario.obstacles[1]  # (1, 2), radius 0.5: keep-out 0.8 + margin
    ctrl = CECController(scenario)
    state = np.array([obstacle.x + distance, obstacle.y, 0.0])
    sol = ctrl.solve(state, k=10)
    assert np.all(np.isfinite(sol.u)) and np.all(np.isfinite(sol.plan_x))
    assert scenario.v_bounds[0] <= sol.u[0] <= scenario.v_bounds[1]
    assert scenario.w_bounds[0] <= sol.u[1] <= scenario.w_bounds[1]
    assert sol.status in STATUSES
    keep_out = obstacle.radius + scenario.robot_radius + ctrl.nlp.margins[0]
    assert sol.initial_clearance == pytest.approx(distance - keep_out)
    assert sol.constraint_violation >= keep_out - distance - 1e-9 > 0
    if keep_out - distance > scenario.dt * scenario.v_bounds[1]:  # one step cannot leave
        assert sol.max_slack > 0  # the plan cannot leave the zone in one step: slack reported
    # the next step (warm) keeps working
    nxt = ctrl.solve(np.asarray(dynamics(state, sol.u, scenario.dt, "exact")), k=11)
    assert np.all(np.isfinite(nxt.u))


def test_failures_fall_back_are_counted_and_bounded() -> None:
    scenario = preset("seed")
    ctrl = CECController(scenario, CECConfig(max_iter=1, fallback_solver="none"))
    x = np.array(scenario.initial_state)
    statuses = []
    for k in range(4):
        sol = ctrl.solve(x, k)
        statuses.append(sol.status)
        assert not sol.success and math.isnan(sol.cost)
        assert np.all(sol.u >= np.array(scenario.control_low))
        assert np.all(sol.u <= np.array(scenario.control_high))
        x = np.asarray(dynamics(x, sol.u, scenario.dt, "exact"))
    assert statuses[0] == "safe_control"  # nothing to shift yet
    assert statuses[1:] == ["shifted_plan"] * 3
    assert ctrl.counts["safe_control"] == 1 and ctrl.counts["shifted_plan"] == 3
    # with the fallback solver the same failing primary is rescued
    rescued = CECController(scenario, CECConfig(max_iter=1, fallback_solver="ipopt"))
    sol = rescued.solve(np.array(scenario.initial_state), 0)
    assert sol.status == "ok_fallback_solver" and sol.success


def test_heading_branch_does_not_change_the_control() -> None:
    scenario = preset("seed")
    ctrl = CECController(scenario, CECConfig(tol=1e-8, max_iter=200))
    state = np.array([1.5, 0.2, 1.3])
    a = ctrl.solve(state, 1, warm_start="cold")
    b = ctrl.solve(state + np.array([0, 0, 6 * math.pi]), 1, warm_start="cold")
    np.testing.assert_allclose(a.u, b.u, atol=1e-5)
    assert b.plan_x[1, 2] == pytest.approx(a.plan_x[1, 2] + 6 * math.pi, abs=1e-4)
    # a warm start from a plan on another branch is moved onto the state's branch
    c = ctrl.solve(np.asarray(dynamics(state, a.u, 0.5, "exact")) + [0, 0, -4 * math.pi], 2, a)
    assert c.warm and c.success
    assert abs(c.plan_x[1, 2] - (a.plan_x[2, 2] - 4 * math.pi)) < 0.5


def test_warm_start_uses_fewer_iterations_than_cold() -> None:
    scenario = preset("seed")
    warm = CECController(scenario)
    cold = CECController(scenario, CECConfig(warm_start=False))
    x = np.array(scenario.initial_state)
    it_warm, it_cold = [], []
    for k in range(30):
        sw = warm.solve(x, k)
        sc = cold.solve(x, k)
        assert sw.success and sc.success
        assert sw.warm == (k > 0) and not sc.warm
        if k > 0:
            it_warm.append(sw.iterations)
            it_cold.append(sc.iterations)
        x = np.asarray(dynamics(x, sw.u, scenario.dt, "exact"))
    assert np.mean(it_warm) < np.mean(it_cold)


def test_policy_runs_in_the_batched_simulator_row_by_row_identically() -> None:
    scenario = preset("course2025")
    policy = CECPolicy(scenario)
    batch = simulate(scenario, policy, seeds=[3, 4], steps=25)
    assert batch.controls.shape == (2, 25, 2)
    assert dict(policy.counts) == {"ok": 50}
    assert len(policy.solutions[0]) == 25 and policy.solutions[0][-1].k == 24
    single = simulate(scenario, CECPolicy(scenario), seeds=[4], steps=25)
    torch.testing.assert_close(single.states[0], batch.states[1], atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="state"):
        policy(torch.zeros(2, 2), torch.zeros(2, dtype=torch.int64))


def test_obstacle_free_and_many_obstacle_scenarios_build_without_code_change() -> None:
    free = preset("seed").replace(obstacles=())
    sol = CECController(free).solve(np.array(free.initial_state), 0)
    assert sol.success and sol.max_slack == 0.0
    many = preset("seed").replace(
        obstacles=(Obstacle(-2, -2, 0.5), Obstacle(1, 2, 0.5), Obstacle(2.5, -1.0, 0.3))
    )
    ctrl = CECController(many, CECConfig(horizon=8))
    assert ctrl.nlp.idx_s.shape == (8, 3)
    assert ctrl.solve(np.array(many.initial_state), 0).success


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"horizon": 1}, "horizon"),
        ({"discount": 0.0}, "discount"),
        ({"solver": "snopt"}, "solver"),
        ({"collision_risk": 0.0}, "collision_risk"),
        ({"collision_risk": 0.5}, "collision_risk"),
        ({"risk_horizon": 0}, "risk_horizon"),
        ({"multi_start": "sometimes"}, "multi_start"),
        ({"switch_margin": -0.1}, "switch_margin"),
        ({"slack_l1": 0.0, "slack_l2": 0.0}, "slack_l1"),
        ({"model": "rk4"}, "model"),
    ],
)
def test_config_validation_names_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ConfigError, match=f"^{field}:"):
        CECConfig(**kwargs)


def test_bad_state_is_a_clear_error() -> None:
    ctrl = CECController(preset("seed"))
    with pytest.raises(ValueError, match="state"):
        ctrl.solve(np.array([0.0, np.nan, 0.0]), 0)
    with pytest.raises(ValueError, match="state"):
        ctrl.solve(np.zeros(2), 0)


def test_nlp_keep_out_radii_are_the_configs_margins_per_stage() -> None:
    scenario, cfg = Scenario(), CECConfig(horizon=6, risk_horizon=3)
    nlp = CECNLP(scenario, cfg)
    margins = np.array(cfg.margins(scenario))
    assert nlp.keep_out_stages.shape == (cfg.horizon, 2)
    np.testing.assert_allclose(nlp.keep_out_stages, 0.8 + np.tile(margins[:, None], 2), atol=1e-12)
    np.testing.assert_allclose(nlp.keep_out, 0.5 + 0.3 + margins[0], atol=1e-12)
    # a plan state exactly on stage k's keep-out circle has zero clearance there
    xy = np.array([[-2.0 + 0.8 + margins[k], -2.0] for k in range(cfg.horizon)])
    np.testing.assert_allclose(nlp.clearance(xy, stages=True)[:, 0], 0.0, atol=1e-12)


def test_closed_loop_on_course2025_is_collision_free_and_beats_the_report() -> None:
    scenario = preset("course2025")
    policy = CECPolicy(scenario)
    rollout = simulate(scenario, policy, seeds=[0, 1, 2])
    from torchctrl.metrics import summarize

    rec = summarize(rollout, "cec")
    assert rec["collisions"]["seeds"] == 0
    assert set(policy.counts) <= set(STATUSES)
    assert rec["course"]["err_trans"]["mean"] < 109.32  # the report's Table I CEC
    assert rec["course"]["err_rot"]["mean"] < 103.34
    assert rec["aligned"]["err_trans"]["mean"] < 70


@pytest.mark.slow
@pytest.mark.parametrize("name", ["course2025", "seed"])
def test_hundred_seeds_without_collision_or_unhandled_failure(name: str) -> None:
    scenario = preset(name)
    policy = CECPolicy(scenario, record=False)
    rollout = simulate(scenario, policy, seeds=range(100))
    assert int(rollout.collisions.sum()) == 0
    assert sum(policy.counts.values()) == 100 * scenario.episode_steps


@pytest.mark.slow
def test_cold_multi_start_frees_a_warm_start_chain_stuck_on_a_dense_layout() -> None:
    from torchctrl.metrics import mean_stage_cost
    from torchctrl.random_scenario import random_scenario

    scenario = random_scenario(0)  # four obstacles, two of them on the reference's crossings
    cost = {}
    for mode in ("contact", "cold"):
        config = CECConfig(multi_start=mode, guide="off")
        rollout = simulate(scenario, CECPolicy(scenario, config), [0])
        assert int(rollout.collisions.sum()) == 0
        cost[mode] = float(mean_stage_cost(rollout)[0])
    assert cost["cold"] < 0.5 * cost["contact"]  # measured: 5.2 against 24.8


def test_guide_auto_is_on_exactly_where_the_back_off_closes_a_passage() -> None:
    seed = preset("seed")  # two obstacles 5 m apart: never closed
    assert CECConfig().guide_mode(seed) == "off"
    assert CECConfig(guide="every_step").guide_mode(seed) == "every_step"
    free = seed.replace(obstacles=())
    assert CECConfig(guide="every_step").guide_mode(free) == "off"  # nothing to go round
    # two discs whose keep-out circles (0.5 + 0.3 m) are 0.4 m apart
    pair = (Obstacle(0.0, 2.0, 0.5), Obstacle(2.0, 2.0, 0.5))
    scenario = seed.replace(obstacles=pair)
    delta = max(CECConfig().margins(scenario))
    assert 2 * delta > 0.4  # the back-off closes the 0.4 m passage at σ = 0.04 m
    assert CECConfig().guide_mode(scenario) == "every_step"
    calm = scenario.replace(noise_std=(0.01, 0.01, 0.001))
    assert 2 * max(CECConfig().margins(calm)) < 0.4 and CECConfig().guide_mode(calm) == "off"
    with pytest.raises(ConfigError, match="guide"):
        CECConfig(guide="sometimes")  # type: ignore[arg-type]


def test_guide_guess_is_the_noise_free_optimum_from_the_state_and_wraps_by_period() -> None:
    from torchctrl.bound import noise_free_plan

    scenario = preset("seed").replace(episode_steps=120)  # one period (100) and 20 steps
    ctrl = CECController(scenario, CECConfig(guide="every_step", guide_plan="optimum"))
    states, controls = noise_free_plan(scenario)  # type: ignore[misc]
    np.testing.assert_allclose(ctrl.guide, controls, atol=1e-7)  # clipped to the bounds only
    np.testing.assert_allclose(ctrl.guide_states, states, atol=1e-12)
    clone = ctrl.clone()  # solved once, shared by the clones
    assert clone.guide is ctrl.guide and clone.guide_states is ctrl.guide_states
    nlp, T = ctrl.nlp, ctrl.horizon
    guess = ctrl._guide_guess(states[0], 0)
    np.testing.assert_allclose(guess[nlp.idx_u], controls[:T], atol=1e-7)
    np.testing.assert_allclose(guess[nlp.idx_x], states[1 : T + 1], atol=1e-5)  # its rollout
    late = ctrl._guide_guess(states[0], 115)  # steps 115 … 129: 115 … 119, then 20 + 0 … 9
    expected = np.concatenate([controls[115:120], controls[20:30]])
    np.testing.assert_allclose(late[nlp.idx_u], expected, atol=1e-7)
    # on the guide, tracking it needs no correction: the same guess
    tracked = ctrl._tracked_guide_guess(states[0], 0)
    np.testing.assert_allclose(tracked, guess, atol=1e-7)
    late_tracked = ctrl._tracked_guide_guess(states[115], 115)
    np.testing.assert_allclose(late_tracked[nlp.idx_u][:5], controls[115:120], atol=1e-7)
    np.testing.assert_allclose(late_tracked[nlp.idx_x][:5], states[116:121], atol=1e-5)


def test_safety_guide_is_the_safety_reference_and_keeps_the_first_back_off() -> None:
    """guide_plan = "safety": the guide is the bound's safety reference at the CEC's ε, so its
    states keep δ_1 outside every keep-out disc and "auto" starts only from the tracked guess;
    the optimum's guide ("optimum") skims the discs."""
    from torchctrl.bound import BoundConfig, noise_free_plan, safety_reference

    pair = (Obstacle(0.0, 2.0, 0.5), Obstacle(2.0, 2.0, 0.5))  # 0.4 m apart: δ_1 leaves 0.06 m
    scenario = preset("seed").replace(obstacles=pair, episode_steps=60)
    config = CECConfig(guide="every_step")
    assert config.guide_plan == "safety"
    ctrl = CECController(scenario, config)
    plan = noise_free_plan(scenario)
    start = dataclasses.replace(config, guide_plan="optimum")
    bound = BoundConfig(safety_risk=config.collision_risk)
    reference = safety_reference(scenario, bound, scenario.episode_steps, plan, start).best
    assert reference is not None
    np.testing.assert_allclose(ctrl.guide_states, reference.states, atol=1e-12)
    keep_out = ctrl.nlp.keep_out  # r_j + r_robot + δ_1
    distance = np.linalg.norm(ctrl.guide_states[1:, None, :2] - ctrl.nlp.obstacles[:, :2], axis=-1)
    assert float((distance - keep_out).min()) >= -1e-6
    assert ctrl.guide_starts == "tracked"
    optimum = CECController(scenario, start)  # skims the keep-out discs, inside δ_1
    distance = np.linalg.norm(
        optimum.guide_states[1:, None, :2] - ctrl.nlp.obstacles[:, :2], axis=-1
    )
    assert float((distance - keep_out).min()) < -0.1
    with pytest.raises(ConfigError, match="guide_plan"):
        CECConfig(guide_plan="bound")  # type: ignore[arg-type]


def test_tracked_guide_guess_returns_to_the_guide_where_the_rollout_drifts() -> None:
    from torchctrl.bound import noise_free_plan

    scenario = preset("seed")
    ctrl = CECController(scenario, CECConfig(guide="every_step", guide_plan="optimum"))
    states, _ = noise_free_plan(scenario)  # type: ignore[misc]
    nlp, T, k = ctrl.nlp, ctrl.horizon, 40
    off = states[k] + np.array([0.15, -0.15, 0.2])  # where the noise may have put the robot
    gap = {}
    for name, guess in (("rollout", ctrl._guide_guess), ("tracked", ctrl._tracked_guide_guess)):
        w = guess(off, k)
        assert np.all(w[nlp.idx_u] >= np.array(scenario.control_low) - 1e-12)
        assert np.all(w[nlp.idx_u] <= np.array(scenario.control_high) + 1e-12)
        planned = w[nlp.idx_x]  # a rollout of the guess's own controls from the state
        np.testing.assert_allclose(planned, nlp.rollout(off, w[nlp.idx_u]), atol=1e-9)
        gap[name] = np.linalg.norm(planned[:, :2] - states[k + 1 : k + T + 1, :2], axis=1)
    assert gap["tracked"][-5:].max() < 0.02  # back on the guide within the horizon
    assert gap["rollout"][-5:].min() > 0.2  # open loop: the offset grows
    assert gap["tracked"][0] < gap["rollout"][0] + 1e-9


def test_tracked_rollout_is_the_tracking_law_applied_step_by_step() -> None:
    """One CasADi map over the horizon equals the law written out in Python, one model step at a
    time (wrapped heading error, clipped controls), bit for bit."""
    scenario = preset("seed")
    nlp = CECNLP(scenario, CECConfig())
    rng = np.random.default_rng(3)
    dt, low, high = scenario.dt, np.array(scenario.control_low), np.array(scenario.control_high)
    step_length = scenario.v_bounds[1] * dt
    for n in (1, 4, nlp.horizon):
        x0 = rng.normal(0.0, [1.0, 1.0, 3.0])
        targets = x0 + np.cumsum(rng.normal(0.0, [0.4, 0.4, 2.0], size=(n, 3)), axis=0)
        feed = rng.uniform([-0.5, -2.0], [1.5, 2.0], size=(n, 2))  # some outside the bounds
        controls, states = nlp.tracked_rollout(x0, targets, feed)
        x, expected_u, expected_x = x0.copy(), np.empty((n, 2)), np.empty((n, 3))
        for j in range(n):
            dx, dy, dth = targets[j] - x
            c, s = math.cos(x[2]), math.sin(x[2])
            e_x, e_y = c * dx + s * dy, c * dy - s * dx
            turn = (math.atan2(math.sin(dth), math.cos(dth)) + e_y / step_length) / dt
            expected_u[j] = np.clip(feed[j] + (e_x / dt, turn), low, high)
            x = nlp.rollout(x, expected_u[j : j + 1])[0]
            expected_x[j] = x
        np.testing.assert_array_equal(controls, expected_u)
        np.testing.assert_array_equal(states, expected_x)
        assert np.any(controls == high) or np.any(controls == low)  # the clip was exercised


def test_guide_starts_auto_keeps_the_rollout_where_the_guide_squeezes_through_a_closed_gap() -> (
    None
):
    seed = preset("seed")
    pair = (Obstacle(0.0, 2.0, 0.5), Obstacle(2.0, 2.0, 0.5))  # keep-out circles 0.4 m apart
    scenario = seed.replace(obstacles=pair)
    config = CECConfig()
    delta = config.margins(scenario)[0]
    through = np.array([[1.0, 0.0], [1.0, 2.0], [1.0, 4.0]])  # the gap's middle
    assert 2 * delta < 0.4 < 2 * max(config.margins(scenario))  # closed only further ahead
    assert config.guide_starts_mode(scenario, through) == "tracked"
    wide = seed.replace(obstacles=(Obstacle(0.0, 2.0, 0.5), Obstacle(2.0, 2.0, 0.2)))
    beside = np.array([[1.0, 0.5], [3.0, 3.0]])  # inside one grown disc at a time
    assert config.guide_starts_mode(wide, beside) == "tracked"
    # the robot disc, grown by δ_1, inside both keep-out discs at once: "both"
    close = seed.replace(obstacles=(Obstacle(0.0, 2.0, 0.5), Obstacle(1.7, 2.0, 0.5)))
    assert 1.7 - 1.0 < 2 * (scenario.robot_radius + delta)
    assert config.guide_starts_mode(close, np.array([[0.85, 2.0]])) == "both"
    assert config.guide_starts_mode(close, np.array([[0.85, 0.0]])) == "tracked"
    assert CECConfig(guide_starts="rollout").guide_starts_mode(close, through) == "rollout"
    assert config.guide_starts_mode(seed.replace(obstacles=()), through) == "tracked"


def test_both_guide_starts_keep_the_cheaper_plan_of_either() -> None:
    seed = preset("seed")
    pair = (Obstacle(0.0, 2.0, 0.5), Obstacle(2.0, 2.0, 0.5))  # a passage the back-off closes
    scenario = seed.replace(obstacles=pair)
    costs = {}
    for starts in ("rollout", "tracked", "both"):
        # the optimum's guide threads the passage: the case "both" is for
        config = CECConfig(
            guide="every_step", guide_starts=starts, guide_stride=1, guide_plan="optimum"
        )  # type: ignore[arg-type]
        ctrl = CECController(scenario, config)
        state, total = np.array(scenario.initial_state), 0.0
        for k in range(12):  # same states for all three: the guide's own rollout, no noise
            sol = ctrl.solve(state, k)
            assert sol.success
            total += sol.cost
            state = np.asarray(dynamics(state, ctrl.guide[k], scenario.dt, scenario.plant)).ravel()
        costs[starts] = total
        if starts == "both":
            assert ctrl.restarts["guided"] > 0
    assert costs["both"] <= min(costs["rollout"], costs["tracked"]) + 1e-9
    with pytest.raises(ConfigError, match="guide_starts"):
        CECConfig(guide_starts="guide")  # type: ignore[arg-type]


def test_guide_stride_spreads_the_guided_solves_over_the_steps() -> None:
    scenario = preset("seed").replace(obstacles=(Obstacle(0.0, 2.0, 0.5), Obstacle(2.0, 2.0, 0.5)))
    state = np.array(scenario.initial_state) + np.array([0.1, -0.1, 0.1])
    for starts in ("both", "tracked", "rollout"):  # the plan does not matter here: the optimum
        config = CECConfig(guide="every_step", guide_starts=starts, guide_plan="optimum")  # type: ignore[arg-type]
        ctrl = CECController(scenario, config)
        assert config.guide_stride == 2 and ctrl.guide_starts == starts
        makers = {"rollout": ctrl._guide_guess, "tracked": ctrl._tracked_guide_guess}
        names = ("rollout", "tracked") if starts == "both" else (starts,)
        for k in range(6):
            every = ctrl._guide_guesses(state, k)
            assert len(every) == len(names)  # stride 1: each guess at every step
            for guess, name in zip(every, names, strict=True):
                np.testing.assert_array_equal(guess, makers[name](state, k))
            spread = ctrl._guide_guesses(state, k, stride=2)
            # both: rollout at even steps, tracked at odd ones; one guess: even steps only
            expected = [names[k % 2]] if starts == "both" else list(names[: 1 - k % 2])
            assert len(spread) == len(expected)
            for guess, name in zip(spread, expected, strict=True):
                np.testing.assert_array_equal(guess, makers[name](state, k))
    # the closed loop makes one guided solve every other step with one guess
    config = CECConfig(
        guide="every_step", guide_starts="tracked", multi_start="off", guide_plan="optimum"
    )
    ctrl = CECController(scenario, config)  # no multi-start, which also uses the guide's guesses
    calls: list[int] = []
    original = ctrl._tracked_guide_guess
    ctrl._tracked_guide_guess = lambda x, k: calls.append(k) or original(x, k)  # type: ignore[method-assign]
    x = np.array(scenario.initial_state)
    for k in range(6):
        sol = ctrl.solve(x, k)
        assert sol.success
        x = np.asarray(dynamics(x, sol.u, scenario.dt, scenario.plant)).ravel()
    assert calls == [0, 2, 4]
    with pytest.raises(ConfigError, match="guide_stride"):
        CECConfig(guide_stride=0)


@pytest.mark.slow
def test_guide_frees_the_chain_on_a_dense_layout() -> None:
    from torchctrl.metrics import mean_stage_cost
    from torchctrl.random_scenario import random_scenario

    scenario = random_scenario(8)  # four obstacles; the back-off closes two passages
    assert CECConfig().guide_mode(scenario) == "every_step"
    cost = {}
    for guide in ("off", "auto"):
        rollout = simulate(scenario, CECPolicy(scenario, CECConfig(guide=guide)), [0])
        assert int(rollout.collisions.sum()) == 0
        cost[guide] = float(mean_stage_cost(rollout)[0])
    assert cost["auto"] < 0.5 * cost["off"]  # measured: 3.2 against 10.6


@pytest.mark.slow
def test_tracked_guide_lowers_the_cost_where_the_rollout_drifts_off_the_guide() -> None:
    from torchctrl.metrics import mean_stage_cost
    from torchctrl.random_scenario import random_scenario

    scenario = random_scenario(11)  # three obstacles, σ 1.5× the default
    assert CECConfig().guide_mode(scenario) == "every_step"
    cost = {}
    for starts in ("rollout", "both"):
        config = CECConfig(guide_starts=starts)  # type: ignore[arg-type]
        rollout = simulate(scenario, CECPolicy(scenario, config), [0])
        assert int(rollout.collisions.sum()) == 0
        cost[starts] = float(mean_stage_cost(rollout)[0])
    assert cost["both"] < 0.85 * cost["rollout"]  # measured: 2.30 against 3.06


def test_seed_by_seed_closed_loop_equals_the_batched_one_and_counts_every_solve() -> None:
    from torchctrl.cec.closed_loop import simulate_cec
    from torchctrl.parallel import ParallelConfig

    scenario, config = preset("seed"), CECConfig(horizon=8)
    batched = CECPolicy(scenario, config)
    reference = simulate(scenario, batched, [3, 4, 5], steps=25)
    for where in (None, ParallelConfig(workers=2)):
        rollout, stats = simulate_cec(scenario, config, [3, 4, 5], where, steps=25)
        assert rollout.seeds == (3, 4, 5)
        assert torch.equal(rollout.states, reference.states)
        assert torch.equal(rollout.controls, reference.controls)
        assert stats["solves"] == 75 and sum(stats["status_counts"].values()) == 75
        assert stats["status_counts"] == dict(batched.counts)


def test_the_scenarios_seeds_share_one_pool_and_keep_their_own_trajectories() -> None:
    from torchctrl.cec.closed_loop import simulate_cec_scenarios
    from torchctrl.parallel import ParallelConfig

    config = CECConfig(horizon=8)
    scenarios = [preset("seed"), preset("course2025")]
    runs = simulate_cec_scenarios(scenarios, config, [3, 4], ParallelConfig(workers=2), steps=20)
    assert len(runs) == 2
    for scenario, (rollout, stats) in zip(scenarios, runs, strict=True):
        alone = simulate(scenario, CECPolicy(scenario, config), [3, 4], steps=20)
        assert rollout.scenario == scenario and rollout.seeds == (3, 4)
        assert torch.equal(rollout.states, alone.states)
        assert stats["solves"] == 40
    assert not torch.equal(runs[0][0].states, runs[1][0].states)  # the two plants differ


@pytest.mark.slow
def test_seed_tasks_on_ray_give_the_local_trajectories() -> None:
    ray = pytest.importorskip("ray")
    from torchctrl.cec.closed_loop import simulate_cec
    from torchctrl.parallel import ParallelConfig

    scenario = preset("course2025")
    local, _ = simulate_cec(scenario, None, [0, 1, 2], steps=30)
    try:
        on_ray, _ = simulate_cec(scenario, None, [0, 1, 2], ParallelConfig("ray", 2), steps=30)
    finally:
        ray.shutdown()
    assert torch.equal(on_ray.states, local.states)


def test_clone_shares_the_compiled_nlp_and_nothing_else() -> None:
    scenario = preset("seed")
    ctrl = CECController(scenario, CECConfig(horizon=6))
    first = ctrl.solve(np.array(scenario.initial_state), 0)
    twin = ctrl.clone()
    assert twin.nlp is ctrl.nlp and twin.config == ctrl.config
    assert sum(twin.counts.values()) == 0 and sum(ctrl.counts.values()) == 1
    again = twin.solve(np.array(scenario.initial_state), 1)  # cold: no previous plan of its own
    assert not again.warm and ctrl.solve(np.array(scenario.initial_state), 1).warm
    np.testing.assert_allclose(twin.solve(first.plan_x[0], 0, "cold").u, first.u, atol=1e-6)
    with pytest.raises(ValueError, match="^nlp:"):
        CECController(scenario, CECConfig(horizon=7), nlp=ctrl.nlp)
