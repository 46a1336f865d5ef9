"""Distilling a policy file into the MLP (BC on its closed loops + DAgger labelled by it)."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from torchctrl.distill.config import DistillConfig, NetworkConfig
from torchctrl.distill.finetune import load_mlp_state
from torchctrl.distill.imitate import ImitationConfig, imitate_and_export, labelled_rollouts
from torchctrl.export import load_policy, policy_meta, save_policy
from torchctrl.metrics import mean_stage_cost
from torchctrl.policies import ProportionalPolicy
from torchctrl.scenario import ConfigError, preset
from torchctrl.sim import simulate


def _task(tmp_path):
    """A 40-step obstacle-free task, its file, and the course's controller as a policy file."""
    scenario = dataclasses.replace(preset("seed"), obstacles=(), episode_steps=40, name="free")
    task = tmp_path / "free.json"
    task.write_text(json.dumps(scenario.to_dict()))
    teacher = tmp_path / "teacher.pt"
    save_policy(ProportionalPolicy(scenario), teacher, policy_meta("baseline", scenario, {}))
    return scenario, task, teacher


def _config(task, teacher, **changes):
    training = DistillConfig(network=NetworkConfig(hidden=(32, 32)), epochs=120, patience=30)
    sizes = dict(episodes=8, robust_episodes=4, dagger_rounds=1, dagger_episodes=4)
    return ImitationConfig(teacher=str(teacher), scenario=str(task), training=training,
                           **{**sizes, **changes})  # fmt: skip


def test_the_student_imitates_the_teacher_file_and_is_a_finetuning_start(tmp_path):
    scenario, task, teacher = _task(tmp_path)
    summary = imitate_and_export(_config(task, teacher), tmp_path / "mlp.pt", progress=False)
    # BC: 8 + 4 episodes per plant of 40 steps; one DAgger round: 4 more per plant
    assert summary["samples"] == 2 * (8 + 4 + 4) * 40
    assert [p["name"] for p in summary["phases"]] == ["bc", "dagger1"]
    student = load_policy(tmp_path / "mlp.pt")
    assert student.meta["kind"] == "mlp"
    assert student.meta["training"]["imitation"]["config"]["teacher"] == str(teacher)
    base = ProportionalPolicy(scenario)
    seeds = list(range(5))  # none of them a training seed (those start at 10000)
    with torch.no_grad():
        followed = simulate(scenario, base, seeds)
        states = followed.states[:, :-1].reshape(-1, 3).float()
        k = torch.arange(40).repeat(len(seeds))
        error = (student.module(states, k) - base(states, k)).abs().mean(dim=0)
    assert float(error[0]) < 0.05 and float(error[1]) < 0.1  # of v ∈ [0.1, 1], ω ∈ [−1, 1]
    with torch.no_grad():
        own = float(mean_stage_cost(simulate(scenario, student.module, seeds)).mean())
    assert own == pytest.approx(float(mean_stage_cost(followed).mean()), rel=0.15)
    start = load_mlp_state(summary["state"], scenario)  # what `torchctrl finetune --start` takes
    with torch.no_grad():
        assert torch.allclose(
            start(states[:8], k[:8]), student.module(states[:8], k[:8]), atol=1e-5
        )


def test_dagger_labels_the_students_states_with_the_teacher(tmp_path):
    scenario, _, _ = _task(tmp_path)
    teacher = ProportionalPolicy(scenario)
    student = ProportionalPolicy(scenario, k_v=0.2, k_w=0.3)  # another controller drives
    data = labelled_rollouts(teacher, student, scenario, [1, 2], 1.0, 100)
    assert len(data) == 2 * 2 * 40
    assert sorted(set(data.episode.tolist())) == [100, 101, 102, 103]
    with torch.no_grad():
        assert torch.allclose(data.controls, teacher(data.states, data.k))
        assert not torch.allclose(data.controls, student(data.states, data.k))


def test_a_teacher_for_another_scenario_is_refused(tmp_path):
    from torchctrl.cli import main

    _, task, _ = _task(tmp_path)
    other = tmp_path / "seed_teacher.pt"
    save_policy(
        ProportionalPolicy(preset("seed")), other, policy_meta("baseline", preset("seed"), {})
    )
    with pytest.raises(
        ConfigError, match="teacher: .* is a policy for scenario 'seed', not 'free'"
    ):
        imitate_and_export(_config(task, other), tmp_path / "mlp.pt", progress=False)
    assert not (tmp_path / "mlp.pt").exists()
    missing = ["imitate", "--teacher", str(tmp_path / "none.pt"), "--out", str(tmp_path / "m.pt")]
    assert main(missing) == 2
    with pytest.raises(ConfigError, match="dagger_episodes"):
        ImitationConfig(dagger_episodes=0)
