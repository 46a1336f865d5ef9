"""Tests of the family network: padded obstacles, noise through the clearances, export."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import torch

from torchctrl.distill.config import DistillConfig, NetworkConfig
from torchctrl.distill.family import (
    MAX_OBSTACLES,
    PHANTOM_MARGIN_M,
    FamilyConfig,
    export_family,
    family_member,
    family_obstacles,
    save_family,
    train_family,
)
from torchctrl.distill.network import load_pt2
from torchctrl.export import load_policy
from torchctrl.policies.shield import ShieldConfig, ShieldedPolicy
from torchctrl.random_scenario import random_scenario
from torchctrl.robustness import scaled
from torchctrl.scenario import ConfigError, Obstacle, preset

SMALL = NetworkConfig(hidden=(16, 16))


def test_obstacles_are_padded_with_phantoms_no_trajectory_reaches() -> None:
    scenario = random_scenario(3, obstacles=2)
    padded = family_obstacles(scenario, 1e-3)
    assert padded.shape == (MAX_OBSTACLES, 3)
    np.testing.assert_allclose(padded[:2, :2], scenario.obstacle_array()[:, :2])
    ref = scenario.reference_table()[:, :2]
    gaps = np.linalg.norm(ref[:, None] - padded[None, 2:, :2], axis=2)
    assert gaps.min() >= PHANTOM_MARGIN_M - 1e-9 and np.all(padded[2:, 2] == 0)


def test_more_noise_reads_as_nearer_obstacles() -> None:
    scenario = preset("seed")
    once, twice = (family_obstacles(scaled(scenario, s), 1e-3) for s in (1.0, 2.0))
    real = len(scenario.obstacles)
    grown = twice[:real, 2] - once[:real, 2]
    sigma = max(scenario.noise_std[:2])
    np.testing.assert_allclose(grown, 3.090232 * sigma, rtol=1e-5)  # z_{0.999}·σ_p more
    assert np.all(once[:real, 2] > scenario.obstacle_array()[:, 2])


def test_more_obstacles_than_slots_is_refused() -> None:
    many = preset("seed").replace(
        obstacles=[Obstacle(10.0 + 2 * i, 10.0, 0.2) for i in range(MAX_OBSTACLES + 1)]
    )
    with pytest.raises(ConfigError, match="^obstacles:"):
        family_obstacles(many, 1e-3)


def test_export_is_the_trained_network_on_the_new_scenario(tmp_path) -> None:
    config = FamilyConfig(distill=DistillConfig(network=SMALL))
    trained = family_member(random_scenario(100_000), SMALL, config.noise_risk)
    torch.manual_seed(0)
    with torch.no_grad():
        for p in trained.net.parameters():
            p.normal_(0, 0.3)
        trained.feature_mean.normal_(0, 1)
    save_family(tmp_path / "family.state.pt", trained, config, random_scenario(100_000), [])
    target = random_scenario(7)
    pt, pt2 = export_family(tmp_path / "family.state.pt", target, tmp_path / "mlp.pt", None)
    assert pt.is_file() and pt2.is_file()
    policy = load_policy(pt)
    assert policy.meta["scenario"]["name"] == target.name and policy.meta["kind"] == "mlp"
    member = family_member(target, SMALL, config.noise_risk)
    member.net.load_state_dict(trained.net.state_dict())
    member.feature_mean.copy_(trained.feature_mean)
    states = torch.tensor(target.initial_state).repeat(5, 1) + 0.1 * torch.randn(5, 3)
    k = torch.arange(5)
    with torch.no_grad():
        torch.testing.assert_close(
            policy(states.float(), k), member(states.float(), k), atol=1e-5, rtol=1e-4
        )
    # the default export: the same network behind the shield, in the .pt and the .pt2 alike
    pt, pt2 = export_family(tmp_path / "family.state.pt", target, tmp_path / "shielded.pt")
    assert pt2 is None  # the shield's .pt2 only on request
    pt, pt2 = export_family(
        tmp_path / "family.state.pt", target, tmp_path / "shielded.pt", pt2=True
    )
    shielded = load_policy(pt)
    assert shielded.meta["kind"] == "mlp-shielded"
    assert shielded.meta["training"]["shield"]["margins_m"] == ShieldConfig().margins(target)
    eager = ShieldedPolicy(member.eval(), target, ShieldConfig())
    program, _ = load_pt2(pt2)
    with torch.no_grad():
        expected = eager(states.float(), k)
        torch.testing.assert_close(shielded(states.float(), k), expected, atol=1e-5, rtol=1e-4)
        torch.testing.assert_close(program(states.float(), k), expected, atol=1e-5, rtol=1e-4)
    other_robot = replace(target, robot_radius=0.4)
    with pytest.raises(ConfigError, match="^robot_radius:"):
        export_family(tmp_path / "family.state.pt", other_robot, tmp_path / "x.pt")


@pytest.mark.slow
def test_train_then_export_from_the_command_line(tmp_path) -> None:
    config = FamilyConfig(
        scenarios=2, seeds=1, dagger_rounds=1, workers=1,
        distill=DistillConfig(network=SMALL, epochs=3, patience=2),
    )  # fmt: skip
    summary = train_family(config, tmp_path / "family.state.pt", tmp_path / "tb", progress=False)
    assert [r["driver"] for r in summary["rounds"]] == ["cec", "network"]
    assert summary["rounds"][1]["samples"] > summary["rounds"][0]["samples"] > 0
    scenario = random_scenario(5, obstacles=3)
    scenario.to_file(tmp_path / "three.toml")
    out = tmp_path / "three.pt"
    cmd = [sys.executable, "-m", "torchctrl.cli", "family", "export", "--state",
           str(tmp_path / "family.state.pt"), "--scenario", str(tmp_path / "three.toml"),
           "--out", str(out)]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr
    probe = (
        "import json, sys, torch; from torchctrl.export import load_policy; "
        "p = load_policy(sys.argv[1]); u = p(torch.zeros(2, 3), torch.zeros(2, dtype=torch.int64)); "
        "print(json.dumps({'obstacles': len(p.meta['scenario']['obstacles']), 'shape': list(u.shape)}))"
    )
    fresh = subprocess.run([sys.executable, "-c", probe, str(out)], capture_output=True, text=True)
    assert json.loads(fresh.stdout.strip().splitlines()[-1]) == {"obstacles": 3, "shape": [2, 2]}
