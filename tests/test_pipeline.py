"""The main job, and the checkpoints it ships."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import REPO_ROOT, run_python
from torchctrl.export import load_policy
from torchctrl.pipeline.report import QUICK_BANNER

SHIPPED = ("gpi.pt", "mlp.pt", "mlp_distilled.pt")


QUICK_RUN = """
import json
from torchctrl.pipeline import PipelineConfig, output_dirs, run_pipeline
config = PipelineConfig(quick=True, progress=False)
results = run_pipeline(config, announce=lambda _m: None)
print(json.dumps({"skipped": [r.skipped for r in results],
                  "results": str(output_dirs(config).results),
                  "checkpoints": str(output_dirs(config).checkpoints),
                  "logdir": str(output_dirs(config).logdir)}))
"""


def _digests(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


def _tables(report: str) -> list[tuple[str, list[str], list[list[str]]]]:
    """(caption, header cells, rows of cells) of every Markdown table in the report."""
    tables: list[tuple[str, list[str], list[list[str]]]] = []
    caption = ""
    lines = report.splitlines()
    for i, line in enumerate(lines):
        if line.startswith("**Table"):
            caption = line
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("|") and i + 1 < len(lines) and lines[i + 1].startswith("| ---"):
            tables.append((caption, cells, []))
            caption = ""
        elif line.startswith("|") and not line.startswith("| ---") and tables:
            tables[-1][2].append(cells)
    return tables


def _check_report_against_record(report: str, record: dict) -> None:
    """Every table has a caption naming its scenario, and its rows are results.json's."""
    everything = _tables(report)
    tables = [t for t in everything if "course err_trans" in t[1]]
    sweeps = [t for t in everything if t not in tables]
    kinematic = {(r["scenario"], r["method"]): r for r in record["kinematic"]}
    mujoco = {(r["scenario"], r["method"]): r for r in record["mujoco"]}
    assert len(tables) == 3
    # one noise-sweep table per scenario, its cells from results.json's noise_sweeps
    assert len(sweeps) == len(record["noise_sweeps"]) == len(record["scenarios"])
    for (_, header, rows), sweep in zip(sweeps, record["noise_sweeps"], strict=True):
        assert header[1:] == [f"{s:g}× σ" for s in sweep["scales"]]
        assert [row[0] for row in rows] == list(sweep["policies"])
        for row in rows:
            data = sweep["policies"][row[0]]
            pairs = zip(data["mean_stage_cost"], data["colliding_seeds"], strict=True)
            assert row[1:] == [f"{c:.3f} / {h}" for c, h in pairs]
            # at 1× σ the sweep is the evaluation itself (the same seeds and draws)
            rec = kinematic[(sweep["scenario"], row[0])]
            one = sweep["scales"].index(1.0)
            assert data["mean_stage_cost"][one] == pytest.approx(rec["mean_stage_cost"]["mean"])
            assert data["colliding_seeds"][one] == rec["collisions"]["seeds"]
    for caption, header, rows in tables:
        names = [name for name in record["scenarios"] if f"Scenario `{name}`" in caption]
        assert len(names) == 1, caption
        source = mujoco if "MuJoCo" in caption else kinematic
        assert sorted(row[0] for row in rows) == sorted(m for s, m in source if s == names[0])
        for row in rows:
            rec = source[(names[0], row[0])]
            cell = dict(zip(header, row, strict=True))
            trans = rec["course"]["err_trans"]
            assert cell["course err_trans"] == f"{trans['mean']:.1f} ± {trans['std']:.1f}"
            if source is kinematic:
                rot = rec["aligned"]["err_rot"]
                assert cell["aligned err_rot"] == f"{rot['mean']:.1f} ± {rot['std']:.1f}"
                hits = f"{rec['collisions']['seeds']}/{len(rec['seeds'])}"
                assert cell["seeds with a collision"] == hits
            if "mean_stage_cost" in rec:
                assert cell["mean stage cost"].startswith(f"{rec['mean_stage_cost']['mean']:.3f}")


@pytest.mark.slow
def test_quick_pipeline_end_to_end(tmp_path: Path) -> None:
    shutil.copytree(REPO_ROOT / "checkpoints", tmp_path / "checkpoints")
    shipped = _digests(tmp_path / "checkpoints")
    out = json.loads(run_python(QUICK_RUN, cwd=tmp_path, timeout=1200).splitlines()[-1])
    assert not any(out["skipped"])
    # a quick run writes under a directory of its own and leaves checkpoints/ as it was
    assert _digests(tmp_path / "checkpoints") == shipped
    results, ckpt = tmp_path / out["results"], tmp_path / out["checkpoints"]
    assert results.parts[-3] == "runs" and results.parent.name.endswith("-quick")
    record = json.loads((results / "results.json").read_text())
    assert record["quick"] is True and record["training_scenario"] == "seed"
    assert list(record["scenarios"]) == ["seed", "course2025"]
    methods = {(r["method"], r["scenario"]) for r in record["kinematic"]}
    report = (results / "report.md").read_text()
    all_methods = ("baseline", "cec", "gpi", "mlp_distilled", "mlp")
    assert methods == {(m, s) for m in all_methods for s in ("seed", "course2025")}
    assert {(r["method"], r["scenario"]) for r in record["mujoco"]} == {
        (m, "seed") for m in all_methods
    }
    # the cec stage hands its guides to the evaluation (which then solves none itself)
    from torchctrl.pipeline.run import load_cec_runs

    guides = load_cec_runs(results / "data" / "cec_runs.pt")["guides"]
    assert set(guides) == set(record["scenarios"])
    # the bound of both scenarios is in the record and each table gives cost / bound
    assert set(record["bounds"]) == {"seed", "course2025"}
    assert report.count("perfect-information (clairvoyant) lower bound") == 2
    assert report.startswith("# torchctrl results\n\n" + QUICK_BANNER)
    # a quick run is not compared with the report's Table I
    assert not any(any("Table I" in h for h in header) for _, header, _ in _tables(report))
    _check_report_against_record(report, record)
    # the quick policies are not nonsense: no collision, tracking near the CEC's
    kin = {(r["method"], r["scenario"]): r for r in record["kinematic"]}
    for method in ("gpi", "mlp_distilled", "mlp"):
        for scenario in ("seed", "course2025"):
            rec, cec = kin[(method, scenario)], kin[("cec", scenario)]
            assert rec["collisions"]["seeds"] == 0, (method, scenario)
            ratio = rec["course"]["err_trans"]["mean"] / cec["course"]["err_trans"]["mean"]
            assert ratio < 1.15, (method, scenario, ratio)
    from matplotlib.image import imread

    assert len(record["figures"]) == 1 + 10 + 5
    for figure in record["figures"]:
        assert "`seed`" in figure["caption"] or "`course2025`" in figure["caption"]
        image = imread(results / figure["path"])
        assert float(np.std(image[..., :3])) > 0.02, figure
    events = list((tmp_path / out["logdir"]).rglob("events.out.tfevents.*"))
    assert {p.parent.name for p in events} >= {"gpi", "evaluate", "finetune"} and len(events) >= 4
    for name in ("gpi.pt", "mlp.pt", "mlp.pt2", "mlp_distilled.pt", "mlp_distilled.pt2"):
        assert (ckpt / name).stat().st_size > 1000
    meta = load_policy(ckpt / "mlp.pt").meta
    assert set(meta["metrics"]["pipeline"]) >= {"seed", "course2025"}
    assert meta["training"]["finetune"]["validation"][0]["iteration"] == 0
    # a second run finds every stage up to date
    again = json.loads(run_python(QUICK_RUN, cwd=tmp_path, timeout=600).splitlines()[-1])
    assert all(again["skipped"]) and len(again["skipped"]) == 10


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


def test_the_evaluation_builds_the_cec_with_the_cec_stage_guide(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The evaluation's CEC (its latencies) takes the guide the cec stage wrote, unsolved."""
    import torchctrl.cec.controller as controller
    from torchctrl.cec import CECConfig
    from torchctrl.pipeline.run import _policy
    from torchctrl.scenario import Obstacle, preset

    pair = (Obstacle(0.0, 2.0, 0.5), Obstacle(2.0, 2.0, 0.5))  # a passage the back-off closes
    scenario = preset("seed").replace(obstacles=pair, episode_steps=40)
    assert CECConfig().guide_mode(scenario) == "every_step"
    guide = controller.cec_guide(scenario, CECConfig())
    assert guide is not None

    def solve_again(*_args: object) -> None:
        raise AssertionError("the evaluation solved the guide again")

    monkeypatch.setattr(controller, "cec_guide", solve_again)
    name, policy = _policy("cec", {}, scenario, {scenario.name: guide})
    assert name == "cec" and policy._template.guide is guide[1]
    with pytest.raises(AssertionError, match="solved the guide again"):
        _policy("cec", {}, scenario)  # without the stage's guide it would solve it
