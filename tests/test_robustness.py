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


def test_noise_sweeps_on_a_pool_give_the_serial_sweeps_on_one_thread(tmp_path):
    """A scenario a task on two processes (one torch thread each, as the caller's here), the
    same figures bit for bit, in the scenarios' order; the figures are drawn by the caller."""
    from pathlib import Path

    from torchctrl.parallel import ParallelConfig, torch_threads
    from torchctrl.robustness import noise_sweeps

    mlp = Path(__file__).resolve().parents[1] / "checkpoints" / "mlp.pt"
    policies = {"baseline": "baseline", "mlp": str(mlp)}
    noisy = preset("seed").replace(name="seed-noisy", noise_std=(0.06, 0.06, 0.006))
    scenarios = [preset("seed"), noisy]
    threads = torch.get_num_threads()
    with torch_threads(1):
        serial = noise_sweeps(policies, scenarios, range(3), scales=(1.0, 2.0))
    assert torch.get_num_threads() == threads  # restored
    pooled = noise_sweeps(
        policies, scenarios, range(3), tmp_path, (1.0, 2.0), parallel=ParallelConfig(workers=2)
    )
    assert [s["policies"] for s in pooled] == [s["policies"] for s in serial]
    assert serial[0]["policies"] != serial[1]["policies"]  # two different tasks
    assert all((tmp_path / f"noise_sweep_{s['scenario']}.png").is_file() for s in pooled)
