"""The safety filter: bounds, pass-through, interventions that keep the keep-out disc clear,
row-vs-batch equality, the TorchScript round trip, and the noise sweep against evaluate."""

from __future__ import annotations

import math
import subprocess
import sys

import pytest
import torch

from torchctrl.model import dynamics
from torchctrl.scenario import ConfigError, preset
from torchctrl.shield import ShieldConfig, ShieldedPolicy, backup_circle, shield_margin


class Straight(torch.nn.Module):
    """Full speed straight ahead: drives into whatever lies in front."""

    def forward(self, state: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        return torch.tensor([[1.0, 0.0]]).expand(state.size(0), 2).clone()


class Wild(torch.nn.Module):
    """Controls far outside the bounds and NaN (the filter must still answer legally)."""

    def forward(self, state: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        u = torch.stack([5 * torch.sin(7 * state[:, 0]), -9 * torch.cos(state[:, 1])], 1)
        return torch.where(state[:, 2:3] > 3.0, torch.full_like(u, float("nan")), u)


def _states(n: int, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    xy = 6 * torch.rand(n, 2, generator=gen) - 3
    return torch.cat([xy, 8 * torch.rand(n, 1, generator=gen) - 4], dim=1)


def test_config_is_validated():
    with pytest.raises(ConfigError, match="collision_risk"):
        ShieldConfig(collision_risk=0.0)
    with pytest.raises(ConfigError, match="true or false"):
        ShieldConfig(enabled=1)  # type: ignore[arg-type]


def test_backup_circle_and_margin_follow_the_scenario():
    sc = preset("seed")
    assert backup_circle(sc, "exact") == pytest.approx((0.1, 0.0), abs=1e-12)
    radius, phase = backup_circle(sc, "euler")
    assert radius == pytest.approx(0.1 * 0.5 / (2 * math.sin(0.25)))
    assert phase == pytest.approx(0.25)
    assert shield_margin(sc, 1e-3) == pytest.approx(3.0902 * 0.04, rel=1e-4)


@pytest.mark.parametrize("both", [True, False])
def test_output_is_legal_and_unchanged_far_from_obstacles(both):
    sc = preset("seed")
    shield = ShieldedPolicy(Wild(), sc, ShieldConfig(both_plants=both))
    x = _states(4000)
    k = torch.zeros(4000, dtype=torch.int64)
    u = shield(x, k)
    assert torch.isfinite(u).all()
    assert (u[:, 0] >= 0.1).all() and (u[:, 0] <= 1).all() and (u.abs()[:, 1] <= 1).all()
    raw = torch.clamp(torch.nan_to_num(Wild()(x, k)), torch.tensor([0.1, -1.0]), torch.ones(2))
    gap = torch.cdist(x[:, :2], shield.obstacle_xy) - shield.keep_out
    far = gap.min(dim=1).values > shield.reach
    assert far.sum() > 1000 and torch.equal(u[far], raw[far])
    # the filter with its fast path off gives the same answers
    shield.fast_path = False
    assert torch.equal(shield(x, k), u)


def test_heading_into_an_obstacle_it_intervenes_and_the_loop_never_enters_the_keep_out():
    sc = preset("seed")
    shield = ShieldedPolicy(Straight(), sc, ShieldConfig())
    # 0.25 m in front of the keep-out of the obstacle at (1, 2), heading straight at it
    x = torch.tensor([[1.0, 2.0 - 0.8 - 0.35, math.pi / 2]])
    assert not torch.equal(shield(x, torch.zeros(1, dtype=torch.int64)), Straight()(x, None))
    # closed loops from many starts with clearance ≥ the margin, on both plants, no noise
    starts = _states(3000, seed=1).double()
    clear = (
        torch.stack(
            [(starts[:, :2] - torch.tensor([o.x, o.y])).norm(dim=1) - 0.8 for o in sc.obstacles]
        )
        .min(dim=0)
        .values
    )
    starts = starts[(clear > 0.15) & (clear < 1.5)][:400]
    for plant in ("exact", "euler"):
        x = starts.clone()
        worst = float("inf")
        for k in range(60):
            u = shield(x.float(), torch.full((x.shape[0],), k, dtype=torch.int64))
            x = dynamics(x, u.double(), sc.dt, plant)
            gap = torch.stack(
                [(x[:, :2] - torch.tensor([o.x, o.y])).norm(dim=1) - 0.8 for o in sc.obstacles]
            )
            worst = min(worst, float(gap.min()))
        assert worst > 0, (plant, worst)


def test_a_row_gives_the_same_answer_alone_as_in_a_batch():
    sc = preset("seed")
    shield = torch.jit.script(ShieldedPolicy(Wild(), sc, ShieldConfig()))
    x = _states(64, seed=2)
    x[:8, :2] = torch.tensor([1.0, 1.0])  # some rows near the obstacle at (1, 2)
    k = torch.arange(64)
    batch = shield(x, k)
    rows = torch.cat([shield(x[i : i + 1], k[i : i + 1]) for i in range(64)])
    assert torch.equal(batch, rows)


def test_torchscript_round_trip_in_a_fresh_process(tmp_path):
    sc = preset("seed")
    module = torch.jit.freeze(
        torch.jit.script(ShieldedPolicy(Straight(), sc, ShieldConfig()).eval())
    )
    path = tmp_path / "shielded.pt"
    torch.jit.save(module, str(path))
    x = torch.tensor([[1.0, 0.85, math.pi / 2], [1.0, 0.85, 0.0], [0.0, 0.0, 1.0]])
    expected = module(x, torch.zeros(3, dtype=torch.int64))
    code = (
        "import sys, torch; m = torch.jit.load(sys.argv[1]); "
        f"x = torch.tensor({x.tolist()}); "
        "print(m(x, torch.zeros(3, dtype=torch.int64)).tolist())"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(path)], capture_output=True, text=True, check=True
    )
    assert torch.tensor(eval(out.stdout)).tolist() == expected.tolist()
    assert expected[0].tolist() != [1.0, 0.0]  # the first row was overridden


def test_noise_sweep_agrees_with_a_direct_evaluation(tmp_path):
    from torchctrl.evaluate import evaluate_policy
    from torchctrl.robustness import noise_sweep

    sc = preset("seed")
    policies = {"straight": Straight(), "shielded": ShieldedPolicy(Straight(), sc, ShieldConfig())}
    sweep = noise_sweep(policies, sc, range(4), scales=(1.0, 2.0))
    for name, policy in policies.items():
        record = evaluate_policy((name, policy), [sc], range(4), latency_calls=0)[0][0]
        row = sweep["policies"][name]
        assert row["colliding_seeds"][0] == record["collisions"]["seeds"]
        assert row["mean_stage_cost"][0] == pytest.approx(record["mean_stage_cost"]["mean"])
    assert sweep["policies"]["straight"]["colliding_seeds"] == [4, 4]
    assert sweep["policies"]["shielded"]["colliding_seeds"][0] < 4
    # the figure and the report section render it
    from torchctrl.pipeline.report import noise_sweep_section
    from torchctrl.plotting import plot_noise_sweep

    assert plot_noise_sweep(sweep, tmp_path / "sweep.png").stat().st_size > 1000
    text = "\n".join(noise_sweep_section(sweep, "sweep.png"))
    assert "| straight | " in text and "/ 4 |" in text and "(sweep.png)" in text


def test_shielded_export_pt_and_pt2_agree_and_say_so(tmp_path):
    from torchctrl.distill.config import NetworkConfig
    from torchctrl.distill.network import MLPPolicy, export_mlp, load_pt2
    from torchctrl.export import load_policy

    sc = preset("seed")
    torch.manual_seed(0)
    policy = MLPPolicy(sc, NetworkConfig(ref_offsets=(0, 2), hidden=(8,)))
    config = ShieldConfig(enabled=True, collision_risk=1e-3)
    pt, pt2 = export_mlp(policy, tmp_path / "m.pt", sc, {"test": True}, shield=config)
    loaded = load_policy(pt)
    assert loaded.meta["shield"]["enabled"] is True
    assert loaded.meta["shield"]["margin_m"] == pytest.approx(shield_margin(sc, 1e-3))
    program, meta = load_pt2(pt2)
    x = _states(50, seed=4)
    x[:10, :2] = torch.tensor([1.0, 1.05])
    k = torch.arange(50)
    with torch.no_grad():
        u, raw = loaded(x, k), policy(x, k)
        torch.testing.assert_close(program(x, k), u, atol=1e-5, rtol=0)
    assert meta["shield"]["enabled"] and not torch.equal(u, raw)
