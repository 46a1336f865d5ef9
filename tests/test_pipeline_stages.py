"""The pipeline's make (stamps, output hashes, staleness), its configuration and where its
outputs go; all fast, no training."""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import time
from pathlib import Path

import pytest

from torchctrl.evaluate import other_plant_twin
from torchctrl.pipeline.config import PipelineConfig, output_dirs, run_directory
from torchctrl.pipeline.report import QUICK_BANNER, markdown_report
from torchctrl.pipeline.run import build_plan, build_stages, scenario_pair
from torchctrl.pipeline.stages import BACKGROUND_NICENESS, Stage, file_sha256, run_stages
from torchctrl.scenario import ConfigError, Obstacle, load_scenario, preset

QUIET = lambda _msg: None  # noqa: E731


def _stages(tmp_path: Path, calls: list[str], a_value: int = 1) -> list[Stage]:
    """a → b → d (d also amends a's output), and c on its own."""

    def make(name: str, text: str, amend: Path | None = None):  # noqa: ANN202
        def run() -> dict[str, str]:
            calls.append(name)
            (tmp_path / f"{name}.txt").write_text(text)
            if amend is not None:
                amend.write_text(amend.read_text() + f" (amended by {name})")
            return {"wrote": name}

        return run

    a = tmp_path / "a.txt"
    return [
        Stage("a", "first", {"value": a_value}, [a], make("a", str(a_value))),
        Stage("b", "second", {}, [tmp_path / "b.txt"], make("b", "b"), depends_on=("a",)),
        Stage("c", "independent", {}, [tmp_path / "c.txt"], make("c", "c")),
        Stage("d", "amends a", {}, [tmp_path / "d.txt"], make("d", "d", a), ("b",), amends=[a]),
    ]


def test_skips_up_to_date_and_reruns_what_changed(tmp_path: Path) -> None:
    calls: list[str] = []
    stamps = tmp_path / "stamps"
    run_stages(_stages(tmp_path, calls), stamps, announce=QUIET)
    assert calls == ["a", "b", "c", "d"]
    # d rewrote a's output: a's stamp records the new hash, so nothing is stale
    results = run_stages(_stages(tmp_path, calls), stamps, announce=QUIET)
    assert calls == ["a", "b", "c", "d"] and all(r.skipped for r in results)
    assert results[0].summary == {"wrote": "a"}
    # a new configuration of a re-runs a and everything downstream of it, not c
    run_stages(_stages(tmp_path, calls, a_value=2), stamps, announce=QUIET)
    assert calls[4:] == ["a", "b", "d"]
    # a missing output re-runs that stage
    (tmp_path / "c.txt").unlink()
    run_stages(_stages(tmp_path, calls, a_value=2), stamps, announce=QUIET)
    assert calls[7:] == ["c"]
    # force a re-runs a and its downstream stages
    run_stages(_stages(tmp_path, calls, a_value=2), stamps, force=["a"], announce=QUIET)
    assert calls[8:] == ["a", "b", "d"]
    with pytest.raises(ValueError, match="unknown stage"):
        run_stages(_stages(tmp_path, calls), stamps, force=["z"], announce=QUIET)


def test_a_replaced_output_makes_its_stage_and_the_downstream_ones_stale(tmp_path: Path) -> None:
    calls: list[str] = []
    stamps = tmp_path / "stamps"
    run_stages(_stages(tmp_path, calls), stamps, announce=QUIET)
    stamp = json.loads((stamps / "b.json").read_text())
    assert stamp["outputs"] == {str(tmp_path / "b.txt"): file_sha256(tmp_path / "b.txt")}
    # same size, same name, other bytes: only the hash can tell
    (tmp_path / "b.txt").write_text("B")
    results = run_stages(_stages(tmp_path, calls), stamps, announce=QUIET)
    assert calls[4:] == ["b", "d"]
    assert "changed since the stage wrote it" in results[1].reason
    assert results[3].reason.startswith("upstream") and results[2].skipped
    # an untouched run skips everything
    assert all(r.skipped for r in run_stages(_stages(tmp_path, calls), stamps, announce=QUIET))
    assert calls[6:] == []


def test_a_failed_stage_leaves_no_stamp(tmp_path: Path) -> None:
    def boom() -> dict[str, str]:
        raise RuntimeError("boom")

    stage = Stage("x", "fails", {}, [tmp_path / "x.txt"], boom)
    with pytest.raises(RuntimeError, match="boom"):
        run_stages([stage], tmp_path / "stamps", announce=QUIET)
    assert not (tmp_path / "stamps" / "x.json").exists()
    lazy = Stage("y", "writes nothing", {}, [tmp_path / "y.txt"], lambda: {})
    with pytest.raises(RuntimeError, match="did not write"):
        run_stages([lazy], tmp_path / "stamps", announce=QUIET)


def _background_work(path: Path, wait_for: Path | None, seconds: float) -> dict[str, int]:
    """A background stage's work (module level: it is pickled into its process): write the pid
    and niceness, wait until ``wait_for`` exists (or ``seconds`` pass), then write ``path``."""
    path.with_suffix(".pid").write_text(f"{os.getpid()} {os.nice(0)}")
    deadline = time.monotonic() + seconds
    while wait_for is not None and not wait_for.exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    if wait_for is None:
        time.sleep(seconds)
    path.write_text("background")
    return {"pid": os.getpid()}


def _failing_work() -> dict[str, int]:
    raise ValueError("no solver today")


def test_a_background_stage_runs_beside_the_later_ones(tmp_path: Path) -> None:
    calls: list[str] = []
    bg, fg = tmp_path / "bg.txt", tmp_path / "fg.txt"

    def foreground() -> dict[str, str]:
        calls.append("fg")
        fg.write_text("foreground")
        return {}

    def after() -> dict[str, str]:
        calls.append("after")
        assert bg.read_text() == "background"  # it waited for its upstream
        (tmp_path / "after.txt").write_text("after")
        return {}

    # bg finishes only once fg has written its file: so fg ran while bg was running
    work = functools.partial(_background_work, bg, fg, 60.0)
    stages = [
        Stage("bg", "in the background", {}, [bg], work, background=True),
        Stage("fg", "foreground", {}, [fg], foreground),
        Stage("after", "needs bg", {}, [tmp_path / "after.txt"], after, depends_on=("bg",)),
    ]
    stamps = tmp_path / "stamps"
    messages: list[str] = []
    results = run_stages(stages, stamps, announce=messages.append)
    assert calls == ["fg", "after"] and [r.name for r in results] == ["bg", "fg", "after"]
    pid, niceness = map(int, bg.with_suffix(".pid").read_text().split())
    assert pid != os.getpid() and results[0].summary == {"pid": pid}
    assert niceness == min(19, os.nice(0) + BACKGROUND_NICENESS)
    assert any("waiting for bg" in m for m in messages)
    assert json.loads((stamps / "bg.json").read_text())["outputs"][str(bg)] == file_sha256(bg)
    assert all(r.skipped for r in run_stages(stages, stamps, announce=QUIET))
    # an edited output of the background stage re-runs it and what depends on it
    bg.write_text("edited")
    results = run_stages(stages, stamps, announce=QUIET)
    assert [r.name for r in results if not r.skipped] == ["bg", "after"]


def test_a_background_failure_is_raised_and_a_foreground_one_stops_it(tmp_path: Path) -> None:
    failing = Stage("bg", "fails", {}, [tmp_path / "x.txt"], _failing_work, background=True)
    with pytest.raises(RuntimeError, match="bg .in the background. failed: ValueError: no solver"):
        run_stages([failing], tmp_path / "stamps", announce=QUIET)
    assert not (tmp_path / "stamps" / "bg.json").exists()

    def boom() -> dict[str, str]:
        deadline = time.monotonic() + 60
        while not pid_file.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        raise RuntimeError("boom")

    slow, pid_file = tmp_path / "slow.txt", tmp_path / "slow.pid"
    work = functools.partial(_background_work, slow, None, 60.0)
    stages = [
        Stage("slow", "runs a minute", {}, [slow], work, background=True),
        Stage("x", "fails", {}, [tmp_path / "y.txt"], boom),
    ]
    with pytest.raises(RuntimeError, match="boom"):
        run_stages(stages, tmp_path / "stamps", announce=QUIET)
    pid = int(pid_file.read_text().split()[0])
    with pytest.raises(ProcessLookupError):  # stopped, not left running
        os.kill(pid, 0)
    assert not slow.exists() and not (tmp_path / "stamps" / "slow.json").exists()


def _stages_in_this_process(root: Path) -> tuple[list[str], int, int]:
    """run_stages with a background stage, in a pool's (daemonic) process: (messages, the
    process's pid, the pid the background stage's work ran in)."""
    bg = root / "bg.txt"
    work = functools.partial(_background_work, bg, None, 0.0)
    stage = Stage("bg", "sleeps", {}, [bg], work, background=True)
    messages: list[str] = []
    results = run_stages([stage], root / "stamps", announce=messages.append)
    return messages, os.getpid(), results[0].summary["pid"]


def test_inside_a_pools_process_background_stages_run_in_turn(tmp_path: Path) -> None:
    import multiprocessing as mp

    with mp.get_context("spawn").Pool(1) as pool:  # its process is daemonic
        messages, pid, ran_in = pool.apply(_stages_in_this_process, (tmp_path,))
    assert ran_in == pid != os.getpid()  # in the pool's process itself, not a child of it
    assert not any("background" in m for m in messages) and (tmp_path / "bg.txt").exists()


def test_the_twin_of_seed_is_course2025() -> None:
    seed, course = preset("seed"), preset("course2025")
    assert dataclasses.replace(seed, plant="euler", name="course2025") == course
    assert other_plant_twin(seed) is course and other_plant_twin(course) is preset("seed")
    custom = seed.replace(name="three", obstacles=(Obstacle(0.0, 1.0, 0.3),) * 3)
    twin = other_plant_twin(custom)
    assert (twin.name, twin.plant, twin.obstacles) == ("three-euler", "euler", custom.obstacles)
    assert other_plant_twin(twin.replace(name="x")).name == "x-exact"


def test_output_directories(tmp_path: Path) -> None:
    full = output_dirs(PipelineConfig())
    assert (full.checkpoints, full.results, full.logdir) == (
        Path("checkpoints"),
        Path("results"),
        Path("runs/pipeline"),
    )
    quick = output_dirs(PipelineConfig(quick=True))
    assert quick.checkpoints.parent == run_directory(preset("seed"), True)
    assert quick.checkpoints.parent.name.startswith("seed-") and quick.logdir.name == "tb"
    assert "checkpoints" not in quick.results.parts[:1]
    other = output_dirs(PipelineConfig(scenario="course2025"))
    assert other.checkpoints == run_directory(preset("course2025"), False) / "checkpoints"
    # a file with the seed scenario's content is the default scenario
    path = tmp_path / "same.json"
    preset("seed").to_file(path)
    assert output_dirs(PipelineConfig(scenario=str(path))).checkpoints == Path("checkpoints")
    # the same name with other content gets another directory
    moved = tmp_path / "moved.toml"
    preset("seed").replace(initial_state=(1.3, 0.1, 1.5)).to_file(moved)
    assert output_dirs(PipelineConfig(scenario=str(moved))).checkpoints != quick.checkpoints
    assert run_directory(load_scenario(moved), False) != run_directory(preset("seed"), False)
    given = output_dirs(PipelineConfig(quick=True, checkpoints="c", results="r"))
    assert (given.checkpoints, given.results, given.logdir) == (Path("c"), Path("r"), quick.logdir)


def test_config_round_trips_and_refuses_bad_values() -> None:
    config = PipelineConfig(quick=True, seeds=7, force=("gpi",))
    config = dataclasses.replace(
        config, gpi=config.gpi.replace(lookahead_grid=(5, 7)), distill=config.distill
    )
    data = json.loads(json.dumps(config.to_dict()))  # through plain JSON: lists, no tuples
    assert PipelineConfig.from_dict(data) == config
    assert PipelineConfig().gpi.grid.xy_range == "auto"
    assert PipelineConfig().gpi.solver.gamma == 0.9
    assert PipelineConfig.from_dict({"gpi": {"solver": {"gamma": 0.8}}}).gpi.solver.gamma == 0.8
    with pytest.raises(ConfigError, match=r"^gpi\.solver: unknown key"):
        PipelineConfig.from_dict({"gpi": {"solver": {"gama": 0.8}}})
    with pytest.raises(ConfigError, match="^mujoco_seeds"):
        PipelineConfig(seeds=3, mujoco_seeds=4)
    with pytest.raises(ConfigError, match="^seeds"):
        PipelineConfig(seeds=0)
    with pytest.raises(ConfigError, match="scenario"):
        PipelineConfig(scenario="nope")


def test_every_stage_trains_and_evaluates_on_the_given_scenario(tmp_path: Path) -> None:
    scenario = preset("seed").replace(
        name="mine", obstacles=(Obstacle(0.0, 1.5, 0.3), Obstacle(-1.0, 0.0, 0.2))
    )
    path = tmp_path / "mine.toml"
    scenario.to_file(path)
    config = PipelineConfig(scenario=str(path), results=str(tmp_path / "r"))
    plan = build_plan(config)
    pair = scenario_pair(str(path), plan.dirs.data)
    assert (
        [sc.name for sc in plan.pair.scenarios]
        == ["mine", "mine-euler"]
        == [sc.name for sc in pair.scenarios]
    )
    assert plan.gpi.scenario == str(path)
    assert plan.gpi.eval_scenarios == f"{path},{pair.twin_spec}"
    assert plan.distill.scenarios == (str(path), pair.twin_spec)
    assert [d.scenario for _, d, _ in plan.demos] == [str(path), pair.twin_spec]
    assert [sc.name for sc in plan.kinematic.scenarios] == ["mine", "mine-euler"]
    assert [sc.name for sc in plan.mujoco.scenarios] == ["mine"]
    assert plan.report.table_i_scenario is None
    stages = build_stages(plan)
    names = ["cec", "gpi", "demos", "distill", "imitate", "finetune", "bound", "evaluate"]
    assert [s.name for s in stages] == [*names, "mujoco", "report"]
    assert [s.name for s in stages if s.background] == ["cec"]
    by_name = {s.name: s for s in stages}
    # GPI's student: taught by this run's gpi.pt, with the distillation's network and training
    assert by_name["imitate"].depends_on == ("gpi",)
    assert set(by_name["finetune"].depends_on) == {"distill", "imitate"}
    assert plan.imitation.teacher == plan.gpi.out and plan.imitation.scenario == str(path)
    assert plan.imitation.training == plan.distill
    alone = build_stages(build_plan(dataclasses.replace(config, gpi_student=False)))
    assert "imitate" not in [s.name for s in alone]
    assert {s.name: s for s in alone}["finetune"].depends_on == ("distill",)
    assert "cec" in by_name["evaluate"].depends_on and "cec" in by_name["mujoco"].depends_on
    assert [sc.name for sc in plan.cec.scenarios] == ["mine", "mine-euler"]
    assert plan.cec.seeds == plan.kinematic.seeds
    assert plan.cec.mujoco_seeds == plan.mujoco.seeds == plan.kinematic.seeds[:10]
    assert plan.cec.mujoco_scenarios == ("mine",)  # the MuJoCo stage's scenarios, no more
    with pytest.raises(ValueError, match="^mujoco_scenarios: not among"):
        dataclasses.replace(plan.cec, mujoco_scenarios=("elsewhere",))
    assert plan.finetune.scenario == str(path) and plan.bound == PipelineConfig().bound
    # each stage's key holds the scenarios in full, so an edited file makes it stale
    for stage in stages[:6]:
        assert stage.config["scenarios"]["mine"]["obstacles"][1]["radius"] == 0.2
    assert by_name["evaluate"].config["scenarios"]["mine-euler"]["plant"] == "euler"
    assert by_name["cec"].config["cec"]["guide_stride"] == 2  # a new CEC default re-runs it
    # on Ray the cluster runs the CEC's seeds, from the one driver
    on_ray = dataclasses.replace(plan.config.distill, backend="ray")
    ray_plan = build_plan(dataclasses.replace(plan.config, distill=on_ray))
    assert not any(s.background for s in build_stages(ray_plan))


def _record(method: str, scenario: str, cost: float) -> dict:
    stats = {"mean": 80.0, "std": 1.0, "min": 78.0, "max": 82.0}
    return {
        "method": method,
        "policy": method,
        "scenario": scenario,
        "seeds": [0, 1, 2],
        "course": {"err_trans": stats, "err_rot": stats},
        "aligned": {"err_trans": stats, "err_rot": stats},
        "collisions": {"seeds": 0},
        "min_clearance_m": {"min": 0.05},
        "mean_stage_cost": {"mean": cost, "std": 0.01},
    }


def test_report_names_the_scenario_and_gives_the_cost_and_its_ratio_to_the_bound() -> None:
    records = [_record("cec", "mine", 1.2), _record("gpi", "mine", 1.5), _record("gpi", "b", 2)]
    bounds = {
        "mine": {
            "noise_free": {"mean_stage_cost": 0.75},
            "clairvoyant": {"mean_stage_cost": {"mean": 0.8, "std": 0.01, "draws": 10}},
            "solver": {"failed_problems": 0},
        }
    }
    text = markdown_report(records, [], {}, [], quick=True, bounds=bounds)
    assert text.splitlines()[2] == QUICK_BANNER
    captions = [line for line in text.splitlines() if line.startswith("**Table")]
    assert len(captions) == 2 and "`mine`" in captions[0] and "`b`" in captions[1]
    assert "| cec | – | 1.200 ± 0.010 | 1.50× | 1.00× |" in text  # ÷ bound, ÷ the CEC's
    assert (
        "| gpi | – | 1.875 | " not in text and "| gpi | – | 1.500 ± 0.010 | 1.88× | 1.25× |" in text
    )
    assert "| gpi | – | 2.000 ± 0.010 | 80.0 ± 1.0 |" in text  # no bound and no CEC for b
    assert text.count("cost ÷ CEC's") == 1
    assert "optimum has a mean stage cost of 0.750" in text and "0.800 ± 0.010 over 10" in text
    assert "Quick" not in markdown_report(records, [], {}, [])
    assert "Warning" not in text
    warned = markdown_report(records, [], {}, [], warnings=["no network passed"]).splitlines()
    assert "**Warning:** no network passed." in warned[: warned.index(captions[0])]
    noted = markdown_report(records, [], {}, [], notes=["`mlp.pt` was fine-tuned from x"])
    lines = noted.splitlines()
    assert "`mlp.pt` was fine-tuned from x." in lines[: lines.index(captions[0])]


def test_report_gives_the_ratio_to_the_safety_reference_where_the_bound_has_one() -> None:
    records = [_record("cec", "mine", 1.2), _record("gpi", "mine", 1.5)]
    safety = {"collision_risk": 1e-5, "margin_m": 0.171, "mean_stage_cost": 1.0}
    bound = {
        "noise_free": {"mean_stage_cost": 0.75},
        "clairvoyant": {"mean_stage_cost": {"mean": 0.8, "std": 0.01, "draws": 10}},
        "solver": {"failed_problems": 0},
        "safety_reference": safety,
    }
    text = markdown_report(records, [], {}, [], bounds={"mine": bound})
    assert "| cost ÷ bound | cost ÷ safety ref. | cost ÷ CEC's |" in text
    assert "| gpi | – | 1.500 ± 0.010 | 1.88× | 1.50× | 1.25× |" in text
    assert "δ = 0.171 m" in text and "costs 1.000 (1.25× the bound" in text
    failed = {**bound, "safety_reference": {**safety, "mean_stage_cost": None}}
    text = markdown_report(records, [], {}, [], bounds={"mine": failed})
    assert "cost ÷ safety ref." not in text and "did not converge from any start" in text


def test_the_mujoco_stage_refuses_a_cec_run_of_another_scenario_or_seeds() -> None:
    from types import SimpleNamespace

    from torchctrl.pipeline.run import _cec_mujoco_run

    run = SimpleNamespace(rollout=SimpleNamespace(seeds=(0, 1, 2)))
    runs = {"mujoco": {"mine": run}}
    assert _cec_mujoco_run(runs, "mine", [0, 1, 2], Path("c.pt")) is run
    with pytest.raises(ValueError, match="no MuJoCo CEC run of scenario other on seeds"):
        _cec_mujoco_run(runs, "other", [0, 1, 2], Path("c.pt"))
    with pytest.raises(ValueError, match="no MuJoCo CEC run of scenario mine on seeds"):
        _cec_mujoco_run(runs, "mine", [0, 1], Path("c.pt"))
