from __future__ import annotations

from pathlib import Path

import pytest

from torchctrl.pipeline.stages import Stage, run_stages


def _stages(tmp_path: Path, calls: list[str], a_value: int = 1) -> list[Stage]:
    def make(name: str, text: str):  # noqa: ANN202
        def run() -> dict[str, str]:
            calls.append(name)
            (tmp_path / f"{name}.txt").write_text(text)
            return {"wrote": name}

        return run

    return [
        Stage("a", "first", {"value": a_value}, [tmp_path / "a.txt"], make("a", str(a_value))),
        Stage("b", "second", {}, [tmp_path / "b.txt"], make("b", "b"), depends_on=("a",)),
        Stage("c", "independent", {}, [tmp_path / "c.txt"], make("c", "c")),
    ]


def test_skips_up_to_date_and_reruns_what_changed(tmp_path: Path) -> None:
    calls: list[str] = []
    stamps = tmp_path / "stamps"
    quiet = lambda _msg: None  # noqa: E731
    run_stages(_stages(tmp_path, calls), stamps, announce=quiet)
    assert calls == ["a", "b", "c"]
    results = run_stages(_stages(tmp_path, calls), stamps, announce=quiet)
    assert calls == ["a", "b", "c"] and all(r.skipped for r in results)
    assert results[0].summary == {"wrote": "a"}
    # a new configuration of a re-runs a and its dependent b, not c
    run_stages(_stages(tmp_path, calls, a_value=2), stamps, announce=quiet)
    assert calls[3:] == ["a", "b"]
    # a missing output re-runs that stage
    (tmp_path / "c.txt").unlink()
    run_stages(_stages(tmp_path, calls, a_value=2), stamps, announce=quiet)
    assert calls[5:] == ["c"]
    # --force a re-runs a and b
    run_stages(_stages(tmp_path, calls, a_value=2), stamps, force=["a"], announce=quiet)
    assert calls[6:] == ["a", "b"]
    with pytest.raises(ValueError, match="unknown stage"):
        run_stages(_stages(tmp_path, calls), stamps, force=["z"], announce=quiet)


def test_a_failed_stage_leaves_no_stamp(tmp_path: Path) -> None:
    def boom() -> dict[str, str]:
        raise RuntimeError("boom")

    stage = Stage("x", "fails", {}, [tmp_path / "x.txt"], boom)
    with pytest.raises(RuntimeError, match="boom"):
        run_stages([stage], tmp_path / "stamps", announce=lambda _m: None)
    assert not (tmp_path / "stamps" / "x.json").exists()
    lazy = Stage("y", "writes nothing", {}, [tmp_path / "y.txt"], lambda: {})
    with pytest.raises(RuntimeError, match="did not write"):
        run_stages([lazy], tmp_path / "stamps", announce=lambda _m: None)
