"""The noise sweep: its figures agree with a direct evaluation, and it renders."""

from __future__ import annotations

import pytest
import torch

from torchctrl.scenario import preset


class Straight(torch.nn.Module):
    """Full speed straight ahead: drives into whatever lies in front."""

    def forward(self, state: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        return torch.tensor([[1.0, 0.0]]).expand(state.size(0), 2).clone()


def test_noise_sweep_agrees_with_a_direct_evaluation(tmp_path):
    from torchctrl.evaluate import evaluate_policy
    from torchctrl.pipeline.report import noise_sweep_section
    from torchctrl.plotting import plot_noise_sweep
    from torchctrl.robustness import noise_sweep

    sc = preset("seed")
    policies = {"straight": Straight(), "baseline": "baseline"}
    sweep = noise_sweep(policies, sc, range(4), scales=(1.0, 2.0))
    for name, policy in policies.items():
        record = evaluate_policy((name, policy), [sc], range(4), latency_calls=0)[0][0]
        row = sweep["policies"][name]
        assert row["colliding_seeds"][0] == record["collisions"]["seeds"]
        assert row["mean_stage_cost"][0] == pytest.approx(record["mean_stage_cost"]["mean"])
    assert sweep["policies"]["straight"]["colliding_seeds"] == [4, 4]
    # more noise costs the tracking controller more on the same draws
    base = sweep["policies"]["baseline"]["mean_stage_cost"]
    assert base[1] > base[0]
    assert plot_noise_sweep(sweep, tmp_path / "sweep.png").stat().st_size > 1000
    text = "\n".join(noise_sweep_section(sweep, "sweep.png"))
    assert "| straight | " in text and "/ 4 |" in text and "(sweep.png)" in text
