"""The command line, as a user runs it (in a subprocess)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import run_cli as _cli
from torchctrl.cli import main


def test_help_lists_every_command() -> None:
    proc = _cli("--help")
    assert proc.returncode == 0
    for command in ("pipeline", "eval", "gpi", "cec", "demos", "distill", "mujoco", "scenario"):
        assert command in proc.stdout


def test_eval_json_and_plot(tmp_path: Path) -> None:
    plot = tmp_path / "traj.png"
    out = tmp_path / "eval.json"
    proc = _cli("eval", "--seeds", "3", "--json", "--out", str(out), "--plot", str(plot))
    assert proc.returncode == 0, proc.stderr
    records = json.loads(proc.stdout)
    assert [r["scenario"] for r in records] == ["seed", "course2025"]
    assert all(r["seeds"] == [0, 1, 2] for r in records)
    saved = json.loads(out.read_text())
    assert saved["records"][0]["course"] == records[0]["course"]
    assert saved["provenance"]["torchctrl_version"]
    from matplotlib.image import imread

    for name in ("seed", "course2025"):
        image = imread(tmp_path / f"traj_{name}.png")
        assert image.shape[0] > 300 and float(np.std(image[..., :3])) > 0.05


def test_table_output_and_config_errors(tmp_path: Path) -> None:
    proc = _cli("eval", "--seeds", "2", "--scenario", "course2025")
    assert proc.returncode == 0, proc.stderr
    assert "baseline" in proc.stdout and "course err_trans" in proc.stdout
    bad = tmp_path / "bad.toml"
    bad.write_text('base = "seed"\nnoise_std = [-1.0, 0.0, 0.0]\n')
    proc = _cli("eval", "--seeds", "2", "--scenario", str(bad))
    assert proc.returncode == 2
    assert "noise_std" in proc.stderr
    proc = _cli("scenario", "seed", "--save", str(tmp_path / "mine.toml"))
    assert proc.returncode == 0 and (tmp_path / "mine.toml").exists()
    proc = _cli("eval", "--scenario", "nonexistent")
    assert proc.returncode == 2 and "unknown scenario preset" in proc.stderr


def test_version_and_help_come_from_the_dataclasses(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--version"]) == 0 and capsys.readouterr().out.startswith("torchctrl ")
    assert main(["gpi", "--help"]) == 0
    text = capsys.readouterr().out
    # nested library configs are reachable, each field's docstring is its help
    for flag in ("--grid.x-points", "--solver.gamma", "--mdp.collision-cost", "--first-seed"):
        assert flag in text, flag
    assert "Number of nodes on the p̃x axis" in text
    assert "--eval-seeds" not in text  # evaluation seeds are --first-seed/--seeds everywhere
    for command in ("eval", "cec", "mujoco", "distill", "pipeline"):
        assert main([command, "--help"]) == 0
        text = capsys.readouterr().out
        assert "--first-seed" in text and "--seeds" in text, command
        assert text.count("--progress, --no-progress") <= 1, command


def test_config_file_then_flags(tmp_path: Path) -> None:
    """--config fills the command's library config; flags override it; typos are refused."""
    config = tmp_path / "cec.toml"
    config.write_text("horizon = 12\nsolver = 'ipopt'\n")
    out = tmp_path / "cec.json"
    proc = _cli(
        "cec", "--config", str(config), "--cec.solver", "fatrop", "--seeds", "1",
        "--scenario", str(_short_scenario(tmp_path)), "--json", "--out", str(out),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    saved = json.loads(out.read_text())["config"]
    assert saved["cec"]["horizon"] == 12 and saved["cec"]["solver"] == "fatrop"
    config.write_text("horizon = 12\nhorizn = 3\n")
    proc = _cli("cec", "--config", str(config))
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "horizn" in proc.stderr and str(config) in proc.stderr
    config.write_text('horizon = "12"\n')
    proc = _cli("cec", "--config", str(config))
    assert proc.returncode == 2 and "horizon: expected an integer" in proc.stderr


def _short_scenario(tmp_path: Path) -> Path:
    path = tmp_path / "short.toml"
    path.write_text('base = "seed"\nname = "short"\nepisode_steps = 5\n')
    return path


def test_cec_bound_and_eval_show_a_progress_bar_unless_told_not_to() -> None:
    """Long commands show a tqdm bar on stderr (a seed or a draw a tick), which keeps stdout a
    clean table or JSON; --no-progress removes it."""
    cec = ("cec", "--scenario", "seed", "--seeds", "2", "--cec.horizon", "6", "--json")
    shown = _cli(*cec)
    assert shown.returncode == 0, shown.stderr
    assert "cec seed" in shown.stderr and "2/2" in shown.stderr
    assert json.loads(shown.stdout)[0]["seeds"] == [0, 1]
    quiet = _cli(*cec, "--no-progress")
    assert quiet.returncode == 0 and "cec seed" not in quiet.stderr
    cost = [json.loads(p.stdout)[0]["mean_stage_cost"]["per_seed"] for p in (shown, quiet)]
    assert cost[0] == cost[1]  # the bar changes nothing else
    bound = ("bound", "--draws", "2", "--steps", "20", "--json")
    shown = _cli(*bound)
    assert shown.returncode == 0, shown.stderr
    assert "bound draws" in shown.stderr and "2/2" in shown.stderr
    assert json.loads(shown.stdout)["clairvoyant"]["mean_stage_cost"]["draws"] == 2
    assert "bound draws" not in _cli(*bound, "--no-progress").stderr
    evaluation = ("eval", "--scenario", "seed", "--seeds", "2", "--json")
    shown = _cli(*evaluation)
    assert shown.returncode == 0 and "eval seed" in shown.stderr, shown.stderr
    assert "eval seed" not in _cli(*evaluation, "--no-progress").stderr
