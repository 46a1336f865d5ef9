"""``torchctrl cec``: the receding-horizon CEC closed-loop on each scenario, with the table."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from torchctrl.cec import CECConfig, CECPolicy
from torchctrl.commands._evaluation import EvaluationOptions, write_outputs
from torchctrl.commands._options import ConfigFileOption
from torchctrl.metrics import timing_stats


@dataclass(frozen=True)
class CecCommand(EvaluationOptions, ConfigFileOption):
    """Run the certainty-equivalent controller (one warm-started NLP solve per step, fatrop or
    IPOPT) over N noise seeds on each scenario (common random numbers) and print both tracking
    metrics, collisions, clearance and solve times. Solver failures fall back (fallback
    solver, shifted plan, safe control) and are counted by status. A --config file holds the
    CEC configuration (the --cec.* fields)."""

    config_field: ClassVar[str] = "cec"
    seeds: int = 20
    """Number of evaluation noise seeds (first_seed … first_seed + seeds − 1)."""
    cec: CECConfig = field(default_factory=CECConfig)
    """The controller."""

    def run(self) -> int:
        from torchctrl.evaluate import evaluate_policy, print_records

        records, rollouts, scenarios = [], [], self.scenarios()
        for scenario in scenarios:
            policy = CECPolicy(scenario, self.cec)
            start = time.perf_counter()
            recs, rolls = evaluate_policy(
                ("cec", policy), [scenario], self.seed_list, latency_calls=0
            )
            recs[0]["cec"] = {**solve_stats(policy), "wall_s": time.perf_counter() - start}
            records += recs
            rollouts += rolls
        print_records(records, as_json=self.json)
        if not self.json:
            for rec in records:
                c = rec["cec"]
                print(
                    f"{rec['scenario']}: {c['solves']} solves, per solve median "
                    f"{c['solve_ms']['median']:.3f} ms, p95 {c['solve_ms']['p95']:.3f} ms, max "
                    f"{c['solve_ms']['max']:.1f} ms; statuses {c['status_counts']}"
                )
        write_outputs(self, scenarios, records, rollouts)
        return 0


def solve_stats(policy: CECPolicy) -> dict[str, Any]:
    """Per-solve timing and status counts of a CECPolicy after a run. ``failures``: the solves
    whose status is not ``ok``, each one handled by the fallback chain of
    :mod:`torchctrl.cec.controller` (there is no unhandled outcome to count)."""
    ms = policy.solve_times_ms()
    iters = np.array([s.iterations for row in policy.solutions for s in row])
    counts = dict(policy.counts)
    return {
        "solves": int(ms.size),
        "solve_ms": timing_stats(ms, 1.0),
        "iterations": {"median": float(np.median(iters)), "max": int(iters.max())},
        "status_counts": counts,
        "failures": int(sum(v for k, v in counts.items() if k != "ok")),
    }
