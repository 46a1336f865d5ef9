"""The evaluator's latency measurement: interleaved, one torch thread, thread count restored."""

from __future__ import annotations

import time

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
    assert lat["slow"]["median"] >= 500.0 > lat["fast"]["median"]
    one = measure_latency(fast, rollout, calls=30, warmup=5, threads=2)
    assert one["threads"] == 2.0 and one["median"] > 0
    assert torch.get_num_threads() == threads
