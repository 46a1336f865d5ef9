"""``torchctrl eval``: a policy in the batched kinematic simulator, on each scenario."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from torchctrl.commands._evaluation import EvaluationOptions, write_outputs
from torchctrl.scenario import ConfigError


@dataclass(frozen=True)
class EvalCommand(EvaluationOptions):
    """Run a policy closed-loop over N noise seeds (the same noise for every policy: common
    random numbers) and print both tracking metrics (course and aligned), collisions of the
    robot disc, clearance, effort and controller time."""

    policy: str = "baseline"
    """The built-in ``baseline`` or an exported policy file (``docs/policy.md``)."""
    seeds: int = 100
    """Number of evaluation noise seeds (first_seed … first_seed + seeds − 1)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.policy != "baseline" and not (
            self.policy.endswith(".pt") or Path(self.policy).exists()
        ):
            raise ConfigError(
                f"policy: {self.policy!r} is neither the built-in 'baseline' nor a .pt file"
            )

    def run(self) -> int:
        from torchctrl.evaluate import evaluate_policy, print_records
        from torchctrl.export import load_policy

        scenarios = self.scenarios()
        spec: str | tuple[str, object] = self.policy
        if self.policy != "baseline":
            loaded = load_policy(self.policy)
            spec = (f"{loaded.kind}:{Path(self.policy).stem}", loaded.module)
        records, rollouts = evaluate_policy(spec, scenarios, self.seed_list)  # type: ignore[arg-type]
        print_records(records, as_json=self.json)
        write_outputs(self, scenarios, records, rollouts)
        return 0
