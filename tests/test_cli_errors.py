"""User errors on the command line: one line on stderr naming the field or file, exit code 2,
no traceback, before any work starts; Ctrl-C: one line and exit code 130."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO_ROOT, run_cli, run_python
from torchctrl.cli import main

SHIPPED_MLP = REPO_ROOT / "checkpoints" / "mlp.pt"


def assert_user_error(proc: subprocess.CompletedProcess[str], *needles: str) -> str:
    """Exit code 2, exactly one line on stderr starting with 'torchctrl:', no traceback."""
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("torchctrl: "), proc.stderr
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


def _corrupt_copies(tmp_path: Path) -> tuple[Path, Path]:
    truncated = tmp_path / "mlp.pt"
    data = SHIPPED_MLP.read_bytes()
    truncated.write_bytes(data[: len(data) // 2])
    noise = tmp_path / "noise.pt"
    noise.write_bytes(os.urandom(50_000))
    return truncated, noise


def test_truncated_and_random_policy_files(tmp_path: Path) -> None:
    truncated, noise = _corrupt_copies(tmp_path)
    assert_user_error(run_cli("eval", "--policy", str(truncated)), str(truncated), "TorchScript")
    assert_user_error(run_cli("mujoco", str(noise)), str(noise), "not a TorchScript")


def test_policy_whose_meta_json_is_not_an_object(tmp_path: Path) -> None:
    path = tmp_path / "list_meta.pt"
    run_python(
        "import torch\n"
        "from torchctrl.policies import ProportionalPolicy\n"
        "from torchctrl.scenario import preset\n"
        "m = torch.jit.script(ProportionalPolicy(preset('seed')))\n"
        f"torch.jit.save(m, {str(path)!r}, _extra_files={{'meta.json': '[1]'}})\n"
    )
    line = assert_user_error(run_cli("eval", "--policy", str(path), "--seeds", "1"), str(path))
    assert "meta.json must hold a JSON object" in line


def test_output_paths_are_checked_before_the_evaluation(tmp_path: Path) -> None:
    """50 CEC seeds on both scenarios take minutes; the refusal must come in seconds."""
    proc = run_cli("cec", "--seeds", "50", "--out", str(tmp_path), timeout=60)
    assert_user_error(proc, "out:", str(tmp_path), "directory")
    proc = run_cli("cec", "--seeds", "50", "--plot", str(tmp_path / "x.txt"), timeout=60)
    assert_user_error(proc, "plot:", "x.txt", ".png")
    assert list(tmp_path.iterdir()) == []


def test_first_seed_is_refused_alike_by_eval_and_mujoco() -> None:
    eval_line = assert_user_error(run_cli("eval", "--first-seed", "-1"), "first_seed")
    mujoco_line = assert_user_error(
        run_cli("mujoco", str(SHIPPED_MLP), "--first-seed", "-1"), "first_seed"
    )
    assert eval_line == mujoco_line == "torchctrl: first_seed: must be an integer ≥ 0, got -1"


def test_gpi_threads_and_a_missing_file(tmp_path: Path) -> None:
    assert_user_error(run_cli("gpi", "--threads", "0"), "threads: must be an integer ≥ 1, got 0")
    missing = tmp_path / "missing.pt"
    assert_user_error(run_cli("eval", "--policy", str(missing)), str(missing), "no such")


@pytest.mark.parametrize(
    ("argv", "needles"),
    [
        (["gpi", "--thread", "3"], ("--thread", "torchctrl gpi --help")),
        (["gpi", "--threads", "x"], ("--threads",)),
        (["gpi", "--grid.x-points", "1"], ("grid.x_points: must be an integer ≥ 3",)),
        (["demos", "--cec.solver", "foo"], ("--cec.solver", "foo")),
        (["cec", "--seeds", "0"], ("seeds: must be an integer ≥ 1",)),
        (["nonsense"], ("nonsense",)),
        ([], ("pipeline",)),
        (["mujoco"], ("mujoco",)),
        (["eval", "--policy", "nonsense"], ("policy:", "nonsense")),
        (["eval", "--scenario", "nonsense"], ("unknown scenario preset 'nonsense'",)),
    ],
)
def test_parse_and_value_errors_are_one_line(
    argv: list[str], needles: tuple[str, ...], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(argv) == 2
    proc = subprocess.CompletedProcess(argv, 2, *capsys.readouterr())
    assert_user_error(proc, *needles)


def test_file_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    truncated, noise = _corrupt_copies(tmp_path)
    missing = tmp_path / "none.toml"
    empty = tmp_path / "empty.toml"
    empty.write_text("")
    listed = tmp_path / "list.json"
    listed.write_text("[1, 2]")
    cases = [
        (["mujoco", str(truncated)], (str(truncated),)),
        (["eval", "--policy", str(noise)], (str(noise),)),
        (["eval", "--policy", str(tmp_path)], (str(tmp_path), "directory")),
        (["mujoco", str(tmp_path / "gone.pt")], ("gone.pt", "no such")),
        (["gpi", "--config", str(missing)], (str(missing), "does not exist")),
        (["eval", "--scenario", str(missing)], (str(missing),)),
        (["distill", str(tmp_path / "d.pt")], ("demo_files", "d.pt")),
        (["demos", "--config", str(empty)], (str(empty), "empty")),
        (["distill", "--config", str(listed), "--collect"], (str(listed), "table/object")),
        (["scenario", "seed", "--save", str(tmp_path / "s.yaml")], ("save:", "s.yaml")),
    ]
    for argv, needles in cases:
        assert main(argv) == 2, argv
        assert_user_error(subprocess.CompletedProcess(argv, 2, *capsys.readouterr()), *needles)


@pytest.mark.parametrize("bar", [False, True])
def test_ctrl_c_prints_one_line_and_exits_130(bar: bool) -> None:
    """One line and 130, no traceback; with a progress bar, the line ends what the bar drew."""
    flag = "--progress" if bar else "--no-progress"
    code = (
        "import os, signal, sys\n"
        "from torchctrl.cli import main\n"
        # a run started in the background (``cmd &`` without job control) inherits SIGINT
        # ignored, and Python then installs no KeyboardInterrupt handler: restore a terminal's
        "signal.signal(signal.SIGINT, signal.default_int_handler)\n"
        "signal.signal(signal.SIGALRM, lambda *_: os.kill(os.getpid(), signal.SIGINT))\n"
        "signal.setitimer(signal.ITIMER_REAL, 1.5)\n"
        f"sys.exit(main(['eval', '--seeds', '20000', '--scenario', 'seed', '{flag}']))\n"
    )
    env = {**os.environ, "PYTHONWARNINGS": "ignore::DeprecationWarning"}
    proc = subprocess.run(
        [sys.executable, "-c", code],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert proc.returncode == 130, proc.stderr[-2000:]
    if bar:
        assert "eval seed" in proc.stderr and "Traceback" not in proc.stderr
        assert proc.stderr.splitlines()[-1] == "torchctrl: interrupted"
    else:
        assert proc.stderr.splitlines() == ["torchctrl: interrupted"]


def test_dtype_errors_of_an_exported_policy_name_the_dtype(tmp_path: Path) -> None:
    """A freshly exported (scripted, frozen) policy, loaded in another process."""
    path = tmp_path / "p.pt"
    run_python(
        "from torchctrl.export import policy_meta, save_policy\n"
        "from torchctrl.policies import ProportionalPolicy\n"
        "from torchctrl.scenario import preset\n"
        "sc = preset('seed')\n"
        f"save_policy(ProportionalPolicy(sc), {str(path)!r}, policy_meta('baseline', sc, {{}}))\n"
    )
    out = run_python(
        "import torch\n"
        "from torchctrl.export import load_policy\n"
        f"m = load_policy({str(path)!r}).module\n"
        "for s, k in ((torch.zeros(1, 3, dtype=torch.float64), torch.zeros(1, dtype=torch.int64)),"
        " (torch.zeros(1, 3), torch.zeros(1, dtype=torch.int32))):\n"
        "    try:\n"
        "        m(s, k)\n"
        "    except Exception as exc:\n"
        "        print(str(exc).strip().splitlines()[-1])\n"
    )
    lines = out.strip().splitlines()
    assert "state must be float32, got torch.float64" in lines[0]
    assert "k must be int64, got torch.int32" in lines[1]
