"""Export of the distilled MLP: TorchScript (policy contract) and torch.export, in a fresh
process, against the eager module."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from tests.conftest import random_mlp_policy, run_python
from torchctrl.distill.config import NetworkConfig
from torchctrl.distill.network import MLPPolicy, export_mlp, load_pt2
from torchctrl.export import POLICY_FORMAT, load_policy
from torchctrl.scenario import Scenario

CFG = NetworkConfig(ref_offsets=(0, 1, 2, 4, 8), hidden=(32, 32))


def _trained_like_policy(scenario: Scenario) -> MLPPolicy:
    return random_mlp_policy(scenario, CFG, scale=3.0)


@pytest.mark.parametrize("fused", [True, False])
def test_pt_and_pt2_agree_with_eager_in_a_fresh_process(
    tmp_path: Path, seed_scenario: Scenario, fused: bool
) -> None:
    policy = _trained_like_policy(seed_scenario)
    pt, pt2 = export_mlp(policy, tmp_path / "mlp.pt", seed_scenario, {"note": "test"}, fused=fused)
    assert pt2 == tmp_path / "mlp.pt2" and pt2.is_file()
    gen = torch.Generator().manual_seed(7)
    states = torch.randn(9, 3, generator=gen) * 2
    k = torch.randint(-50, 500, (9,), generator=gen)
    with torch.no_grad():
        eager = policy(states, k)
    code = f"""
import json, sys, torch
states = torch.tensor({states.tolist()!r})
k = torch.tensor({k.tolist()!r})
extra = {{"meta.json": ""}}
ts = torch.jit.load({str(pt)!r}, _extra_files=extra)
meta = json.loads(extra["meta.json"])
extra2 = {{"meta.json": ""}}
prog = torch.export.load({str(pt2)!r}, extra_files=extra2).module()
meta2 = json.loads(extra2["meta.json"])
assert "torchctrl" not in sys.modules
with torch.no_grad():
    out = {{
        "ts": ts(states, k).tolist(),
        "ts1": ts(states[3:4], k[3:4]).tolist(),
        "pt2": prog(states, k).tolist(),
        "pt2_1": prog(states[3:4], k[3:4]).tolist(),
        "pt2_5": prog(states[:5], k[:5]).tolist(),
    }}
try:
    ts(torch.tensor([[float("nan"), 0.0, 0.0]]), torch.tensor([0]))
    out["nan"] = "accepted"
except Exception as exc:
    out["nan"] = str(exc)
out["kind"], out["format"], out["sig"] = meta["kind"], meta["format"], meta2.get("signature")
print(json.dumps(out))
"""
    out = json.loads(run_python(code))
    atol = 2e-5 if fused else 1e-6
    torch.testing.assert_close(torch.tensor(out["ts"]), eager, atol=atol, rtol=0)
    torch.testing.assert_close(torch.tensor(out["pt2"]), eager, atol=atol, rtol=0)
    torch.testing.assert_close(torch.tensor(out["ts1"]), eager[3:4], atol=atol, rtol=0)
    torch.testing.assert_close(torch.tensor(out["pt2_1"]), eager[3:4], atol=atol, rtol=0)
    torch.testing.assert_close(torch.tensor(out["pt2_5"]), eager[:5], atol=atol, rtol=0)
    assert "NaN" in out["nan"]
    assert out["kind"] == "mlp" and out["format"] == POLICY_FORMAT
    assert "NOT validated" in out["sig"]


def test_exported_metadata_follows_the_contract(tmp_path: Path, seed_scenario: Scenario) -> None:
    policy = _trained_like_policy(seed_scenario)
    pt, pt2 = export_mlp(policy, tmp_path / "p.pt", seed_scenario, {"epochs": 3}, {"x": 1})
    loaded = load_policy(pt)
    assert loaded.kind == "mlp" and loaded.scenario == seed_scenario
    net = loaded.meta["training"]["network"]
    assert net["n_parameters"] == policy.n_parameters and net["hidden"] == [32, 32]
    assert loaded.meta["training"]["epochs"] == 3 and loaded.meta["metrics"] == {"x": 1}
    for key in ("torchctrl_version", "git_commit", "date"):
        assert key in loaded.meta["training"]
    module, meta = load_pt2(pt2)
    assert meta["kind"] == "mlp"
    states = torch.tensor([[1.3, 0.0, 1.5708], [0.0, 0.0, 10.0]])
    k = torch.tensor([0, 250])
    torch.testing.assert_close(module(states, k), loaded(states, k), atol=1e-6, rtol=0)


SHIPPED = Path(__file__).resolve().parents[1] / "checkpoints" / "mlp.pt"


@pytest.mark.slow
@pytest.mark.skipif(not SHIPPED.is_file(), reason="checkpoints/mlp.pt not built yet")
def test_shipped_checkpoint_meets_the_targets() -> None:
    """checkpoints/mlp.pt on noise seeds 0..99, both scenarios: no collision, the pipeline's
    recorded numbers reproduced, and a mean stage cost within 10 % of the CEC's on the same
    seeds (computed here)."""
    from torchctrl.cec import CECPolicy
    from torchctrl.evaluate import evaluate_policy
    from torchctrl.scenario import preset

    loaded = load_policy(SHIPPED)
    recorded = loaded.meta["metrics"]["pipeline"]
    assert recorded["seeds"] == [0, 99]
    scenarios = [preset("seed"), preset("course2025")]
    seeds = list(range(100))
    records, _ = evaluate_policy(str(SHIPPED), scenarios, seeds, latency_calls=0)
    for scenario, rec in zip(scenarios, records, strict=True):
        stored = recorded[scenario.name]
        assert rec["collisions"]["seeds"] == 0 == stored["collision_seeds"]
        for key in ("err_trans", "err_rot"):
            mine = rec["course"][key]["mean"]
            assert mine == pytest.approx(stored["course"][key]["mean"], rel=1e-6)
        cost = rec["mean_stage_cost"]["mean"]
        assert cost == pytest.approx(stored["mean_stage_cost"]["mean"], rel=1e-6)
        (cec,), _ = evaluate_policy(
            ("cec", CECPolicy(scenario, record=False)), [scenario], seeds, latency_calls=0
        )
        assert cost <= 1.10 * cec["mean_stage_cost"]["mean"], (scenario.name, cost)
