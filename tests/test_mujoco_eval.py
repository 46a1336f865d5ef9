"""The MuJoCo evaluator: any exported policy file, the kinematic metrics, the gap, the CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from tests.conftest import REPO_ROOT, run_python
from torchctrl.evaluate import evaluate_mujoco, kinematic_gap, summarize_mujoco
from torchctrl.evaluate import format_mujoco_report as format_report
from torchctrl.export import load_policy, policy_meta, save_policy
from torchctrl.metrics import format_table, summarize
from torchctrl.mujoco_sim.evaluate import check_scenario_matches, simulate_mujoco
from torchctrl.policies import ProportionalPolicy
from torchctrl.scenario import ConfigError, Scenario, preset
from torchctrl.sim import SimulationError, draw_noise, simulate

SHORT = 30
"""Control steps of the short in-process runs (15 s of simulated time)."""


@pytest.fixture(scope="module")
def short_scenario() -> Scenario:
    return preset("seed").replace(episode_steps=SHORT)


@pytest.fixture
def baseline_file(tmp_path: Path, seed_scenario: Scenario) -> Path:
    """The course baseline exported through the contract into a temporary file."""
    path = tmp_path / "baseline.pt"
    meta = policy_meta("baseline", seed_scenario, {"k_v": 0.55, "k_w": 1.0})
    save_policy(ProportionalPolicy(seed_scenario), path, meta)
    return path


def test_rollout_has_the_kinematic_layout(short_scenario: Scenario, baseline_file: Path) -> None:
    policy = load_policy(baseline_file).module
    result = simulate_mujoco(short_scenario, policy, [3, 4])
    ro = result.rollout
    assert ro.states.shape == (2, SHORT + 1, 3) and ro.states.dtype == torch.float64
    assert ro.controls.shape == (2, SHORT, 2)
    assert result.contacts.shape == (2, SHORT) and result.contacts.dtype == torch.bool
    assert torch.isfinite(ro.states).all()
    # The same disturbances as the kinematic simulator's, per seed (common random numbers).
    assert torch.equal(ro.noise[1], draw_noise(short_scenario, 4, SHORT))
    # The robot moved, and controls stayed in the bounds.
    assert float((ro.states[:, -1, :2] - ro.states[:, 0, :2]).norm(dim=-1).min()) > 0.5
    low, high = torch.tensor(short_scenario.control_low), torch.tensor(short_scenario.control_high)
    assert bool(((ro.controls >= low.double()) & (ro.controls <= high.double())).all())
    # summarize / format_table of the kinematic evaluator apply unchanged.
    record = summarize_mujoco(result, "baseline")
    assert record["plant"] == "mujoco"
    assert record["course"]["err_trans"]["mean"] == pytest.approx(
        summarize(ro, "x")["course"]["err_trans"]["mean"]
    )
    assert "baseline" in format_table([record])
    assert record["mujoco"]["contact_collisions"]["per_seed"] == result.contacts.sum(1).tolist()


def test_a_batch_row_equals_a_single_run(short_scenario: Scenario, baseline_file: Path) -> None:
    policy = load_policy(baseline_file).module
    batch = simulate_mujoco(short_scenario, policy, [0, 7]).rollout.states
    single = simulate_mujoco(short_scenario, policy, [7]).rollout.states
    assert torch.equal(batch[1], single[0])  # MuJoCo is deterministic, rows independent
    assert not torch.equal(batch[0], batch[1])  # different seeds, different disturbances


def test_mujoco_stays_close_to_the_kinematic_plant(
    short_scenario: Scenario, baseline_file: Path
) -> None:
    """Without obstacles (the baseline drives through them) the two paths agree over 15 s."""
    policy = load_policy(baseline_file).module
    seeds = [1, 2]
    open_floor = short_scenario.replace(obstacles=())
    mj = simulate_mujoco(open_floor, policy, seeds).rollout
    kin = simulate(open_floor, policy, seeds)
    deviation = (mj.states[:, :, :2] - kin.states[:, :, :2]).norm(dim=-1).max()
    assert float(deviation) < 0.25
    gap = kinematic_gap(summarize_mujoco_light(mj), summarize(kin, "kin"))
    assert abs(gap["course"]["err_trans"]["rel"]) < 0.15


def summarize_mujoco_light(rollout: object) -> dict:
    """A summarize() record with an empty MuJoCo section (enough for kinematic_gap)."""
    record = summarize(rollout, "mj")  # type: ignore[arg-type]
    record["mujoco"] = {"contact_collisions": {"seeds": 0}}
    return record


def test_bad_policy_output_is_a_clear_error(short_scenario: Scenario) -> None:
    def nan_policy(state: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        return torch.full((state.shape[0], 2), float("nan"))

    with pytest.raises(SimulationError, match="non-finite"):
        simulate_mujoco(short_scenario, nan_policy, [0], steps=2)

    def wrong_shape(state: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        return torch.zeros(2)

    with pytest.raises(SimulationError, match="shape"):
        simulate_mujoco(short_scenario, wrong_shape, [0], steps=2)


def test_scenario_must_match_the_policy(seed_scenario: Scenario) -> None:
    with pytest.raises(ConfigError, match="v_bounds"):
        check_scenario_matches(seed_scenario.replace(v_bounds=(0.0, 1.0)), seed_scenario)
    assert check_scenario_matches(preset("course2025"), seed_scenario) == ["plant"]


def test_evaluate_mujoco_reports_the_gap(baseline_file: Path, tmp_path: Path) -> None:
    scenario_file = tmp_path / "short.json"
    preset("seed").replace(episode_steps=SHORT).to_file(scenario_file)
    evaluation = evaluate_mujoco(baseline_file, [0, 1], scenario=str(scenario_file))
    assert evaluation.kinematic is not None and evaluation.gap is not None
    assert evaluation.scenario_differs == ["episode_steps"]
    g = evaluation.gap["course"]["err_trans"]
    assert g["mujoco"] == pytest.approx(evaluation.mujoco["course"]["err_trans"]["mean"])
    assert g["kinematic"] == pytest.approx(evaluation.kinematic["course"]["err_trans"]["mean"])
    assert g["rel"] == pytest.approx((g["mujoco"] - g["kinematic"]) / g["kinematic"])
    text = format_report(evaluation)
    assert "seed/mujoco" in text and "seed/kin" in text and "gap MuJoCo" in text
    json.dumps(evaluation.to_json())  # JSON-ready


def test_policy_written_by_one_process_drives_the_robot_in_another(tmp_path: Path) -> None:
    """A TorchScript file saved in one process runs through `torchctrl mujoco` in another."""
    policy_path = tmp_path / "p.pt"
    scenario_file = tmp_path / "short.json"
    run_python(
        "from torchctrl.scenario import preset\n"
        "from torchctrl.export import save_policy, policy_meta\n"
        "from torchctrl.policies import ProportionalPolicy\n"
        "sc = preset('seed')\n"
        "save_policy(ProportionalPolicy(sc, k_v=0.6), "
        f"{str(policy_path)!r}, policy_meta('baseline', sc, {{'k_v': 0.6}}))\n"
        f"sc.replace(episode_steps={SHORT}).to_file({str(scenario_file)!r})\n"
    )
    out_json = tmp_path / "out.json"
    env = dict(os.environ)
    env.setdefault("PYTHONWARNINGS", "ignore::DeprecationWarning")
    proc = subprocess.run(
        [
            sys.executable, "-m", "torchctrl.cli", "mujoco", str(policy_path),
            "--scenario", str(scenario_file), "--seeds", "2", "--first-seed", "5",
            "--json", "--no-progress", "--plot", str(tmp_path / "traj.png"),
            "--out", str(out_json), "--mjcf", str(tmp_path / "robot.xml"),
        ],
        cwd=REPO_ROOT, capture_output=True, text=True, timeout=300, env=env,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    printed = json.loads(proc.stdout)
    mj, kin = printed["records"]
    assert mj["plant"] == "mujoco" and kin["plant"] == "exact"
    assert mj["seeds"] == [5, 6] and mj["steps"] == SHORT
    assert (tmp_path / "traj.png").stat().st_size > 10_000
    assert json.loads(out_json.read_text())["provenance"]["torchctrl_version"]
    assert '<geom name="chassis"' in (tmp_path / "robot.xml").read_text()
    # This process, loading the same file, gets exactly the same MuJoCo run.
    policy = load_policy(policy_path).module
    here = simulate_mujoco(preset("seed").replace(episode_steps=SHORT), policy, [5, 6])
    assert summarize(here.rollout, "x")["course"]["per_seed"]["err_trans"] == pytest.approx(
        mj["course"]["per_seed"]["err_trans"], rel=1e-9
    )


def test_cli_rejects_a_file_that_is_not_a_policy(tmp_path: Path) -> None:
    from torchctrl.cli import main

    bogus = tmp_path / "bogus.pt"
    bogus.write_bytes(b"not torchscript")
    assert main(["mujoco", str(bogus), "--seeds", "1", "--no-progress"]) == 2


def test_a_policy_written_without_torchctrl_runs(tmp_path: Path) -> None:
    """The evaluator needs only the contract: a file from plain torch + json is enough."""
    policy_path = tmp_path / "plain.pt"
    scenario = preset("seed").replace(episode_steps=8)
    meta = {
        "format": "torchctrl-policy/1",
        "kind": "plain-circle",
        "scenario": scenario.to_dict(),
        "training": {"note": "hand-written in a process without torchctrl"},
        "metrics": {},
    }
    (tmp_path / "meta.json").write_text(json.dumps(meta))
    writer = tmp_path / "writer.py"  # TorchScript compiles from source: a file, not -c
    writer.write_text(
        "import json, sys, torch\n"
        "class Circle(torch.nn.Module):\n"
        "    def forward(self, state: torch.Tensor, k: torch.Tensor) -> torch.Tensor:\n"
        "        u = torch.tensor([[0.5, 0.4]], dtype=torch.float32)\n"
        "        return u.expand(state.shape[0], 2).clone()\n"
        "meta = open(sys.argv[2]).read()\n"
        "torch.jit.save(torch.jit.script(Circle()), sys.argv[1], _extra_files={'meta.json': meta})\n"
        "assert not any(m.startswith('torchctrl') for m in sys.modules)\n"
    )
    proc = subprocess.run(
        [sys.executable, str(writer), str(policy_path), str(tmp_path / "meta.json")],
        cwd=tmp_path, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    evaluation = evaluate_mujoco(policy_path, [0], kinematic=True)
    assert evaluation.mujoco["policy"] == "plain-circle:plain"
    states = evaluation.mujoco_rollout.rollout.states[0]
    # A 0.4 rad/s turn for 4 s: the heading advanced by about 1.6 rad (plus the noise).
    assert float(states[-1, 2] - states[0, 2]) == pytest.approx(1.6, abs=0.1)
    assert abs(evaluation.gap["course"]["err_trans"]["rel"]) < 0.05


@pytest.mark.slow
def test_one_full_episode_takes_at_most_five_seconds(baseline_file: Path) -> None:
    """The issue's speed target: one 240-step episode (120 s simulated) in ≤ 5 s on one core."""
    import time

    policy = load_policy(baseline_file).module
    scenario = preset("seed")
    simulate_mujoco(scenario.replace(episode_steps=2), policy, [0])  # warm-up
    start = time.perf_counter()
    result = simulate_mujoco(scenario, policy, [0])
    elapsed = time.perf_counter() - start
    assert result.rollout.states.shape[1] == 241
    assert elapsed <= 5.0, f"one episode took {elapsed:.2f} s"


def test_the_plants_know_nothing_of_scoring() -> None:
    """Importing the plants (and running one) loads neither the evaluator nor the metrics."""
    out = run_python(
        "import sys, torch\n"
        "import torchctrl.plant, torchctrl.sim, torchctrl.gym_env\n"
        "import torchctrl.mujoco_sim.env, torchctrl.mujoco_sim.mjcf, torchctrl.mujoco_sim.plant\n"
        "import torchctrl.mujoco_sim.evaluate, torchctrl.mujoco_sim.render\n"
        "from torchctrl.mujoco_sim.evaluate import simulate_mujoco\n"
        "from torchctrl.scenario import preset\n"
        "sc = preset('seed').replace(episode_steps=2)\n"
        "simulate_mujoco(sc, lambda s, k: torch.zeros(s.shape[0], 2), [0])\n"
        "print(sorted(m for m in ('torchctrl.evaluate', 'torchctrl.metrics') if m in sys.modules))\n"
    )
    assert out.strip() == "[]"
