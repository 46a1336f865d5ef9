"""``torchctrl mujoco``: an exported policy on the MuJoCo robot, beside the kinematic result."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

from torchctrl.scenario import ConfigError, require_int


@dataclass(frozen=True)
class MujocoCommandConfig:
    """What ``torchctrl mujoco`` runs."""

    policy: Path
    """The exported TorchScript policy file (``docs/policy.md``)."""
    scenario: str = "policy"
    """``policy`` (the scenario in the file's meta.json), a preset name or a scenario file."""
    seeds: int = 20
    """Number of noise seeds."""
    first_seed: int = 0
    """Seeds are first_seed … first_seed + seeds − 1 (the same as ``torchctrl eval``)."""
    as_json: bool = False
    """Print the JSON object instead of the table."""
    out: Path | None = None
    """Also write the JSON object (with config and provenance) to this file."""
    plot: Path | None = None
    """Trajectory PNG (MuJoCo paths of the first seeds and the kinematic path of the first)."""
    video: Path | None = None
    """Offscreen rendering of the first seed's episode, ``.gif`` (Pillow) or ``.mp4``."""
    video_steps: int | None = None
    """Film only this many control steps (None: the whole episode)."""
    mjcf: Path | None = None
    """Also write the generated MJCF model (robot and obstacles) to this file."""
    kinematic: bool = True
    """Also run the kinematic evaluator on the same seeds and report the gap."""
    timestep: float = 0.002
    """MuJoCo integration step in seconds (Δ must be a whole multiple)."""
    progress: bool = True
    """Show a tqdm bar (on stderr)."""

    def __post_init__(self) -> None:
        require_int(self.seeds, "seeds", 1)
        require_int(self.first_seed, "first_seed", 0)
        if self.video is not None and self.video.suffix.lower() not in (".gif", ".mp4"):
            raise ConfigError(f"video: {self.video.name!r} must end in .gif or .mp4")
        if self.plot is not None and self.plot.suffix.lower() != ".png":
            raise ConfigError(f"plot: {self.plot.name!r} must end in .png")
        if self.video_steps is not None and self.video_steps < 1:
            raise ConfigError(f"video_steps: must be ≥ 1, got {self.video_steps!r}")
        if not (math.isfinite(self.timestep) and self.timestep > 0):
            raise ConfigError(f"timestep: must be > 0, got {self.timestep!r}")

    @property
    def seed_list(self) -> list[int]:
        return list(range(self.first_seed, self.first_seed + self.seeds))


def register(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    parser = subparsers.add_parser(
        "mujoco",
        help="evaluate an exported policy file on the MuJoCo differential-drive robot",
        description=(
            "Load a TorchScript policy through the exported-policy contract, drive a MuJoCo "
            "differential-drive robot (two velocity-servoed wheels, a caster, the robot-radius "
            "chassis disc; obstacles as cylinders) with it over N noise seeds, and print the "
            "metrics of the kinematic evaluator, MuJoCo's chassis-obstacle contacts beside the "
            "geometric collision check, and the gap to the kinematic simulator on the same seeds. "
            "The scenario's motion noise perturbs the base pose once per control period "
            "(the same draws as the kinematic simulator's, per seed)."
        ),
    )
    parser.add_argument("policy", type=Path, help="exported policy file (.pt)")
    parser.add_argument(
        "--scenario",
        default="policy",
        help="'policy' (the file's own scenario, default), a preset name or a scenario file",
    )
    parser.add_argument("--seeds", type=int, default=20, help="number of noise seeds (20)")
    parser.add_argument("--first-seed", type=int, default=0, help="seeds are first..first+N-1")
    parser.add_argument("--json", action="store_true", help="print JSON instead of the table")
    parser.add_argument("--out", type=Path, help="also write the JSON (with provenance) here")
    parser.add_argument(
        "--plot",
        type=Path,
        help="trajectory PNG (default runs/mujoco/<policy>_<scenario>.png; 'none' to skip)",
    )
    parser.add_argument(
        "--video",
        type=Path,
        help="render the first seed's episode offscreen to a .gif (Pillow) or .mp4 "
        "(needs imageio-ffmpeg); sets MUJOCO_GL=egl unless MUJOCO_GL is set",
    )
    parser.add_argument("--video-steps", type=int, help="film only the first N control steps")
    parser.add_argument("--mjcf", type=Path, help="also write the generated MJCF model here")
    parser.add_argument(
        "--no-kinematic", action="store_true", help="skip the kinematic comparison run"
    )
    parser.add_argument(
        "--timestep", type=float, default=0.002, help="MuJoCo time step in seconds (0.002)"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)


def config_from_args(args: argparse.Namespace) -> MujocoCommandConfig:
    plot = args.plot
    if plot is not None and str(plot).lower() == "none":
        plot = None
    elif plot is None:
        scenario_label = Path(args.scenario).stem
        plot = Path("runs") / "mujoco" / f"{Path(args.policy).stem}_{scenario_label}.png"
    return MujocoCommandConfig(
        policy=Path(args.policy),
        scenario=args.scenario,
        seeds=args.seeds,
        first_seed=args.first_seed,
        as_json=args.json,
        out=args.out,
        plot=plot,
        video=args.video,
        video_steps=args.video_steps,
        mjcf=args.mjcf,
        kinematic=not args.no_kinematic,
        timestep=args.timestep,
        progress=not args.no_progress,
    )


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    if config.video is not None:
        # MuJoCo picks its OpenGL back-end when it is first imported: headless needs EGL/OSMesa.
        os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    from torchctrl.export import PolicyFileError, load_policy
    from torchctrl.io import atomic_write_json, provenance
    from torchctrl.mujoco_sim.evaluate import evaluate_mujoco, format_report
    from torchctrl.mujoco_sim.mjcf import RobotConfig

    robot = RobotConfig(timestep=config.timestep)
    try:
        evaluation = evaluate_mujoco(
            config.policy,
            config.seed_list,
            scenario=config.scenario,
            robot=robot,
            kinematic=config.kinematic,
            progress=config.progress,
        )
    except PolicyFileError as exc:
        print(f"torchctrl mujoco: {exc}", file=sys.stderr)
        return 2
    result = evaluation.to_json()
    messages: list[str] = []
    if config.mjcf is not None:
        from torchctrl.io import atomic_write_text
        from torchctrl.mujoco_sim.mjcf import build_mjcf

        atomic_write_text(config.mjcf, build_mjcf(evaluation.scenario, robot))
        result["mjcf"] = str(config.mjcf)
        messages.append(f"wrote {config.mjcf}")
    if config.plot is not None:
        from torchctrl.plotting import plot_trajectories

        mj_states = evaluation.mujoco_rollout.rollout.states
        shown = min(3, mj_states.shape[0])
        parts = [mj_states[:shown]]
        labels = [f"MuJoCo seed {s}" for s in config.seed_list[:shown]]
        if evaluation.kinematic_rollout is not None:
            parts.append(evaluation.kinematic_rollout.states[:1])
            labels.append(f"kinematic seed {config.seed_list[0]}")
        plot_trajectories(
            evaluation.scenario,
            torch.cat(parts),
            config.plot,
            title=f"{evaluation.mujoco['policy']} on {evaluation.scenario.name}: MuJoCo",
            max_paths=len(labels),
            labels=labels,
        )
        result["plot"] = str(config.plot)
        messages.append(f"wrote {config.plot}")
    if config.video is not None:
        from torchctrl.mujoco_sim.render import VideoConfig, gl_backend, render_episode, write_video

        video = VideoConfig(max_steps=config.video_steps)
        policy = load_policy(config.policy).module
        frames = render_episode(
            evaluation.scenario,
            policy,
            config.seed_list[0],
            robot=robot,
            video=video,
            name=evaluation.mujoco["policy"],
        )
        write_video(frames, config.video, fps=video.fps)
        result["video"] = {
            "path": str(config.video),
            "frames": len(frames),
            "seed": config.seed_list[0],
            "gl_backend": gl_backend(),
        }
        messages.append(f"wrote {config.video} ({len(frames)} frames, MUJOCO_GL={gl_backend()})")
    if config.as_json:
        print(json.dumps(result, indent=2))
    else:
        print(format_report(evaluation))
        for line in messages:
            print(line)
    if config.out is not None:
        payload = {
            **result,
            "config": {
                k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(config).items()
            },
            "provenance": provenance(),
        }
        atomic_write_json(config.out, payload)
    return 0
