"""``torchctrl distill`` end to end (tiny settings) and its argument errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from torchctrl.cli import main


def test_distill_needs_demonstrations_or_collect(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cases = [
        (["distill", "--out", str(tmp_path / "m.pt")], "--collect"),
        (["distill", str(tmp_path / "d.pt"), "--collect"], "not both"),
        (["distill", str(tmp_path / "missing.pt")], "no such demonstration file"),
        (["distill", "--collect", "--epochs", "0"], "epochs: must be an integer ≥ 1"),
    ]
    for argv, needle in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert needle in err and err.count("\n") == 1, err


@pytest.mark.slow
def test_distill_command_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from torchctrl.cec.demos import DemoConfig, generate_demos
    from torchctrl.distill.network import load_pt2
    from torchctrl.export import load_policy

    demos = tmp_path / "demos.pt"
    generate_demos(DemoConfig(episodes=3, steps=60, workers=1), out=demos, progress=False)
    out = tmp_path / "ck" / "mlp.pt"
    argv = [
        "distill",
        str(demos),
        "--dagger-rounds",
        "1",
        "--dagger-seeds",
        "1",
        "--eval-seeds",
        "1",
        "--epochs",
        "5",
        "--network.hidden",
        "16",
        "16",
        "--seeds",
        "2",
        "--logdir",
        str(tmp_path / "runs"),
        "--out",
        str(out),
        "--no-progress",
    ]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "MLP vs CEC, course metric" in printed and "course2025" in printed
    loaded = load_policy(out)
    assert loaded.kind == "mlp"
    assert set(loaded.meta["metrics"]) == {"seed", "course2025"}
    assert loaded.meta["metrics"]["seed"]["n_seeds"] == 2
    module, meta = load_pt2(out.with_suffix(".pt2"))
    assert meta["metrics"] == loaded.meta["metrics"]
    (run_dir,) = list((tmp_path / "runs").iterdir())
    events = EventAccumulator(str(run_dir))
    events.Reload()
    scalars = set(events.Tags()["scalars"])
    for tag in (
        "distill/train_loss",
        "distill/val_loss",
        "eval/err_trans",
        "eval/err_rot",
        "eval/collision_rate",
    ):
        assert tag in scalars, tag
    assert len(events.Scalars("eval/err_trans")) == 2  # after BC and after the DAgger round
    assert "eval/trajectories" in events.Tags()["images"]
