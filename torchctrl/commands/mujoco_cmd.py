"""``torchctrl mujoco``: an exported policy on the MuJoCo robot, beside the kinematic result."""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import tyro

from torchctrl.commands._options import ProgressOption, SeedRange
from torchctrl.io import check_output_path, plain_config
from torchctrl.scenario import ConfigError


@dataclass(frozen=True, kw_only=True)
class MujocoCommandConfig(SeedRange, ProgressOption):
    """Load a TorchScript policy through the exported-policy contract, drive a MuJoCo
    differential-drive robot (two velocity-servoed wheels, a caster, the robot-radius chassis
    disc; obstacles as cylinders) with it over N noise seeds, and print the metrics of the
    kinematic evaluator, MuJoCo's chassis-obstacle contacts beside the geometric collision
    check, and the gap to the kinematic simulator on the same seeds. The scenario's motion
    noise perturbs the base pose once per control period (the same draws as the kinematic
    simulator's, per seed)."""

    policy: Annotated[Path, tyro.conf.Positional]
    """The exported TorchScript policy file (``docs/policy.md``)."""
    scenario: str | None = None
    """A preset name or a TOML/JSON scenario file (None: the scenario in the policy file)."""
    json: bool = False
    """Print the JSON object instead of the table."""
    out: Path | None = None
    """Also write the JSON object (with config and provenance) to this file."""
    plot: Path | None = None
    """Trajectory PNG (MuJoCo paths of the first seeds and the kinematic path of the first)."""
    video: Path | None = None
    """Offscreen rendering of the first seed's episode, ``.gif`` (Pillow) or ``.mp4``
    (imageio-ffmpeg); sets MUJOCO_GL=egl unless MUJOCO_GL is set."""
    video_steps: int | None = None
    """Film only this many control steps (None: the whole episode)."""
    mjcf: Path | None = None
    """Also write the generated MJCF model (robot and obstacles) to this file."""
    kinematic: bool = True
    """Also run the kinematic evaluator on the same seeds and report the gap."""
    timestep: float = 0.002
    """MuJoCo integration step in seconds (Δ must be a whole multiple)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        for name, suffixes in (
            ("out", None),
            ("plot", (".png",)),
            ("video", (".gif", ".mp4")),
            ("mjcf", (".xml",)),
        ):
            value = getattr(self, name)
            if value is not None:
                check_output_path(value, name, suffixes)
        if self.video_steps is not None and self.video_steps < 1:
            raise ConfigError(f"video_steps: must be ≥ 1, got {self.video_steps!r}")
        if not (math.isfinite(self.timestep) and self.timestep > 0):
            raise ConfigError(f"timestep: must be > 0, got {self.timestep!r}")

    def run(self) -> int:
        if self.video is not None:
            # MuJoCo picks its OpenGL back-end when it is first imported: headless needs EGL.
            os.environ.setdefault("MUJOCO_GL", "egl")
        from torchctrl.evaluate import evaluate_mujoco
        from torchctrl.evaluate import format_mujoco_report as format_report
        from torchctrl.io import atomic_write_json, atomic_write_text, provenance
        from torchctrl.mujoco_sim.mjcf import RobotConfig, build_mjcf

        robot = RobotConfig(timestep=self.timestep)
        evaluation = evaluate_mujoco(
            self.policy,
            self.seed_list,
            scenario=self.scenario,
            robot=robot,
            kinematic=self.kinematic,
            progress=self.progress,
        )
        result = evaluation.to_json()
        messages: list[str] = []
        if self.mjcf is not None:
            atomic_write_text(self.mjcf, build_mjcf(evaluation.scenario, robot))
            result["mjcf"] = str(self.mjcf)
            messages.append(f"wrote {self.mjcf}")
        if self.plot is not None:
            self._plot(evaluation)
            result["plot"] = str(self.plot)
            messages.append(f"wrote {self.plot}")
        if self.video is not None:
            result["video"] = self._video(evaluation, robot)
            messages.append(
                f"wrote {self.video} ({result['video']['frames']} frames, "
                f"MUJOCO_GL={result['video']['gl_backend']})"
            )
        if self.json:
            print(json.dumps(result, indent=2))
        else:
            print(format_report(evaluation))
            for line in messages:
                print(line)
        if self.out is not None:
            payload = {**result, "config": plain_config(self), "provenance": provenance()}
            atomic_write_json(self.out, payload)
        return 0

    def _plot(self, evaluation: Any) -> None:
        """MuJoCo paths of the first three seeds and the kinematic path of the first."""
        import torch

        from torchctrl.plotting import plot_trajectories

        mj_states = evaluation.mujoco_rollout.rollout.states
        shown = min(3, mj_states.shape[0])
        parts = [mj_states[:shown]]
        labels = [f"MuJoCo seed {s}" for s in self.seed_list[:shown]]
        if evaluation.kinematic_rollout is not None:
            parts.append(evaluation.kinematic_rollout.states[:1])
            labels.append(f"kinematic seed {self.seed_list[0]}")
        plot_trajectories(
            evaluation.scenario,
            torch.cat(parts),
            self.plot,
            title=f"{evaluation.mujoco['policy']} on {evaluation.scenario.name}: MuJoCo",
            max_paths=len(labels),
            labels=labels,
        )

    def _video(self, evaluation: Any, robot: Any) -> dict[str, Any]:
        """Render the first seed's episode to :attr:`video`; what the JSON records of it."""
        from torchctrl.export import load_policy
        from torchctrl.mujoco_sim.render import VideoConfig, gl_backend, render_episode, write_video

        assert self.video is not None
        video = VideoConfig(max_steps=self.video_steps)
        frames = render_episode(
            evaluation.scenario,
            load_policy(self.policy).module,
            self.seed_list[0],
            robot=robot,
            video=video,
            name=evaluation.mujoco["policy"],
        )
        write_video(frames, self.video, fps=video.fps)
        return {
            "path": str(self.video),
            "frames": len(frames),
            "seed": self.seed_list[0],
            "gl_backend": gl_backend(),
        }
