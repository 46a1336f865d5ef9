"""The main job, and the checkpoints it ships."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import REPO_ROOT, run_python

SHIPPED = ("gpi.pt", "mlp.pt")


@pytest.mark.slow
def test_quick_pipeline_end_to_end(tmp_path: Path) -> None:
    args = [
        sys.executable, "-m", "torchctrl.cli", "pipeline", "--quick",
        "--results", str(tmp_path / "results"), "--checkpoints", str(tmp_path / "ckpt"),
        "--logdir", str(tmp_path / "runs"),
    ]  # fmt: skip
    env = {**os.environ, "PYTHONWARNINGS": "ignore::DeprecationWarning"}
    proc = subprocess.run(args, capture_output=True, text=True, timeout=1500, env=env, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    results = tmp_path / "results"
    record = json.loads((results / "results.json").read_text())
    methods = {(r["method"], r["scenario"]) for r in record["kinematic"]}
    assert methods == {
        (m, s) for m in ("baseline", "cec", "gpi", "mlp") for s in ("seed", "course2025")
    }
    assert {r["method"] for r in record["mujoco"]} == {"baseline", "cec", "gpi", "mlp"}
    assert record["provenance"]["torchctrl_version"] and record["config"]["quick"] is True
    report = (results / "report.md").read_text()
    for needle in (
        "## Scenario `course2025` (kinematic)",
        "| gpi |",
        "| mlp |",
        "MuJoCo",
        "109.32",
    ):
        assert needle in report
    from matplotlib.image import imread

    for name in record["figures"]:
        image = imread(results / name)
        assert float(np.std(image[..., :3])) > 0.02, name
    assert "figures/gpi_convergence.png" in record["figures"]
    events = list((tmp_path / "runs").rglob("events.out.tfevents.*"))
    assert {p.parent.name for p in events} >= {"gpi", "evaluate"} and len(events) >= 3
    for name in ("gpi.pt", "mlp.pt", "mlp.pt2"):
        assert (tmp_path / "ckpt" / name).stat().st_size > 1000
    # a second run finds every stage up to date
    proc = subprocess.run(args, capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path)
    assert proc.returncode == 0 and proc.stdout.count("up to date, skipped") == 6, proc.stdout


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_checkpoint_contract_and_recorded_metrics(name: str) -> None:
    path = REPO_ROOT / "checkpoints" / name
    assert path.is_file(), f"{path} is not shipped; run `torchctrl pipeline`"
    code = f"""
import json, sys, torch
extra = {{"meta.json": ""}}
policy = torch.jit.load({str(path)!r}, _extra_files=extra)
assert "torchctrl" not in sys.modules
meta = json.loads(extra["meta.json"])
state = torch.tensor([[1.3, 0.0, 1.5708], [0.0, 0.0, 0.0], [50.0, -50.0, 9.0]])
u = policy(state, torch.tensor([0, 57, 1000]))
one = policy(state[1:2], torch.tensor([57]))
print(json.dumps({{"meta": meta, "u": u.tolist(), "one": one.tolist()}}))
"""
    out = json.loads(run_python(code))
    meta = out["meta"]
    assert meta["format"] == "torchctrl-policy/1"
    assert meta["kind"] in ("gpi-tabular", "mlp")
    for key in ("torchctrl_version", "git_commit", "date"):
        assert meta["training"][key], key
    from torchctrl.scenario import Scenario

    scenario = Scenario.from_dict(meta["scenario"])
    u = np.array(out["u"])
    assert np.all(u[:, 0] >= scenario.v_bounds[0]) and np.all(u[:, 0] <= scenario.v_bounds[1])
    assert np.all(np.abs(u[:, 1]) <= scenario.w_bounds[1])
    np.testing.assert_allclose(out["one"][0], u[1], atol=1e-6)
    # the metrics recorded by the pipeline are what the evaluator measures today
    recorded = meta["metrics"]["pipeline"]
    first, last = recorded["seeds"]
    from torchctrl.evaluate import evaluate_policy, scenarios_from_arg

    records, _ = evaluate_policy(str(path), scenarios_from_arg("both"), range(first, last + 1), 0)
    for rec in records:
        for metric in ("course", "aligned"):
            for err in ("err_trans", "err_rot"):
                assert rec[metric][err]["mean"] == pytest.approx(
                    recorded[rec["scenario"]][metric][err]["mean"], rel=1e-3
                ), (rec["scenario"], metric, err)
        assert rec["collisions"]["seeds"] == recorded[rec["scenario"]]["collision_seeds"]
