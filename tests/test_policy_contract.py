"""The exported-policy contract (docs/policy.md), on the baseline policy."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from tests.conftest import run_python
from torchctrl.export import (
    POLICY_FORMAT,
    PolicyFileError,
    load_policy,
    policy_meta,
    save_policy,
    update_policy_metrics,
)
from torchctrl.policies import ProportionalPolicy
from torchctrl.scenario import Scenario


@pytest.fixture
def baseline_file(tmp_path: Path, seed_scenario: Scenario) -> Path:
    path = tmp_path / "baseline.pt"
    meta = policy_meta("baseline", seed_scenario, {"k_v": 0.55, "k_w": 1.0}, {"note": "test"})
    save_policy(ProportionalPolicy(seed_scenario), path, meta)
    return path


def test_fresh_process_loads_through_the_contract_alone(
    baseline_file: Path, seed_scenario: Scenario
) -> None:
    code = f"""
import json, sys, torch
extra = {{"meta.json": ""}}
policy = torch.jit.load({str(baseline_file)!r}, _extra_files=extra)
meta = json.loads(extra["meta.json"])
assert "torchctrl" not in sys.modules
state = torch.tensor([[1.3, 0.0, 1.5708], [0.0, 0.0, 10.0]])
u = policy(state, torch.tensor([0, 250]))
print(json.dumps({{"u": u.tolist(), "meta": meta}}))
"""
    out = json.loads(run_python(code))
    eager = ProportionalPolicy(seed_scenario)(
        torch.tensor([[1.3, 0.0, 1.5708], [0.0, 0.0, 10.0]]), torch.tensor([0, 250])
    )
    torch.testing.assert_close(torch.tensor(out["u"]), eager)
    meta = out["meta"]
    assert meta["format"] == POLICY_FORMAT and meta["kind"] == "baseline"
    assert Scenario.from_dict(meta["scenario"]) == seed_scenario
    for key in ("torchctrl_version", "git_commit", "date"):
        assert key in meta["training"]
    assert meta["metrics"] == {"note": "test"}


def test_contract_behaviour(baseline_file: Path) -> None:
    policy = load_policy(baseline_file)
    batch = torch.tensor([[1.0, 2.0, 3.0], [-50.0, 80.0, -1e4], [1e6, -1e6, 0.0]])
    k = torch.tensor([0, 7, 123456])
    u = policy(batch, k)
    assert u.dtype == torch.float32 and u.shape == (3, 2)
    assert torch.all(u[:, 0] >= 0.1) and torch.all(u[:, 0] <= 1.0)
    assert torch.all(u[:, 1] >= -1.0) and torch.all(u[:, 1] <= 1.0)
    for row in range(3):  # one row alone gives the same answer as inside the batch
        torch.testing.assert_close(policy(batch[row : row + 1], k[row : row + 1]), u[row : row + 1])
    # k is taken modulo the period
    torch.testing.assert_close(policy(batch, k + 100), u)
    with pytest.raises(Exception, match=r"state must have shape \[B, 3\]"):
        policy(torch.zeros(3), torch.tensor([0]))
    with pytest.raises(Exception, match="state must be float32"):
        policy(torch.zeros(1, 3, dtype=torch.float64), torch.tensor([0]))
    with pytest.raises(Exception, match="k must be int64"):
        policy(torch.zeros(1, 3), torch.tensor([0], dtype=torch.int32))
    with pytest.raises(Exception, match=r"k must have shape \[B\]"):
        policy(torch.zeros(2, 3), torch.tensor([0]))
    with pytest.raises(Exception, match="NaN"):
        policy(torch.tensor([[math.nan, 0.0, 0.0]]), torch.tensor([0]))


def test_metrics_update_and_bad_files(baseline_file: Path, tmp_path: Path) -> None:
    update_policy_metrics(baseline_file, {"course2025": {"err_trans": 1.0}})
    meta = load_policy(baseline_file).meta
    assert meta["metrics"] == {"note": "test", "course2025": {"err_trans": 1.0}}
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a model")
    with pytest.raises(PolicyFileError, match="not a TorchScript file"):
        load_policy(junk)
    with pytest.raises(PolicyFileError, match="no such policy file"):
        load_policy(tmp_path / "missing.pt")
    bare = tmp_path / "bare.pt"
    torch.jit.save(torch.jit.script(torch.nn.Identity()), str(bare))
    with pytest.raises(PolicyFileError, match="no meta.json"):
        load_policy(bare)
    with pytest.raises(PolicyFileError, match="missing key"):
        save_policy(torch.nn.Identity(), tmp_path / "x.pt", {"format": POLICY_FORMAT})
    assert not (tmp_path / "x.pt").exists()
