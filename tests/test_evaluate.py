"""The evaluator: the policy door, latency measurement, kinematic and MuJoCo scoring of any policy."""

from __future__ import annotations

import time

import pytest
import torch

from torchctrl.evaluate import measure_latencies, measure_latency
from torchctrl.policies import ProportionalPolicy
from torchctrl.scenario import preset
from torchctrl.sim import simulate


class _Slow(torch.nn.Module):
    """The baseline plus a 0.5 ms busy wait: a policy that is known to be slower."""

    def __init__(self, inner: torch.nn.Module) -> None:
        super().__init__()
        self.inner = inner

    def forward(self, state: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        end = time.perf_counter() + 5e-4
        while time.perf_counter() < end:
            pass
        return self.inner(state, k)


def test_latencies_are_interleaved_and_ordered() -> None:
    scenario = preset("seed")
    fast = ProportionalPolicy(scenario)
    rollout = simulate(scenario, fast, [0], steps=20)
    threads = torch.get_num_threads()
    lat = measure_latencies(
        {"fast": (fast, rollout), "slow": (_Slow(fast), rollout)}, calls=60, rounds=3, warmup=5
    )
    assert torch.get_num_threads() == threads  # restored
    assert set(lat) == {"fast", "slow"}
    for rec in lat.values():
        assert rec["threads"] == 1.0
        assert 0 < rec["median"] <= rec["p95"] <= rec["max"]
    # the busy wait bounds the slow policy from below; the order (not a time limit on the fast
    # one) is what interleaving guarantees, however loaded the machine is
    assert lat["slow"]["median"] >= 500.0
    assert lat["slow"]["median"] > lat["fast"]["median"]
    one = measure_latency(fast, rollout, calls=30, warmup=5, threads=2)
    assert one["threads"] == 2.0 and one["median"] > 0
    assert torch.get_num_threads() == threads


# --------------------------------------------------------------------------- the policy door
def test_every_kind_of_policy_enters_through_as_policy(tmp_path) -> None:
    from torchctrl.cec import CECPolicy
    from torchctrl.export import PolicyFileError, load_policy, policy_meta, save_policy
    from torchctrl.sim import as_policy

    scenario = preset("seed")
    path = tmp_path / "base.pt"
    save_policy(ProportionalPolicy(scenario), path, policy_meta("baseline", scenario, {}))
    module = ProportionalPolicy(scenario)
    cases = {
        "baseline": as_policy("baseline", scenario),
        "baseline:base": as_policy(path),
        "baseline:base ": as_policy(load_policy(path), name="baseline:base "),
        "ProportionalPolicy": as_policy(module),
        "mine": as_policy(("mine", module)),
        "cec": as_policy(CECPolicy(scenario, record=False)),
        "built-in cec": as_policy("cec", scenario, name="built-in cec"),
        "<lambda>": as_policy(lambda s, k: module(s, k)),
    }
    unknown = {"ProportionalPolicy", "mine", "<lambda>"}  # they carry no scenario of their own
    for name, named in cases.items():
        assert named.name == name and callable(named.policy)
        assert named.trained_for == (None if name in unknown else scenario)
    with pytest.raises(ValueError, match="^policy: 'nothing'"):
        as_policy("nothing", scenario)
    with pytest.raises(ValueError, match="^policy: 'baseline' is built from a scenario"):
        as_policy("baseline")
    with pytest.raises(TypeError, match="^policy:"):
        as_policy(3.0)
    with pytest.raises(PolicyFileError):
        as_policy(tmp_path / "missing.pt")


def test_a_file_and_the_same_module_in_memory_score_the_same(tmp_path) -> None:
    from torchctrl.evaluate import evaluate_policy
    from torchctrl.export import policy_meta, save_policy

    scenario = preset("seed").replace(episode_steps=30)
    path = tmp_path / "base.pt"
    save_policy(ProportionalPolicy(scenario), path, policy_meta("baseline", scenario, {}))
    (from_file,), (ro_file,) = evaluate_policy(str(path), [scenario], [3, 4], latency_calls=0)
    (in_memory,), (ro_mem,) = evaluate_policy(
        ("baseline:base", ProportionalPolicy(scenario)), [scenario], [3, 4], latency_calls=0
    )
    assert torch.equal(ro_file.states, ro_mem.states)
    assert from_file["policy"] == in_memory["policy"] == "baseline:base"
    assert from_file["course"] == in_memory["course"]


def test_mujoco_evaluation_takes_a_module_and_the_cec() -> None:
    from torchctrl.cec import CECPolicy
    from torchctrl.evaluate import evaluate_mujoco
    from torchctrl.mujoco_sim.evaluate import simulate_mujoco

    scenario = preset("seed").replace(episode_steps=4)
    module = evaluate_mujoco(ProportionalPolicy(scenario), [2], scenario=scenario)
    assert module.mujoco["policy"] == "ProportionalPolicy" and module.scenario_differs == []
    with pytest.raises(ValueError, match="^scenario: 'ProportionalPolicy' carries no scenario"):
        evaluate_mujoco(ProportionalPolicy(scenario), [2])
    cec = evaluate_mujoco("cec", [2], scenario=scenario)
    assert cec.mujoco["policy"] == "cec" and cec.kinematic["policy"] == "cec"
    alone = simulate_mujoco(scenario, CECPolicy(scenario), [2]).rollout.states
    assert torch.equal(cec.mujoco_rollout.rollout.states, alone)
    again = evaluate_mujoco(CECPolicy(scenario), [2], kinematic=False)  # its own scenario
    assert torch.equal(again.mujoco_rollout.rollout.states, alone)


def test_the_cec_in_mujoco_seed_by_seed_on_workers_is_the_batched_run() -> None:
    from torchctrl.cec import CECConfig, CECPolicy
    from torchctrl.mujoco_sim.evaluate import simulate_mujoco, simulate_mujoco_cec
    from torchctrl.parallel import ParallelConfig

    scenario, config = preset("seed"), CECConfig(horizon=8)
    batched = simulate_mujoco(scenario, CECPolicy(scenario, config), [3, 4, 5], steps=12)
    for where in (None, ParallelConfig(workers=2)):
        run = simulate_mujoco_cec(scenario, config, [3, 4, 5], where, steps=12)
        assert run.rollout.seeds == (3, 4, 5)
        assert torch.equal(run.rollout.states, batched.rollout.states)
        assert torch.equal(run.rollout.controls, batched.rollout.controls)
        for key in ("contacts", "penetration", "tilt"):
            assert torch.equal(getattr(run, key), getattr(batched, key)), key
        assert run.substeps == batched.substeps and run.robot == batched.robot


def test_the_cec_in_mujoco_on_workers_takes_its_guide_from_the_parent(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Where the CEC uses a guide, the workers get the parent's (the rows stay the batched
    run's), and a worker given a guide does not solve it again."""
    import torchctrl.cec.controller as controller
    from torchctrl.cec import CECConfig, CECPolicy
    from torchctrl.mujoco_sim.evaluate import _cec_seed_worker, simulate_mujoco, simulate_mujoco_cec
    from torchctrl.parallel import ParallelConfig
    from torchctrl.scenario import Obstacle

    pair = (Obstacle(0.0, 2.0, 0.5), Obstacle(2.0, 2.0, 0.5))  # a passage the back-off closes
    scenario = preset("seed").replace(obstacles=pair, episode_steps=40)
    config = CECConfig(horizon=8, guide="every_step")
    guide = controller.cec_guide(scenario, config)
    assert guide is not None
    batched = simulate_mujoco(scenario, CECPolicy(scenario, config), [3, 4], steps=10)
    run = simulate_mujoco_cec(scenario, config, [3, 4], ParallelConfig(workers=2), steps=10)
    assert torch.equal(run.rollout.states, batched.rollout.states)
    assert torch.equal(run.rollout.controls, batched.rollout.controls)

    def solve_again(*_args: object) -> None:
        raise AssertionError("the worker solved the guide again")

    monkeypatch.setattr(controller, "cec_guide", solve_again)
    worker = _cec_seed_worker((scenario.to_dict(), config, None, 10, guide))
    assert torch.equal(worker(4).rollout.states, batched.rollout.states[1:])
