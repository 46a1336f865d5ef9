"""Benchmark the GPI build and solve; print one JSON object.

Default: the report's grid (29×29×20×100 states, 25 actions) — build, solve to the default
tolerance (Bellman residual ≤ 1e-3, checked in float64), timing of the core operation (one
full Bellman backup = a CSR matvec per time layer), the bytes it must touch and the
machine's large-array read bandwidth measured in the same run, and the same MDP solved by
QuantEcon's ``DiscreteDP`` (modified policy iteration, its fastest method here; a
benchmark-only extra: ``pip install quantecon``) in a child process.

``--grid 21,29,41,61 --theta 20,40`` runs a sweep instead (each grid point in its own child
process so that its peak RSS is its own) and reports how time and memory grow, plus the
largest grid predicted to fit in ``--memory-gib`` (24 by default).

``--policy checkpoints/gpi.state.pt`` instead times the exported policy's single-state call
(median, p95 over ``--calls`` calls on states near the reference, torch.jit.script + freeze as
exported): nearest cell (the baseline), the generic lookahead (searchsorted cells) and the
fused lookahead (the default on uniform axes), all in the same run.

Usage: python scripts/bench_gpi.py [--threads 2] [--no-peer] [--grid 21,29,41 --theta 20,40]
       python scripts/bench_gpi.py --policy checkpoints/gpi.state.pt [--calls 2000]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from typing import Any

import numpy as np
import torch


def peak_rss_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # Linux: KiB


def bandwidth_probe(gib: float = 1.0, repeats: int = 7) -> dict[str, float]:
    """Large-array read bandwidth: torch.sum over a float32 array much larger than the caches."""
    x = torch.ones(int(gib * 2**30 / 4), dtype=torch.float32)
    x.sum()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        x.sum()
        times.append(time.perf_counter() - t0)
    nbytes = x.numel() * 4
    del x
    return {"median_gbps": nbytes / np.median(times) / 1e9, "best_gbps": nbytes / min(times) / 1e9}


def grid_config(nx: int, nt: int):
    from torchctrl.gpi import GridConfig

    return GridConfig(x_points=nx, y_points=nx, theta_bins=nt)


def build_and_solve(nx: int, nt: int, repeats: int) -> tuple[dict[str, Any], Any, Any]:
    from torchctrl.gpi import Grid, SolverConfig, bellman_residual, build_transitions, solve
    from torchctrl.gpi.solver import _layer_q
    from torchctrl.scenario import preset

    sc = preset("seed")
    t0 = time.perf_counter()
    grid = Grid(grid_config(nx, nt), sc)
    model = build_transitions(sc, grid)
    build_s = time.perf_counter() - t0
    cfg = SolverConfig()
    result = solve(model, cfg)
    solve_s = result.solve_s
    rss_after_solve = peak_rss_gib()
    t0 = time.perf_counter()
    residual64 = bellman_residual(model, result.values, cfg.gamma)
    verify_s = time.perf_counter() - t0
    # the core operation: one full float32 Bellman backup (every layer, every action)
    n = grid.period
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for k in range(n):
            _layer_q(model, k, result.values[(k + 1) % n], cfg.gamma)
        times.append(time.perf_counter() - t0)
    rows = n * grid.n_states * grid.n_actions
    touched = (
        model.nnz * (4 + 4)  # values + column indices
        + n * (grid.n_states * grid.n_actions + 1) * 4  # row pointers, read once per layer
        + rows * 4 * 2  # stage costs read, Q written
        + n * (grid.n_states + 1) * 4  # V_{k+1} read (at least once)
    )
    med = float(np.median(times))
    out = {
        "grid": [nx, nx, nt, n],
        "actions": grid.n_actions,
        "states": n * grid.n_states,
        "rows": rows,
        "nnz": model.nnz,
        "mdp_gib": model.nbytes / 2**30,
        "build_s": build_s,
        "solve_s": solve_s,
        "build_plus_solve_s": build_s + solve_s,
        "converged": result.converged,
        "improvement_sweeps": result.improvements,
        "backups": result.backups,
        "eval_backups": result.eval_backups,
        "bellman_residual": result.residual,
        "bellman_residual_float64": residual64,
        "verify_s": verify_s,
        "peak_rss_gib": rss_after_solve,
        "full_backup_ms": {
            "median": med * 1e3,
            "p95": float(np.percentile(times, 95)) * 1e3,
            "repeats": repeats,
        },
        "ms_per_backup": med * 1e3 / n,
        "ms_per_backup_note": "one layer backup (all S·A rows of one time layer); a full sweep is N of them",
        "bytes_per_full_backup": touched,
        "effective_gbps": touched / med / 1e9,
        "sweep_history": [
            {"kind": h.kind, "residual": h.residual, "changes": h.policy_changes, "s": h.seconds}
            for h in result.history
        ],
    }
    return out, model, result


def peer_solve(nx: int, nt: int, tol: float) -> dict[str, Any]:
    """QuantEcon DiscreteDP on the same MDP (state-action-pair form, sparse Q)."""
    import scipy.sparse as sp
    from quantecon.markov import DiscreteDP

    from torchctrl.gpi import Grid, SolverConfig, bellman_residual, build_transitions
    from torchctrl.scenario import preset

    sc = preset("seed")
    grid = Grid(grid_config(nx, nt), sc)
    model = build_transitions(sc, grid)
    gamma = SolverConfig().gamma
    n, s, a = grid.period, grid.n_states, grid.n_actions
    g = model.global_csr()
    crow = g.crow_indices().numpy()
    cols = g.col_indices().numpy().astype(np.int32)
    vals = g.values().numpy().astype(np.float64)
    del g
    n_states = n * s + 1
    pairs = n * s * a
    # append the lost state's single action: stay lost, cost lost_cost
    crow = np.concatenate([crow, [crow[-1] + 1]])
    cols = np.concatenate([cols, [n * s]]).astype(np.int32)
    vals = np.concatenate([vals, [1.0]])
    q = sp.csr_matrix((vals, cols, crow), shape=(pairs + 1, n_states))
    del vals, cols, crow
    reward = -np.concatenate([model.cost.double().numpy().reshape(-1), [model.config.lost_cost]])
    s_idx = np.concatenate([np.repeat(np.arange(n * s), a), [n * s]])
    a_idx = np.concatenate([np.tile(np.arange(a), n * s), [0]])
    del model
    t0 = time.perf_counter()
    ddp = DiscreteDP(reward, q, gamma, s_idx, a_idx)
    setup_s = time.perf_counter() - t0
    # MPI stops when span(Tv − v) < ε(1 − β)/β: pick ε so that this is the same tolerance
    eps = tol * gamma / (1 - gamma)
    t0 = time.perf_counter()
    res = ddp.solve(method="modified_policy_iteration", epsilon=eps, k=20)
    peer_s = time.perf_counter() - t0
    v = -res.v
    # check the peer's answer with our float64 residual on the same P and L
    model = build_transitions(sc, grid)
    values = torch.tensor(
        np.concatenate([v[: n * s].reshape(n, s), np.full((n, 1), v[-1])], axis=1)
    )
    resid = bellman_residual(model, values, gamma)
    return {
        "peer": "quantecon.markov.DiscreteDP modified_policy_iteration (k=20)",
        "peer_epsilon": eps,
        "peer_setup_s": setup_s,
        "peer_solve_s": peer_s,
        "peer_iterations": int(res.num_iter),
        "peer_bellman_residual_float64": resid,
        "peer_peak_rss_gib": peak_rss_gib(),
    }


def run_child(args: list[str], timeout: float) -> dict[str, Any]:
    cmd = [sys.executable, os.path.abspath(__file__), *args]
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout} s"}
    if out.returncode != 0:
        return {
            "error": out.stderr.strip().splitlines()[-1]
            if out.stderr.strip()
            else f"exit {out.returncode}"
        }
    return json.loads(out.stdout.strip().splitlines()[-1])


def predicted_gib(nx: int, nt: int, actions: int = 25, period: int = 100, width: int = 9) -> float:
    """MDP storage: rows × width × (4 B value + 4 B column) + row pointers + float32 costs."""
    rows = nx * nx * nt * actions * period
    return (rows * width * 8 + rows * 4 * 2) / 2**30


def policy_latency(checkpoint: str, calls: int) -> dict[str, Any]:
    """Single-state latency (µs) of the policy modes for a solver checkpoint, same run."""
    from torchctrl.gpi import Grid
    from torchctrl.gpi.checkpoint import load_checkpoint
    from torchctrl.gpi.policy import GpiTabularPolicy
    from torchctrl.gpi.train import GpiConfig, lookahead_candidates, lookahead_margin
    from torchctrl.scenario import Scenario

    ckpt = load_checkpoint(checkpoint)
    keys = ("grid", "mdp", "solver", "scenario", "lookahead_margin", "lookahead_margin_sigmas")
    cfg = GpiConfig.from_dict({k: v for k, v in ckpt["config"].items() if k in keys})
    scenario = Scenario.from_dict(ckpt["scenario"])
    grid = Grid(cfg.grid, scenario)
    gamma = cfg.solver.gamma
    margin = lookahead_margin(cfg, scenario)
    lost = cfg.mdp.lost_cost / (1 - gamma)
    charge = ckpt["config"].get("lookahead_collision_cost") or (
        cfg.mdp.collision_cost + gamma * lost
    )
    cand = lookahead_candidates(scenario, tuple(ckpt["config"].get("lookahead_grid", (9, 9))))

    def build(lookahead: bool, fast: bool) -> Any:
        mod = GpiTabularPolicy(
            scenario,
            grid,
            ckpt["policy"],
            ckpt["values"],
            gamma,
            lost,
            lookahead=lookahead,
            candidates=cand,
            next_collision=(charge, margin),
        )
        mod.fast = mod.fast and fast
        return torch.jit.freeze(torch.jit.script(mod).eval())

    gen = torch.Generator().manual_seed(0)
    ref = torch.tensor(scenario.reference_table(), dtype=torch.float32)
    ks = torch.randint(0, 10 * scenario.period_steps, (calls,), generator=gen)
    states = ref[ks % scenario.period_steps] + 0.3 * torch.randn(calls, 3, generator=gen)
    modes = {
        "nearest": build(False, False),
        "lookahead_generic": build(True, False),
        "lookahead_fused": build(True, True),
    }
    samples: dict[str, list[float]] = {m: [] for m in modes}
    with torch.no_grad():
        for i in range(-50, calls):  # interleaved, so that load changes hit every mode alike
            for name, mod in modes.items():
                s, k = states[i : i + 1], ks[i : i + 1]
                t0 = time.perf_counter()
                mod(s, k)
                if i >= 0:
                    samples[name].append((time.perf_counter() - t0) * 1e6)
    out: dict[str, Any] = {"checkpoint": checkpoint, "calls": calls, "candidates": len(cand)}
    for name, us in samples.items():
        out[f"{name}_median_us"] = float(np.median(us))
        out[f"{name}_p95_us"] = float(np.percentile(us, 95))
    out["fused_over_nearest"] = out["lookahead_fused_median_us"] / out["nearest_median_us"]
    out["generic_over_fused"] = (
        out["lookahead_generic_median_us"] / out["lookahead_fused_median_us"]
    )
    return out


def run_sweep(args: argparse.Namespace, child_flags: list[str], threads: int) -> dict[str, Any]:
    """The ``--grid``/``--theta`` sweep: each point in a child process, plus the largest grid
    predicted to fit in ``--memory-gib``."""
    points = []
    for nt in (int(v) for v in args.theta.split(",")):
        for nx in (int(v) for v in args.grid.split(",")):
            pred = predicted_gib(nx, nt)
            if pred > args.max_gib:
                points.append(
                    {
                        "grid": [nx, nx, nt, 100],
                        "skipped": f"predicted MDP {pred:.1f} GiB > --max-gib {args.max_gib}",
                        "predicted_mdp_gib": pred,
                    }
                )
                continue
            res = run_child(["--single", f"{nx},{nt}", *child_flags], timeout=1800)
            res["predicted_mdp_gib"] = pred
            res.pop("sweep_history", None)
            points.append(res)
            print(
                json.dumps(
                    {
                        "progress": res.get("grid"),
                        "build_s": res.get("build_s"),
                        "solve_s": res.get("solve_s"),
                        "peak_rss_gib": res.get("peak_rss_gib"),
                    }
                ),
                file=sys.stderr,
            )
    # largest square grid that fits: storage + ~1 GiB of working memory, per θ resolution
    largest = {}
    for nt in (int(v) for v in args.theta.split(",")):
        nx = 3
        while predicted_gib(nx + 2, nt) + 1.0 <= args.memory_gib:
            nx += 2
        largest[str(nt)] = {"points_per_axis": nx, "predicted_mdp_gib": predicted_gib(nx, nt)}
    return {
        "threads": threads,
        "bandwidth_probe_gbps": bandwidth_probe()["median_gbps"],
        "sweep": points,
        "largest_fitting_grid": largest,
        "memory_gib": args.memory_gib,
    }


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument("--repeats", type=int, default=7, help="timed full backups")
    p.add_argument("--no-peer", action="store_true", help="skip the QuantEcon peer")
    p.add_argument("--peer-timeout", type=float, default=1200.0)
    p.add_argument("--grid", default=None, help="sweep: points per position axis, e.g. 21,29,41,61")
    p.add_argument("--theta", default="20", help="sweep: heading bins, e.g. 20,40")
    p.add_argument(
        "--memory-gib",
        type=float,
        default=24.0,
        help="machine memory for the 'largest grid' estimate",
    )
    p.add_argument(
        "--max-gib", type=float, default=14.0, help="skip sweep points predicted above this"
    )
    p.add_argument("--policy", default=None, help="time the policy modes of this checkpoint")
    p.add_argument("--calls", type=int, default=2000, help="--policy: single-state calls")
    p.add_argument("--single", default=None, help=argparse.SUPPRESS)
    p.add_argument("--peer-only", default=None, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    threads = torch.get_num_threads()
    if args.policy:
        out = policy_latency(args.policy, args.calls)
        out["threads"] = threads
        out["load_average"] = os.getloadavg()
        print(json.dumps(out, indent=1))
        return
    if args.single:
        nx, nt = (int(v) for v in args.single.split(","))
        out, _, _ = build_and_solve(nx, nt, args.repeats)
        print(json.dumps(out))
        return
    if args.peer_only:
        nx, nt = (int(v) for v in args.peer_only.split(","))
        print(json.dumps(peer_solve(nx, nt, 1e-3)))
        return
    child_flags = ["--threads", str(threads), "--repeats", str(args.repeats)]
    if args.grid:
        print(json.dumps(run_sweep(args, child_flags, threads), indent=1))
        return
    probe = bandwidth_probe()
    main_res = run_child(["--single", "29,20", *child_flags], timeout=1800)
    result: dict[str, Any] = {"threads": threads, **main_res}
    result["bandwidth_probe_gbps"] = probe["median_gbps"]
    result["bandwidth_probe_best_gbps"] = probe["best_gbps"]
    if "effective_gbps" in main_res:
        result["effective_over_probe"] = main_res["effective_gbps"] / probe["median_gbps"]
    if not args.no_peer:
        peer = run_child(["--peer-only", "29,20", *child_flags], timeout=args.peer_timeout)
        result.update(peer)
        if "peer_solve_s" in peer and "solve_s" in main_res:
            result["speedup_vs_peer"] = peer["peer_solve_s"] / main_res["solve_s"]
    result["load_average"] = os.getloadavg()
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
