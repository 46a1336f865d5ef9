"""``torchctrl distill``: distil the CEC into a small MLP (behaviour cloning + DAgger), export
it (TorchScript ``mlp.pt`` + ``torch.export`` ``mlp.pt2``) and compare it with the CEC."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from torchctrl.distill.config import DistillConfig, NetworkConfig

DEFAULT_OUT = Path("checkpoints/mlp.pt")


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    parser = subparsers.add_parser(
        "distill",
        help="distil the CEC into a small MLP policy (behaviour cloning + DAgger) and export it",
        description=(
            "Behaviour cloning on CEC demonstrations (files from 'torchctrl demos', or "
            "--collect to generate them), then DAgger rounds (the MLP drives the simulator, "
            "the CEC labels the states it visits). Exports the TorchScript policy (kind 'mlp', "
            "frozen) and a torch.export program beside it (.pt2), then prints the closed-loop "
            "summary of the MLP next to the CEC's on the same noise seeds. TensorBoard logs go "
            "to LOGDIR/<run name>."
        ),
    )
    parser.add_argument(
        "demos",
        nargs="*",
        type=Path,
        help="CEC demonstration file(s) (torchctrl demos); or use --collect",
    )
    parser.add_argument(
        "--collect",
        action="store_true",
        help="generate the demonstrations now (both training scenarios' plants)",
    )
    defaults = DistillConfig()
    parser.add_argument(
        "--dagger-rounds", type=int, default=defaults.dagger_rounds, help="DAgger rounds"
    )
    parser.add_argument("--logdir", type=Path, default=Path("runs"), help="TensorBoard root")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="TorchScript policy file")
    parser.add_argument("--seed", type=int, default=0, help="training seed")
    parser.add_argument(
        "--summary-seeds",
        type=int,
        default=100,
        help="noise seeds 0..N-1 of the final MLP-vs-CEC summary (0 skips it)",
    )
    parser.add_argument(
        "--scenarios",
        default=",".join(defaults.scenarios),
        help="comma list of training scenarios (presets or files); the first is the policy's",
    )
    parser.add_argument(
        "--demo-episodes",
        type=int,
        default=defaults.demo_episodes,
        help="with --collect: demonstration episodes per scenario",
    )
    parser.add_argument(
        "--dagger-seeds",
        type=int,
        default=defaults.dagger_seeds,
        help="MLP rollouts per scenario and DAgger round",
    )
    parser.add_argument(
        "--eval-seeds",
        type=int,
        default=defaults.eval_seeds,
        help="held-out seeds per scenario for the per-round evaluation",
    )
    parser.add_argument("--epochs", type=int, default=defaults.epochs, help="max epochs per phase")
    parser.add_argument(
        "--hidden",
        default=",".join(str(h) for h in defaults.network.hidden),
        help="hidden-layer widths, comma separated",
    )
    parser.add_argument(
        "--teacher-extra-margin",
        type=float,
        default=defaults.teacher_extra_margin,
        help="metres added to the CEC's obstacle back-off for the labelling CEC (0: default CEC)",
    )
    parser.add_argument("--save-data", type=Path, help="also save the aggregated training data")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.set_defaults(func=run)


def _config(args: argparse.Namespace) -> DistillConfig:
    try:
        hidden = tuple(int(h) for h in str(args.hidden).split(",") if h.strip())
    except ValueError as exc:
        from torchctrl.scenario import ConfigError

        raise ConfigError(
            f"hidden: expected comma-separated integers, got {args.hidden!r}"
        ) from exc
    return DistillConfig(
        network=NetworkConfig(hidden=hidden),
        scenarios=tuple(s.strip() for s in str(args.scenarios).split(",") if s.strip()),
        seed=args.seed,
        dagger_rounds=args.dagger_rounds,
        demo_episodes=args.demo_episodes,
        dagger_seeds=args.dagger_seeds,
        eval_seeds=args.eval_seeds,
        epochs=args.epochs,
        teacher_extra_margin=args.teacher_extra_margin,
    )


def _ratio_line(mine: dict[str, Any], cec: dict[str, Any]) -> str:
    parts = []
    for metric in ("err_trans", "err_rot"):
        a, b = mine["course"][metric]["mean"], cec["course"][metric]["mean"]
        parts.append(f"{metric} {a:.2f} vs {b:.2f} ({100 * (a / b - 1):+.1f} %)")
    hits = mine["collisions"]["seeds"]
    return (
        f"  {mine['scenario']:<11} MLP vs CEC, course metric: {', '.join(parts)}; "
        f"MLP seeds with a collision: {hits}/{len(mine['seeds'])}"
    )


def summary_metrics(mlp: dict[str, Any], cec: dict[str, Any]) -> dict[str, Any]:
    """What goes into meta.json ``metrics`` for one scenario."""

    def brief(rec: dict[str, Any]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for metric in ("course", "aligned"):
            out[metric] = {
                key: {s: rec[metric][key][s] for s in ("mean", "std", "min", "max")}
                for key in ("err_trans", "err_rot")
            }
        out["collision_seeds"] = rec["collisions"]["seeds"]
        clr = rec["min_clearance_m"]
        out["min_clearance_m"] = clr["min"] if clr else None
        if "latency_us" in rec:
            out["latency_us"] = rec["latency_us"]
        return out

    ratio = {
        key: mlp["course"][key]["mean"] / cec["course"][key]["mean"]
        for key in ("err_trans", "err_rot")
    }
    return {
        "seeds": f"{mlp['seeds'][0]}..{mlp['seeds'][-1]}",
        "n_seeds": len(mlp["seeds"]),
        "simulator": "torchctrl.sim (kinematic, common random numbers)",
        "mlp": brief(mlp),
        "cec": brief(cec),
        "course_ratio_mlp_over_cec": ratio,
    }


def _state_payload(policy: Any, config: DistillConfig) -> dict[str, Any]:
    """The unfused network (``MLPPolicy.state_dict()``) and its configuration, so the policy
    can be re-exported or fine-tuned without retraining: ``MLPPolicy(scenario,
    NetworkConfig(**payload["network"])).load_state_dict(payload["state_dict"])``."""
    net = config.network
    return {
        "format": "torchctrl-mlp-state/1",
        "network": {
            "ref_offsets": list(net.ref_offsets),
            "hidden": list(net.hidden),
            "activation": net.activation,
            "feature_clip": net.feature_clip,
        },
        "state_dict": policy.state_dict(),
    }


def run(args: argparse.Namespace) -> int:
    import torch

    from torchctrl.cec import CECPolicy
    from torchctrl.distill.data import load_demonstrations
    from torchctrl.distill.network import export_mlp, export_pt2
    from torchctrl.distill.train import check_compatible, distill
    from torchctrl.evaluate import evaluate_policy, print_records
    from torchctrl.export import load_policy, update_policy_metrics
    from torchctrl.io import atomic_write
    from torchctrl.scenario import load_scenario

    if bool(args.demos) == bool(args.collect):
        raise SystemExit(
            "torchctrl distill: give demonstration file(s) (from 'torchctrl demos') or "
            "--collect, not both and not neither"
        )
    if args.summary_seeds < 0:
        raise SystemExit("torchctrl distill: --summary-seeds must be ≥ 0")
    config = _config(args)
    scenarios = [load_scenario(s) for s in config.scenarios]
    start = time.perf_counter()
    demos = None
    if args.demos:
        missing = [str(p) for p in args.demos if not Path(p).is_file()]
        if missing:
            raise SystemExit(
                f"torchctrl distill: no such demonstration file(s) {missing}; generate them "
                "with 'torchctrl demos' or use --collect"
            )
        demos, demo_scenarios = load_demonstrations(args.demos)
        check_compatible(scenarios + demo_scenarios)
    result = distill(config, demos, args.logdir, progress=not args.no_progress)
    policy = result.policy
    phase = result.phases[result.selected]
    training = {
        "config": config.to_dict(),
        "data": {"samples": len(result.data), "episodes": result.data.n_episodes},
        "phases": [p.__dict__ for p in result.phases],
        "selected_phase": phase.name,
        "held_out_eval": [
            {"phase": p.name, **e["per_scenario"]}
            for p, e in zip(result.phases, result.evals, strict=True)
        ],
        "cec_held_out_eval": result.cec_eval["per_scenario"],
        "timings_s": result.timings_s,
        "run_dir": str(result.run_dir),
    }
    pt, pt2 = export_mlp(policy, args.out, scenarios[0], training)
    state = pt.with_suffix(".state.pt")
    atomic_write(state, lambda tmp: torch.save(_state_payload(policy, config), str(tmp)))
    train_s = time.perf_counter() - start
    print(
        f"distilled in {train_s:.1f} s: {len(result.data)} labelled states, "
        f"{policy.n_parameters} parameters, selected phase {phase.name!r}; "
        f"wrote {pt}, {pt2} and {state} (TensorBoard: {result.run_dir})"
    )
    if args.save_data:
        result.data.save(args.save_data)
        print(f"wrote {args.save_data}")
    if args.summary_seeds == 0:
        return 0

    seeds = list(range(args.summary_seeds))
    mlp_records, _ = evaluate_policy(str(pt), scenarios, seeds)
    cec_records = []
    for sc in scenarios:
        recs, _ = evaluate_policy(
            ("cec", CECPolicy(sc, record=False)), [sc], seeds, latency_calls=100
        )
        cec_records += recs
    print(f"closed loop on noise seeds 0..{len(seeds) - 1} (same noise for both):")
    print_records([r for pair in zip(mlp_records, cec_records, strict=True) for r in pair])
    metrics: dict[str, Any] = {}
    for sc, mine, cec in zip(scenarios, mlp_records, cec_records, strict=True):
        print(_ratio_line(mine, cec))
        metrics[sc.name] = summary_metrics(mine, cec)
    update_policy_metrics(pt, metrics)
    meta = load_policy(pt).meta
    export_pt2(policy, pt2, meta)  # same metadata (with the metrics) in the .pt2
    total = time.perf_counter() - start
    print(f"total {total:.1f} s (distillation {train_s:.1f} s, summary {total - train_s:.1f} s)")
    ok = all(
        m["mlp"]["collision_seeds"] == 0 and max(m["course_ratio_mlp_over_cec"].values()) <= 1.10
        for m in metrics.values()
    )
    print(
        "targets (course err within 10 % of the CEC's, no collision): "
        + ("met" if ok else "NOT met")
    )
    return 0
