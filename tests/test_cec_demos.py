"""Tests of the CEC demonstrations, the report baseline and the ``cec``/``demos`` commands."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from torchctrl.cec import STATUSES, CECConfig
from torchctrl.cec.demos import DEMOS_FORMAT, DemoConfig, generate_demos, load_demos
from torchctrl.cec.report_baseline import ReportCEC
from torchctrl.cli import main
from torchctrl.model import dynamics, error_state, reference_state
from torchctrl.scenario import ConfigError, preset
from torchctrl.sim import draw_noise


def test_demos_file_round_trip_labels_and_determinism(tmp_path: Path) -> None:
    cfg = DemoConfig(episodes=4, steps=12, seed=3, workers=1, dart_fraction=0.5)
    path = tmp_path / "demos.pt"
    made = generate_demos(cfg, out=path, progress=False)
    demos = load_demos(path)
    assert len(demos) == len(made) == 48
    t = demos.tensors
    assert t["state"].shape == (48, 3) and t["state"].dtype == torch.float64
    assert t["k"].dtype == torch.int64 and t["plan_u"].shape == (48, 15, 2)
    assert t["plan_x"].shape == (48, 16, 3)
    assert demos.statuses == STATUSES and bool(demos.optimal_mask().all())
    # the label is the plan's first control and inside the bounds
    torch.testing.assert_close(t["u"].float(), t["plan_u"][:, 0], atol=1e-6, rtol=0)
    low = torch.tensor(demos.scenario.control_low, dtype=torch.float64)
    high = torch.tensor(demos.scenario.control_high, dtype=torch.float64)
    assert bool(((t["u"] >= low - 1e-9) & (t["u"] <= high + 1e-9)).all())
    # the error is the state against the reference of its own step
    ref = reference_state(demos.scenario, t["k"])
    torch.testing.assert_close(t["error"], error_state(t["state"], ref))
    # consecutive states follow the plant under the applied control plus bounded noise
    same_ep = (t["episode"][1:] == t["episode"][:-1]).numpy()
    nxt = dynamics(t["state"][:-1], t["u_applied"][:-1], 0.5, demos.scenario.plant)
    gap = (t["state"][1:] - nxt).abs().numpy()[same_ep]
    assert gap.max() < 0.3 and gap.max() > 0  # the motion noise, σ = 0.04
    # DART episodes execute something other than the label; the others execute the label
    dart = t["dart"].numpy()
    assert dart.any() and (~dart).any()
    assert np.allclose(t["u"][~dart].numpy(), t["u_applied"][~dart].numpy())
    assert not np.allclose(t["u"][dart].numpy(), t["u_applied"][dart].numpy())
    # the motion noise is the loop's: draw_noise of the episode's noise seed, exactly
    first = t["episode"] == 0
    noise = draw_noise(demos.scenario, int(t["noise_seed"][first][0]), cfg.steps)
    states, applied = t["state"][first], t["u_applied"][first]
    nxt = dynamics(states[:-1], applied[:-1], 0.5, demos.scenario.plant, noise[:-1])
    torch.testing.assert_close(nxt, states[1:], atol=1e-12, rtol=0)
    # episodes start at different phases
    starts = t["k"][t["t"] == 0]
    assert len(set(starts.tolist())) > 1
    assert demos.config["seed"] == 3 and demos.config["cec"]["horizon"] == 15
    raw = torch.load(path, weights_only=True)
    assert raw["format"] == DEMOS_FORMAT and "git_commit" in raw["provenance"]
    # two workers give exactly the same data (seeded per episode)
    par = generate_demos(
        DemoConfig(episodes=4, steps=12, seed=3, workers=2, dart_fraction=0.5), progress=False
    )
    assert set(par.tensors) == set(t)
    for key, value in t.items():
        assert torch.equal(par.tensors[key], value), key
    assert raw["timings"]["solve_ms"].shape == (48,)


@pytest.mark.slow
def test_demos_on_ray_equal_the_local_ones(tmp_path: Path) -> None:
    """``--backend ray`` (a local Ray with two actors) gives the same tensors, bit for bit."""
    ray = pytest.importorskip("ray")
    local = tmp_path / "b.pt"
    on_ray = tmp_path / "a.pt"
    common = ["demos", "--scenario", "seed", "--episodes", "2", "--steps", "20", "--no-progress"]
    assert main([*common, "--backend", "local", "--out", str(local)]) == 0
    try:
        assert main([*common, "--backend", "ray", "--out", str(on_ray)]) == 0
    finally:
        ray.shutdown()
    a, b = load_demos(on_ray).tensors, load_demos(local).tensors
    assert set(a) == set(b)
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_demo_config_validation_and_bad_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="^dart_fraction:"):
        DemoConfig(dart_fraction=1.5)
    with pytest.raises(ConfigError, match="^episodes:"):
        DemoConfig(episodes=0)
    bad = tmp_path / "bad.pt"
    torch.save({"format": "something-else"}, bad)
    with pytest.raises(ValueError, match="format"):
        load_demos(bad)
    with pytest.raises(FileNotFoundError):
        load_demos(tmp_path / "missing.pt")


def test_report_baseline_rebuilds_and_solves_cold() -> None:
    scenario = preset("seed")
    base = ReportCEC(scenario)
    u = base(torch.tensor([list(scenario.initial_state)], dtype=torch.float32), torch.tensor([0]))
    assert u.shape == (1, 2) and bool(torch.isfinite(u).all())
    assert base.counts["ok"] + base.counts["failed"] == 1 and len(base.solve_ms) == 1


def test_cec_command_prints_the_table_and_writes_json(tmp_path: Path, capsys) -> None:
    out = tmp_path / "cec.json"
    assert main(["cec", "--seeds", "1", "--scenario", "seed", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "cec" in text and "course err_trans" in text and "solves" in text
    data = json.loads(out.read_text())
    rec = data["records"][0]
    assert rec["scenario"] == "seed" and rec["cec"]["solves"] == 240
    statuses = rec["cec"]["status_counts"]
    assert sum(statuses.values()) == 240
    assert rec["cec"]["failures"] == 240 - statuses.get("ok", 0)


def test_demos_command_writes_a_loadable_file(tmp_path: Path, capsys) -> None:
    out = tmp_path / "d.pt"
    args = ["demos", "--episodes", "2", "--steps", "5", "--workers", "1", "--out", str(out)]
    assert main(args + ["--no-progress", "--cec.solver", "ipopt"]) == 0
    assert "labelled states" in capsys.readouterr().out
    demos = load_demos(out)
    assert len(demos) == 10 and demos.config["cec"]["solver"] == "ipopt"
    assert CECConfig(**demos.config["cec"]).solver == "ipopt"
