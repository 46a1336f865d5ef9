"""The distilled MLP policy: bounds, input contract, rigid-motion invariance, training parts."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from tests.conftest import SMALL_NETWORK, random_mlp_policy
from torchctrl.cec import CECController
from torchctrl.distill.config import DistillConfig, NetworkConfig
from torchctrl.distill.data import LabelledStates, collect_dagger, collect_demonstrations
from torchctrl.distill.features import (
    SceneFeatures,
    feature_names,
    rigid_transform_scene,
    rigid_transform_states,
)
from torchctrl.distill.network import FusedMLPPolicy, MLPPolicy
from torchctrl.distill.train import fit
from torchctrl.scenario import ConfigError, Scenario


def _states(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    states = torch.randn(n, 3, generator=gen) * torch.tensor([2.0, 2.0, 4.0])
    k = torch.randint(-250, 1000, (n,), generator=gen)
    return states, k


def test_config_validation_names_the_field() -> None:
    with pytest.raises(ConfigError, match="^ref_offsets: must start with 0"):
        NetworkConfig(ref_offsets=(1, 2))
    with pytest.raises(ConfigError, match="^ref_offsets: must be strictly increasing"):
        NetworkConfig(ref_offsets=(0, 3, 2))
    with pytest.raises(ConfigError, match="^hidden:"):
        NetworkConfig(hidden=(0,))
    with pytest.raises(ConfigError, match="^activation:"):
        NetworkConfig(activation="sigmoid")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="^val_fraction:"):
        DistillConfig(val_fraction=0.0)
    with pytest.raises(ConfigError, match="^dagger_beta:"):
        DistillConfig(dagger_beta=1.5)
    with pytest.raises(ConfigError, match="^epochs:"):
        DistillConfig(epochs=0)
    with pytest.raises(ConfigError, match="^teacher_collision_risk:"):
        DistillConfig(teacher_collision_risk=0.0)


def test_parameter_count_of_the_default_network(seed_scenario: Scenario) -> None:
    policy = MLPPolicy(seed_scenario)
    assert 2_000 <= policy.n_parameters <= 20_000
    assert len(feature_names(policy.config.ref_offsets, 2)) == policy.features.n_features


def test_features_are_the_robot_frame_quantities(seed_scenario: Scenario) -> None:
    ref = seed_scenario.reference_table()
    feats = SceneFeatures(ref, seed_scenario.obstacle_array(), 0.3, (0, 2))
    state = torch.tensor([[0.5, -1.0, 0.7]])
    k = torch.tensor([103])  # k mod 100 = 3
    f = feats(state, k)[0].double()
    names = feature_names((0, 2), 2)
    by = dict(zip(names, f.tolist(), strict=True))
    c, s = math.cos(0.7), math.sin(0.7)
    rx, ry, a = ref[5]
    dx, dy = rx - 0.5, ry + 1.0
    assert by["ref2_fwd"] == pytest.approx(c * dx + s * dy, abs=1e-5)
    assert by["ref2_left"] == pytest.approx(-s * dx + c * dy, abs=1e-5)
    assert by["head0_fwd"] == pytest.approx(math.cos(ref[3, 2] - 0.7), abs=1e-5)
    assert by["head0_left"] == pytest.approx(math.sin(ref[3, 2] - 0.7), abs=1e-5)
    assert by["clear1"] == pytest.approx(math.hypot(1 - 0.5, 2 + 1.0) - 0.8, abs=1e-5)


@pytest.mark.parametrize("fused", [False, True])
def test_rigid_motion_of_the_whole_scene_gives_the_same_control(
    seed_scenario: Scenario, fused: bool
) -> None:
    policy = random_mlp_policy(seed_scenario)
    angle, shift = 2.1, (-7.5, 3.25)
    ref, obs = rigid_transform_scene(
        seed_scenario.reference_table(), seed_scenario.obstacle_array(), angle, shift
    )
    moved = MLPPolicy(seed_scenario, SMALL_NETWORK, reference_table=ref, obstacles=obs).eval()
    moved.load_state_dict(
        policy.state_dict()
        | {
            k: v
            for k, v in moved.state_dict().items()
            if k.startswith("features.") or k == "reference"
        }
    )
    states, k = _states(300)
    with torch.no_grad():
        if fused:
            policy, moved = FusedMLPPolicy(policy).eval(), FusedMLPPolicy(moved).eval()
        u = policy(states, k)
        u_moved = moved(rigid_transform_states(states, angle, shift), k)
    torch.testing.assert_close(u_moved, u, atol=2e-5, rtol=0)
    # and the scene really moved: the same world state gives a different control
    assert (moved(states, k) - u).abs().max() > 1e-2


@pytest.mark.parametrize("fused", [False, True])
def test_output_always_inside_the_bounds(seed_scenario: Scenario, fused: bool) -> None:
    policy = random_mlp_policy(seed_scenario, scale=50.0)  # saturating weights
    module = torch.jit.script(FusedMLPPolicy(policy) if fused else policy)
    states, k = _states(2000)
    absurd = torch.tensor(
        [
            [1e6, -1e6, 1e6],
            [3e30, 3e30, -3e30],
            [-1e38, 1e38, 0.0],
            [0.0, 0.0, 1e20],
            [1.0, 2.0, 0.0],
            [-2.0, -2.0, 0.0],
        ]
    )
    states = torch.cat([states * 100, states, absurd])
    k = torch.cat([k, k, torch.tensor([0, -(2**62), 2**62, 7, 10, 55])])
    with torch.no_grad():
        u = module(states, k)
    assert torch.isfinite(u).all()
    low = torch.tensor(seed_scenario.control_low)
    high = torch.tensor(seed_scenario.control_high)
    assert (u >= low).all() and (u <= high).all()
    # the saturating network really reaches both ends of both bounds
    assert (u[:, 0] < 0.11).any() and (u[:, 0] > 0.99).any()
    assert (u[:, 1] < -0.99).any() and (u[:, 1] > 0.99).any()
    # one row alone = that row in the batch
    for row in (0, 5, 4001):
        torch.testing.assert_close(
            module(states[row : row + 1], k[row : row + 1]), u[row : row + 1]
        )


@pytest.mark.parametrize("fused", [False, True])
def test_nan_and_bad_inputs_are_rejected(seed_scenario: Scenario, fused: bool) -> None:
    policy = random_mlp_policy(seed_scenario)
    module = torch.jit.script(FusedMLPPolicy(policy) if fused else policy)
    with pytest.raises(Exception, match="NaN"):
        module(torch.tensor([[math.nan, 0.0, 0.0]]), torch.tensor([0]))
    with pytest.raises(Exception, match="NaN or infinite"):
        module(torch.tensor([[0.0, 0.0, math.inf]]), torch.tensor([0]))
    with pytest.raises(Exception, match="state must be float32"):
        module(torch.zeros(1, 3, dtype=torch.float64), torch.tensor([0]))
    with pytest.raises(Exception, match=r"k must have shape \[B\]"):
        module(torch.zeros(2, 3), torch.tensor([0]))


def test_fused_module_equals_the_plain_one(seed_scenario: Scenario) -> None:
    for activation in ("silu", "tanh", "relu"):
        cfg = NetworkConfig(ref_offsets=(0, 1, 2, 5, 9), hidden=(24, 12), activation=activation)
        policy = random_mlp_policy(seed_scenario, cfg, scale=2.0)
        states, k = _states(500, seed=3)
        fused = FusedMLPPolicy(policy)
        with torch.no_grad():
            expected = policy(states, k)
            # a large batch (one embedding_bag) and small ones (the few-ops path)
            torch.testing.assert_close(fused(states, k), expected, atol=2e-5, rtol=0)
            small = torch.cat([fused(states[i : i + 20], k[i : i + 20]) for i in range(0, 500, 20)])
            torch.testing.assert_close(small, expected, atol=2e-5, rtol=0)
            assert fused.small_batch >= 20 and states.shape[0] > fused.small_batch


def test_labelled_states_roundtrip_and_aggregation(tmp_path) -> None:  # type: ignore[no-untyped-def]
    a = LabelledStates(
        torch.randn(5, 3), torch.arange(5), torch.rand(5, 2), torch.tensor([0, 0, 1, 1, 1])
    )
    b = LabelledStates(
        torch.randn(3, 3), torch.arange(3), torch.rand(3, 2), torch.tensor([4, 4, 5])
    )
    c = a.concat(b)
    assert len(c) == 8 and c.n_episodes == 4
    assert c.episode.tolist() == [0, 0, 1, 1, 1, 2, 2, 3]
    c.save(tmp_path / "d.pt")
    d = LabelledStates.load(tmp_path / "d.pt")
    torch.testing.assert_close(d.states, c.states)
    assert d.episode.tolist() == c.episode.tolist()
    with pytest.raises(ValueError, match="NaN"):
        LabelledStates(
            torch.full((1, 3), math.nan),
            torch.zeros(1, dtype=torch.int64),
            torch.zeros(1, 2),
            torch.zeros(1, dtype=torch.int64),
        )


@pytest.fixture(scope="module")
def short_demos() -> tuple[Scenario, LabelledStates]:
    scenario = Scenario(episode_steps=40)
    demos = collect_demonstrations(
        [scenario], episodes=4, steps=40, seed=1, workers=1, progress=False
    )
    return scenario, demos


def test_demonstrations_are_cec_solves(short_demos: tuple[Scenario, LabelledStates]) -> None:
    scenario, demos = short_demos
    assert len(demos) > 150 and demos.n_episodes == 4  # 4 × 40, minus unconverged labels
    assert demos.info["source"] == "cec_demos" and demos.info["scenario"] == "seed"
    # the first state of an episode is labelled by a cold CEC solve ... (of the float64 state
    # the CEC saw: a cold solve near a bifurcation may fall back to IPOPT and land elsewhere
    # from the float32 copy stored for training)
    from torchctrl.cec.demos import DemoConfig, generate_demos

    raw = generate_demos(
        DemoConfig(scenario="seed", episodes=4, steps=40, seed=1, workers=1),
        scenario=scenario,
        progress=False,
    )
    torch.testing.assert_close(demos.states[0], raw.state[0].float())
    cec = CECController(scenario)
    k0 = int(demos.k[0])
    sol = cec.solve(raw.state[0].numpy(), k0)
    np.testing.assert_allclose(demos.controls[0].numpy(), sol.u, atol=1e-4)
    # ... the next by the warm-started solve that follows it
    assert int(demos.k[1]) == k0 + 1
    sol = cec.solve(raw.state[1].numpy(), k0 + 1)
    np.testing.assert_allclose(demos.controls[1].numpy(), sol.u, atol=1e-3)


def test_behaviour_cloning_fits_the_demonstrations(
    short_demos: tuple[Scenario, LabelledStates],
) -> None:
    scenario, demos = short_demos
    config = DistillConfig(epochs=150, patience=0, batch_size=64, lr=1e-2, val_fraction=0.25)
    policy = MLPPolicy(scenario, SMALL_NETWORK)
    with torch.no_grad():
        before = float((policy(demos.states, demos.k) - demos.controls).abs().mean())
        scaled = policy.from_control(policy(demos.states, demos.k)) - policy.from_control(
            demos.controls
        )
        before_loss = float(scaled.square().sum(dim=1).mean())
    result, step = fit(policy, demos, config, torch.Generator().manual_seed(0), progress=False)
    assert step == 150 and result.n_val + result.n_train == len(demos)
    episode_sizes = sorted(int((demos.episode == e).sum()) for e in torch.unique(demos.episode))
    assert result.n_val in episode_sizes  # one whole episode of four is held out
    with torch.no_grad():
        after = float((policy(demos.states, demos.k) - demos.controls).abs().mean())
    assert after < 0.5 * before
    assert result.val_loss < 0.5 * before_loss  # also better on the held-out episode


@pytest.mark.slow
def test_dagger_labels_are_the_same_here_in_local_processes_and_on_ray(
    short_demos: tuple[Scenario, LabelledStates],
) -> None:
    ray = pytest.importorskip("ray")
    from torchctrl.parallel import ParallelConfig

    scenario, _ = short_demos
    learner = torch.jit.script(random_mlp_policy(scenario))
    runs = {}
    for name, where in (
        ("here", None),
        ("local", ParallelConfig(workers=2)),
        ("ray", ParallelConfig(backend="ray", workers=2)),
    ):
        try:
            runs[name], _ = collect_dagger(
                [scenario, scenario], learner, [5, 6], 0.5, progress=False, parallel=where
            )
        finally:
            ray.shutdown()
    assert runs["here"].episode.unique().tolist() == [0, 1, 2, 3]
    for other in ("local", "ray"):
        for field in ("states", "k", "controls", "episode"):
            assert torch.equal(getattr(runs[other], field), getattr(runs["here"], field))


def test_one_pool_over_the_rounds_gives_each_rounds_own_labels(
    short_demos: tuple[Scenario, LabelledStates],
) -> None:
    from torchctrl.distill.data import dagger_pool
    from torchctrl.parallel import ParallelConfig

    scenario, _ = short_demos
    learners = [torch.jit.script(random_mlp_policy(scenario, scale=s)) for s in (1.0, 3.0)]
    scenarios, where = [scenario, scenario], ParallelConfig(workers=2)
    alone = [collect_dagger(scenarios, one, [5, 6], 0.5, progress=False)[0] for one in learners]
    with dagger_pool(scenarios, 0.5, None, where) as pool:
        pooled = [
            collect_dagger(scenarios, one, [5, 6], 0.5, progress=False, pool=pool)[0]
            for one in learners
        ]
        with pytest.raises(ValueError, match="^pool: not a dagger_pool"):
            collect_dagger(scenarios, learners[0], [5], 0.0, progress=False, pool=pool)
    assert not torch.equal(alone[0].states, alone[1].states)  # the rounds' learners differ
    for mine, theirs in zip(pooled, alone, strict=True):
        for field in ("states", "k", "controls", "episode"):
            assert torch.equal(getattr(mine, field), getattr(theirs, field)), field
    with pytest.raises(RuntimeError, match="inside a with block"):
        collect_dagger(scenarios, learners[0], [5], 0.5, progress=False, pool=pool)


def test_dagger_rollout_is_driven_by_the_learner_and_labelled_by_the_cec(
    short_demos: tuple[Scenario, LabelledStates],
) -> None:
    scenario, _ = short_demos
    learner = torch.jit.script(random_mlp_policy(scenario))
    data, rollouts = collect_dagger([scenario], learner, [5], beta=0.0, progress=False)
    rollout = rollouts[0]
    with torch.no_grad():
        applied = learner(rollout.states[0, :-1].float(), torch.arange(40))
    torch.testing.assert_close(rollout.controls[0].float(), applied)
    assert len(data) <= 40 and len(data) > 30  # only converged solves are kept
    # labels are the CEC's warm-started solves along the learner's trajectory
    cec = CECController(scenario)
    for i in range(3):
        sol = cec.solve(rollout.states[0, i].float().double().numpy(), i)  # as the policy sees it
        if i in data.k.tolist():
            j = data.k.tolist().index(i)
            np.testing.assert_allclose(data.controls[j].numpy(), sol.u, atol=1e-3)
    assert (data.controls != applied[data.k]).any()
    # β = 1: the CEC drives, so the applied controls are the labels
    data1, rollouts1 = collect_dagger([scenario], learner, [5], beta=1.0, progress=False)
    torch.testing.assert_close(rollouts1[0].controls[0, data1.k].float(), data1.controls)


def test_dagger_labelling_runs_in_a_pool_only_where_the_labels_are_costly() -> None:
    from torchctrl.cec import CECConfig
    from torchctrl.scenario import Obstacle, preset

    config, teacher = DistillConfig(workers=2), CECConfig()
    seed = preset("seed")  # the guide is off: labels are cheap, a pool per round is not worth it
    assert config.labelling([seed], teacher).workers == 1
    assert config.labelling([seed]).workers == 1
    narrow = seed.replace(obstacles=(Obstacle(0.0, 2.0, 0.5), Obstacle(2.0, 2.0, 0.5)))
    assert teacher.guide_mode(narrow) == "every_step"  # two NLP solves or more per label
    assert config.labelling([seed, narrow], teacher).workers == 2
    assert DistillConfig(workers=1).labelling([narrow], teacher).workers == 1


def test_the_cecs_reference_summary_on_workers_is_the_in_process_one() -> None:
    from torchctrl.cec import CECConfig, CECPolicy
    from torchctrl.distill.train import cec_summary, closed_loop_summary
    from torchctrl.parallel import ParallelConfig
    from torchctrl.scenario import preset

    config = CECConfig(horizon=8)
    scenarios = [preset(name).replace(episode_steps=30) for name in ("seed", "course2025")]
    seeds = [5, 6, 7]
    batched = closed_loop_summary("cec", [(sc, CECPolicy(sc, config)) for sc in scenarios], seeds)
    pooled = cec_summary(scenarios, config, seeds, ParallelConfig(workers=2))
    assert pooled["per_scenario"] == batched["per_scenario"] and pooled["mean"] == batched["mean"]
    assert set(pooled["per_scenario"]) == {"seed", "course2025"}
    for mine, theirs in zip(pooled["rollouts"], batched["rollouts"], strict=True):
        assert mine.seeds == (5, 6, 7) and torch.equal(mine.states, theirs.states)


def test_dagger_patience_rule() -> None:
    from torchctrl.distill.train import _patience_ran_out

    assert not _patience_ran_out([], 2) and not _patience_ran_out([1.0, 2.0], 2)
    assert _patience_ran_out([1.0, 2.0, 1.0], 2)  # equal to the best is no improvement
    assert not _patience_ran_out([1.0, 2.0, 0.9], 2)
    assert not _patience_ran_out([1.0, 2.0, 3.0, 4.0], 0)  # 0: every round runs
    with pytest.raises(ConfigError, match="^dagger_patience:"):
        DistillConfig(dagger_patience=-1)


def test_dagger_stops_when_its_patience_runs_out_and_keeps_the_best_phase(
    tmp_path, short_demos: tuple[Scenario, LabelledStates]
) -> None:  # type: ignore[no-untyped-def]
    from torchctrl.distill.train import _patience_ran_out, distill, score_against

    _, demos = short_demos
    path = tmp_path / "short.toml"
    path.write_text('base = "seed"\nepisode_steps = 40\n')
    config = DistillConfig(
        scenarios=(str(path),), network=SMALL_NETWORK, dagger_rounds=4, dagger_seeds=1,
        dagger_patience=1, eval_seeds=2, safety_seeds=0, epochs=3, batch_size=64,
    )  # fmt: skip
    threads = torch.get_num_threads()
    torch.set_num_threads(2)  # not config.threads (1)
    try:
        result = distill(config, demos, logdir=tmp_path / "runs", progress=False)
        assert torch.get_num_threads() == 2  # config.threads held only for the call
    finally:
        torch.set_num_threads(threads)
    scores = [score_against(e, result.cec_eval) for e in result.evals]
    ran = len(result.phases)
    assert ran == len(scores) and [p.name for p in result.phases][:2] == ["bc", "dagger1"]
    assert not any(_patience_ran_out(scores[:i], 1) for i in range(ran))
    assert ran == config.dagger_rounds + 1 or _patience_ran_out(scores, 1)
    assert result.selected == int(np.argmin(scores))
