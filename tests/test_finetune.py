"""Closed-loop fine-tuning: the differentiable rollout's gradient, the keep rule, resume."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from torchctrl.distill.config import NetworkConfig
from torchctrl.distill.finetune import (
    FinetuneConfig,
    barrier_margin,
    closed_loop_loss,
    existing_policy,
    finetune,
    finetune_and_export,
    mlp_state_payload,
    training_record,
    validation_warning,
)
from torchctrl.distill.network import MLPPolicy
from torchctrl.metrics import colliding_seeds
from torchctrl.metrics import mean_stage_cost_of as mean_stage_cost
from torchctrl.model import dynamics, error_state, other_plant, reference_state, stage_cost
from torchctrl.scenario import ConfigError, preset
from torchctrl.sim import simulate


def _tiny_policy(scenario, seed=0):
    torch.manual_seed(seed)
    return MLPPolicy(scenario, NetworkConfig(ref_offsets=(0, 2), hidden=(6,)))


def _near_the_obstacle(noise_seed):
    """Seed scenario, a float64 tiny policy, two starts next to the obstacle at (1, 2) (so the
    barrier is active), 6 steps of noise, the second draw on the other plant."""
    scenario = preset("seed")
    policy = _tiny_policy(scenario).double()
    x0 = torch.tensor([[1.0, 1.05, 1.0], [0.8, 1.2, 0.3]], dtype=torch.float64)
    gen = torch.Generator().manual_seed(noise_seed)
    noise = 0.04 * torch.randn(2, 6, 3, generator=gen).double()
    return scenario, policy, x0, noise, torch.tensor([False, True])


def _step(policy, scenario, noise, other, x, k):
    """(u_k, x_{k+1}) of each draw of a :func:`_near_the_obstacle` batch on its own plant."""
    u = policy.act(x, torch.full((x.shape[0],), k, dtype=torch.int64))
    alt = dynamics(x, u, scenario.dt, other_plant(scenario.plant), noise[:, k])
    own = dynamics(x, u, scenario.dt, scenario.plant, noise[:, k])
    return u, torch.where(other.reshape(-1, 1), alt, own)


@pytest.mark.parametrize("chance_z", [None, 3.0])
def test_gradient_matches_finite_differences(chance_z):
    scenario, policy, x0, noise, other = _near_the_obstacle(1)

    def loss() -> torch.Tensor:
        cost, barrier, _ = closed_loop_loss(
            policy, scenario, x0, noise, other, 0.3, 50.0, chance_z=chance_z
        )
        return cost + barrier

    barrier = closed_loop_loss(policy, scenario, x0, noise, other, 0.3, 50.0, chance_z=chance_z)[1]
    assert barrier.item() > 0
    policy.zero_grad()
    loss().backward()
    for param in policy.net.parameters():
        flat, grad = param.data.view(-1), param.grad.view(-1)
        for i in range(0, flat.numel(), max(1, flat.numel() // 4)):
            saved = float(flat[i])
            flat[i] = saved + 1e-6
            up = loss().item()
            flat[i] = saved - 1e-6
            down = loss().item()
            flat[i] = saved
            numeric = (up - down) / 2e-6
            assert abs(numeric - float(grad[i])) <= 1e-5 * max(1.0, abs(numeric))


def test_truncated_windows_keep_the_loss_and_cut_the_gradient_at_their_edges():
    scenario, policy, x0, noise, other = _near_the_obstacle(2)

    def value_and_grad(window):
        policy.zero_grad()
        cost, barrier, _ = closed_loop_loss(
            policy, scenario, x0, noise, other, 0.3, 50.0, window=window
        )
        (cost + barrier).backward()
        grad = torch.cat([p.grad.reshape(-1) for p in policy.parameters()]).clone()
        return (cost + barrier).item(), grad

    full, full_grad = value_and_grad(None)
    whole, whole_grad = value_and_grad(6)
    cut, cut_grad = value_and_grad(2)
    assert full == whole == cut
    torch.testing.assert_close(whole_grad, full_grad)
    assert (cut_grad - full_grad).abs().max() > 1e-6 * full_grad.abs().max()

    def step(x, k):
        return _step(policy, scenario, noise, other, x, k)

    # window 1: each action's gradient reaches only the next state's cost and barrier, so it
    # is the sum over k of one-step losses from the (constant) visited state x_k at time k
    with torch.no_grad():
        states = [x0]
        for k in range(5):
            states.append(step(states[-1], k)[1])
    _, one_grad = value_and_grad(1)
    obstacles = torch.tensor(
        [[o.x, o.y, o.radius + scenario.robot_radius] for o in scenario.obstacles]
    ).double()
    policy.zero_grad()
    total = 0.0
    for k, x in enumerate(states):
        u, nxt = step(x, k)
        ref = reference_state(scenario, torch.tensor([k]))[0].double().expand(2, 3)
        total = total + stage_cost(error_state(x, ref), u, scenario.cost).mean()
        gap = torch.cdist(nxt[:, :2], obstacles[:, :2]) - obstacles[:, 2]
        total = total + (50.0 * torch.relu(0.3 - gap).square()).sum(dim=1).mean()
    (total / 6).backward()
    manual = torch.cat([p.grad.reshape(-1) for p in policy.parameters()])
    torch.testing.assert_close(one_grad, manual)


def test_chance_barrier_is_the_batch_quantile_shortfall_of_the_clearance():
    scenario, policy, x0, noise, other = _near_the_obstacle(3)
    z, weight = 2.0, 50.0
    _, barrier, _ = closed_loop_loss(
        policy, scenario, x0, noise, other, 99.0, weight, chance_z=z
    )  # the margin (99 m) must not matter
    centres = torch.tensor([[o.x, o.y] for o in scenario.obstacles], dtype=torch.float64)
    keep_out = [o.radius + scenario.robot_radius for o in scenario.obstacles]
    expected, x = 0.0, x0
    with torch.no_grad():
        for k in range(noise.shape[1]):
            x = _step(policy, scenario, noise, other, x, k)[1]
            for centre, rho in zip(centres, keep_out, strict=True):
                gap = (x[:, :2] - centre).norm(dim=1) - rho  # both draws' clearance
                expected += weight * max(0.0, z * float(gap.std()) - float(gap.mean())) ** 2
    assert expected > 0
    assert barrier.item() == pytest.approx(expected / noise.shape[1], rel=1e-9)
    far = closed_loop_loss(policy, scenario, x0, noise, other, 0.3, weight, chance_z=-50.0)[1]
    assert far.item() == 0.0  # z·s − μ < 0 everywhere: the constraint is slack


def test_mean_stage_cost_of_the_reference_is_its_control_effort():
    scenario = preset("seed")
    steps = 5
    from torchctrl.model import reference_state

    states = reference_state(scenario, torch.arange(steps + 1))[None]  # on the reference
    controls = torch.tensor([[[0.5, 0.2]] * steps], dtype=torch.float64)
    expected = 0.5**2 * scenario.cost.R[0] + 0.2**2 * scenario.cost.R[1]
    assert float(mean_stage_cost(states, controls, scenario)[0]) == pytest.approx(expected)


def test_barrier_margin_grows_with_the_noise():
    scenario = preset("seed")
    louder = dataclasses.replace(scenario, noise_std=tuple(2 * s for s in scenario.noise_std))
    assert barrier_margin(louder, 1e-3) == pytest.approx(2 * barrier_margin(scenario, 1e-3))
    assert barrier_margin(scenario, 1e-4) > barrier_margin(scenario, 1e-3)


def _quick_config(**changes):
    base = {
        "iterations": 4,
        "batch": 8,
        "steps": 30,
        "lr": 3e-3,
        "val_seeds": 4,
        "val_every": 2,
    }
    return FinetuneConfig(**{**base, **changes})


def test_a_colliding_start_is_never_replaced_by_a_colliding_update():
    from torchctrl.scenario import Obstacle

    # a network that drives straight ahead at full speed, into an obstacle 0.9 m ahead
    scenario = dataclasses.replace(preset("seed"), obstacles=(Obstacle(1.3, 0.9, 0.5),))
    start = _tiny_policy(scenario)
    with torch.no_grad():
        start.net[-1].weight.zero_()
        start.net[-1].bias.copy_(torch.tensor([5.0, 0.0]))
    result = finetune(start, _quick_config(), scenario, progress=False)
    assert all(not h["kept"] for h in result.history)
    assert all(h["val"]["colliding_seeds"] > 0 for h in result.history)
    assert result.selected_iteration == 0 and not result.passed
    record = training_record(result, _quick_config())
    assert record["kept_passed_validation"] is False
    hits = result.history[0]["val"]["runs"]["exact@1"]["colliding_seeds"]
    warning = validation_warning(record, "mlp.pt")
    assert warning is not None and "no fine-tuned network passed validation in 4 updates" in warning
    assert "mlp.pt holds the starting network" in warning and f"exact@1: {hits}" in warning
    for a, b in zip(result.policy.state_dict().values(), start.state_dict().values(), strict=True):
        assert torch.equal(a, b)


def test_without_obstacles_it_lowers_the_validation_cost_and_resumes_exactly(tmp_path):
    scenario = dataclasses.replace(preset("seed"), obstacles=(), name="free")
    start = _tiny_policy(scenario, seed=3)
    config = _quick_config()
    full = finetune(start, config, scenario, progress=False)
    assert full.history[0]["kept"] and full.selected_iteration > 0
    assert full.passed and validation_warning(training_record(full, config)) is None
    assert min(h["val"]["score"] for h in full.history[1:]) < full.history[0]["val"]["score"]
    # interrupted after the first validation, then resumed from its checkpoint
    ckpt = tmp_path / "ft.ckpt"

    def stop_at_two(record):
        if record["iteration"] == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        finetune(
            start, config, scenario, checkpoint=ckpt, progress=False, on_validation=stop_at_two
        )
    resumed = finetune(start, config, scenario, checkpoint=ckpt, resume=True, progress=False)
    for a, b in zip(
        resumed.policy.state_dict().values(), full.policy.state_dict().values(), strict=True
    ):
        assert torch.equal(a, b)
    with pytest.raises(ConfigError, match="different"):
        finetune(
            start, _quick_config(lr=1e-3), scenario, checkpoint=ckpt, resume=True, progress=False
        )


def test_a_better_policy_already_at_the_output_is_kept(tmp_path):
    import json

    scenario = dataclasses.replace(preset("seed"), obstacles=(), name="free")
    task = tmp_path / "free.json"
    task.write_text(json.dumps(scenario.to_dict()))
    start = tmp_path / "start.state.pt"
    torch.save(mlp_state_payload(_tiny_policy(scenario, seed=3)), str(start))
    out = tmp_path / "mlp.pt"
    config = _quick_config(scenario=str(task))
    first = finetune_and_export(start, out, config, progress=False)
    assert "kept_existing" not in first and first["warning"] is None
    trained = out.read_bytes()
    assert existing_policy(out, scenario) is not None
    assert existing_policy(out, preset("seed")) is None  # another task: nothing to compare
    # no updates: the new network is the start, which validates dearer than the file there
    again = finetune_and_export(start, out, _quick_config(scenario=str(task), iterations=0),
                                progress=False)  # fmt: skip
    kept = again["kept_existing"]
    assert (
        kept["validation"]["passed"]
        and kept["validation"]["score"] < kept["new_validation"]["score"]
    )
    assert kept["validation"]["score"] == pytest.approx(first["kept_validation"]["score"])
    assert out.read_bytes() == trained
    assert "is the policy that was already there" in again["warning"]
    # keep_better = False exports the new network over it
    config = _quick_config(scenario=str(task), iterations=0, keep_better=False)
    replaced = finetune_and_export(start, out, config, progress=False)
    assert "kept_existing" not in replaced and out.read_bytes() != trained
    with pytest.raises(ConfigError, match="keep_better"):
        FinetuneConfig(keep_better="yes")  # type: ignore[arg-type]


def test_the_thread_count_changes_no_weight_and_is_restored():
    from torchctrl.scenario import Obstacle

    # near an obstacle, so that the barrier's gradient is in the sums too
    scenario = dataclasses.replace(preset("seed"), obstacles=(Obstacle(1.0, 1.2, 0.3),))
    before = torch.get_num_threads()
    results = [
        finetune(_tiny_policy(scenario, seed=1), _quick_config(batch=64, threads=t), scenario,
                 progress=False)
        for t in (1, 2)
    ]  # fmt: skip
    assert torch.get_num_threads() == before
    one, two = (r.policy.state_dict() for r in results)
    assert all(torch.equal(one[key], two[key]) for key in one)
    assert [h["val"]["score"] for h in results[0].history] == [
        h["val"]["score"] for h in results[1].history
    ]


def test_validation_agrees_with_the_simulator():
    scenario = preset("seed")
    policy = _tiny_policy(scenario)
    with torch.no_grad():
        rollout = simulate(scenario, policy, range(3))
    per_seed = mean_stage_cost(rollout.states, rollout.controls, scenario)
    by_hand = []
    from torchctrl.model import error_state, reference_state, stage_cost

    for b in range(3):
        total = 0.0
        for k in range(rollout.controls.shape[1]):
            err = error_state(rollout.states[b, k], reference_state(scenario, torch.tensor(k)))
            total += float(stage_cost(err, rollout.controls[b, k], scenario.cost))
        by_hand.append(total / rollout.controls.shape[1])
    assert per_seed.tolist() == pytest.approx(by_hand, rel=1e-12)


def test_config_refuses_an_unknown_safety_term_and_a_negative_contact_weight():
    with pytest.raises(ConfigError, match="safety"):
        FinetuneConfig(safety="cvar")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="contact_weight"):
        FinetuneConfig(contact_weight=-1.0)
    assert FinetuneConfig(contact_weight=0.0, safety="chance").contact_weight == 0.0


def _straight_into_an_obstacle(tmp_path, name="ahead"):
    """A 30-step task with an obstacle 1.6 m ahead of the start, its file, and the state file of
    a network that drives straight ahead at full speed (it collides in every seed)."""
    import json

    from torchctrl.scenario import Obstacle

    scenario = dataclasses.replace(
        preset("seed"), obstacles=(Obstacle(1.3, 1.6, 0.5),), episode_steps=30, name=name
    )
    task = tmp_path / f"{name}.json"
    task.write_text(json.dumps(scenario.to_dict()))
    start = _tiny_policy(scenario)
    with torch.no_grad():
        start.net[-1].weight.zero_()
        start.net[-1].bias.copy_(torch.tensor([5.0, 0.0]))
    state = tmp_path / "start.state.pt"
    torch.save(mlp_state_payload(start), str(state))
    return scenario, task, state


def test_a_start_that_fails_validation_is_exported_behind_the_shield(tmp_path):
    from torchctrl.distill.network import SHIELDED_KIND
    from torchctrl.export import load_policy

    scenario, task, state = _straight_into_an_obstacle(tmp_path)
    config = _quick_config(scenario=str(task), iterations=0)
    summary = finetune_and_export(state, tmp_path / "mlp.pt", config, progress=False)
    bare, shielded = summary["kept_validation"], summary["shield_validation"]
    assert not summary["kept_passed_validation"] and bare["runs"]["exact@1"]["colliding_seeds"] == 4
    assert shielded["runs"]["exact@1"]["colliding_seeds"] == 0 and summary["shielded"]
    loaded = load_policy(tmp_path / "mlp.pt")
    assert loaded.meta["kind"] == SHIELDED_KIND
    fallback = loaded.meta["training"]["finetune"]["shield_fallback"]
    assert fallback["chosen"] and fallback["validation"] == shielded
    warning = summary["warning"]
    assert "behind the predictive safety shield" in warning and shielded["passed"]
    assert "which passes validation" in warning
    assert "without it its validation seeds collided (exact@1: 4, exact@1.25: 4" in warning
    # the file is the shielded policy: it keeps clear where the bare network collides
    rollout = simulate(scenario, loaded.module, [0, 1, 2])
    assert not colliding_seeds(rollout).any()
    assert existing_policy(tmp_path / "mlp.pt", scenario) is not None  # keep_better compares it


def test_without_the_fallback_the_failing_start_is_exported_bare(tmp_path):
    from torchctrl.distill.network import KIND
    from torchctrl.export import load_policy

    scenario, task, state = _straight_into_an_obstacle(tmp_path)
    config = _quick_config(scenario=str(task), iterations=0, shield_fallback=False)
    summary = finetune_and_export(state, tmp_path / "mlp.pt", config, progress=False)
    assert not summary["shielded"] and summary["shield_validation"] is None
    assert load_policy(tmp_path / "mlp.pt").meta["kind"] == KIND
    assert "holds the starting network, whose validation seeds collided" in summary["warning"]
    with pytest.raises(ConfigError, match="shield_fallback"):
        FinetuneConfig(shield_fallback=1)  # type: ignore[arg-type]


def test_a_run_where_nothing_passes_gives_up_and_one_that_passes_does_not():
    from torchctrl.scenario import Obstacle

    scenario = dataclasses.replace(preset("seed"), obstacles=(Obstacle(1.3, 0.9, 0.5),))
    start = _tiny_policy(scenario)
    with torch.no_grad():
        start.net[-1].weight.zero_()
        start.net[-1].bias.copy_(torch.tensor([5.0, 0.0]))  # straight into the obstacle
    config = _quick_config(iterations=6, give_up_after=2, retry_lr_factor=None)
    result = finetune(start, config, scenario, progress=False)
    assert [h["iteration"] for h in result.history] == [0, 2] and not result.passed
    warning = validation_warning(training_record(result, config), "mlp.pt")
    assert "in 2 of 6 updates (it stopped there: give_up_after)" in warning
    # by default it first restarts at a smaller step, then gives up two updates after that
    retried = finetune(start, dataclasses.replace(config, retry_lr_factor=0.5), scenario,
                       progress=False)  # fmt: skip
    assert [h["iteration"] for h in retried.history] == [0, 2, 4] and retried.retried_at == 2
    record = training_record(retried, config)
    assert record["retried_at"] == 2 and "at a smaller step at update 2" in validation_warning(
        record, "mlp.pt"
    )
    # a give-up at the last update leaves nothing to restart for
    at_end = dataclasses.replace(config, iterations=2, retry_lr_factor=0.5)
    last = finetune(start, at_end, scenario, progress=False)
    assert [h["iteration"] for h in last.history] == [0, 2] and last.retried_at is None
    # without obstacles the start passes at once: every update runs
    free = dataclasses.replace(scenario, obstacles=(), name="free")
    full = finetune(_tiny_policy(free, seed=3), config, free, progress=False)
    assert [h["iteration"] for h in full.history] == [0, 2, 4, 6] and full.passed
    with pytest.raises(ConfigError, match="give_up_after"):
        FinetuneConfig(give_up_after=0)
    with pytest.raises(ConfigError, match="retry_lr_factor"):
        FinetuneConfig(retry_lr_factor=1.0)


def test_a_restart_goes_back_to_the_start_with_the_smaller_step():
    from torchctrl.distill.finetune import _Run, _update, barrier_margin

    scenario = preset("seed")
    start = _tiny_policy(scenario)
    config = _quick_config()
    run = _Run.begin(start, config, None, False)
    x0 = torch.tensor(scenario.initial_state, dtype=torch.float32).expand(config.batch, 3)
    _update(run, scenario, config, x0, barrier_margin(scenario, 1e-3), None)
    moved = run.policy.state_dict()
    assert any(not torch.equal(moved[k], v) for k, v in start.state_dict().items())
    run.restart(start, 1e-4)
    assert all(torch.equal(run.policy.state_dict()[k], v) for k, v in start.state_dict().items())
    assert run.optimiser.param_groups[0]["lr"] == 1e-4 and run.retried_at == 1


def test_the_start_that_validates_better_is_chosen(tmp_path):
    from torchctrl.distill.finetune import choose_start

    scenario, task, crashing = _straight_into_an_obstacle(tmp_path)
    config = _quick_config(scenario=str(task))
    safe = tmp_path / "slow.state.pt"
    slow = _tiny_policy(scenario)
    with torch.no_grad():
        slow.net[-1].weight.zero_()
        slow.net[-1].bias.copy_(torch.tensor([-5.0, 5.0]))  # v_min, turning away: no contact
    torch.save(mlp_state_payload(slow), str(safe))
    for order in ([crashing, safe], [safe, crashing]):
        chosen, validations = choose_start(order, config)
        assert chosen == safe and set(validations) == {str(crashing), str(safe)}
        assert validations[str(crashing)]["runs"]["exact@1"]["colliding_seeds"] == 4
        assert validations[str(safe)]["colliding_seeds"] == 0
    assert choose_start([crashing], config) == (crashing, {})  # one start: no validation


def _fake_validation(passed, own_hits, all_hits, score):
    runs = {"exact@1": {"colliding_seeds": own_hits, "mean_stage_cost": score}}
    return {"passed": passed, "colliding_seeds": all_hits, "runs": runs, "score": score}


def test_start_note_names_the_chosen_student_and_why():
    from torchctrl.distill.finetune import start_note

    cec = {"passed": True, "score": 2.651, "colliding_seeds": 0,
           "runs": {"exact@1": {"colliding_seeds": 0, "mean_stage_cost": 2.651}}}  # fmt: skip
    gpi = {"passed": False, "score": 1.353, "colliding_seeds": 3,
           "runs": {"exact@1": {"colliding_seeds": 1, "mean_stage_cost": 1.353},
                    "euler@1": {"colliding_seeds": 2, "mean_stage_cost": 1.4}}}  # fmt: skip
    starts = {"ck/mlp_distilled.state.pt": cec, "ck/mlp_gpi.state.pt": gpi}
    summary = {"start": "ck/mlp_distilled.state.pt", "start_validations": starts}
    note = start_note(summary, "`mlp.pt`")
    assert note.startswith("`mlp.pt` was fine-tuned from `mlp_distilled`, the student that")
    assert "`mlp_distilled` passes at a mean stage cost of 2.651" in note
    assert "`mlp_gpi` fails (colliding seeds: exact@1 1, euler@1 2)" in note
    assert start_note({"start": "ck/mlp_distilled.state.pt", "start_validations": {}}) is None


def test_start_order_prefers_the_cheaper_of_two_passing_starts():
    from torchctrl.distill.finetune import _start_order

    scenario = preset("seed")
    clean = _fake_validation(True, 0, 0, 2.65)  # random-2's CEC student: no colliding seed
    cheap = _fake_validation(True, 0, 2, 2.39)  # GPI's: 1 + 1 seeds at 1.25x, inside the rule
    assert _start_order(cheap, scenario) < _start_order(clean, scenario)
    failing = _fake_validation(False, 1, 1, 1.0)  # cheapest of all, but it failed
    assert _start_order(clean, scenario) < _start_order(failing, scenario)
    worse = _fake_validation(False, 0, 3, 0.5)  # among failing starts: fewer hits in all first
    assert _start_order(failing, scenario) < _start_order(worse, scenario)
