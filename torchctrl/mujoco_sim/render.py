"""Offscreen rendering of a MuJoCo episode to a GIF (Pillow) or an MP4 (imageio-ffmpeg); headless
machines need ``MUJOCO_GL=egl`` or ``osmesa`` set before ``mujoco`` is first imported."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from torchctrl.mujoco_sim.env import MujocoRobot
from torchctrl.mujoco_sim.mjcf import RobotConfig
from torchctrl.mujoco_sim.plant import MujocoPlant
from torchctrl.scenario import ConfigError, Scenario, require_int
from torchctrl.sim import Policy, StepEvent, closed_loop, draw_noise


class RenderError(RuntimeError):
    """Offscreen rendering is not available, or a video cannot be written."""


def gl_backend() -> str:
    """The OpenGL back-end MuJoCo uses in this process (``MUJOCO_GL`` at import time)."""
    return os.environ.get("MUJOCO_GL", "") or "glfw (default; needs a display)"


@dataclass(frozen=True)
class VideoConfig:
    """How to film an episode."""

    width: int = 400
    """Frame width in pixels."""
    height: int = 400
    """Frame height in pixels."""
    frames_per_step: int = 2
    """Frames per control period Δ (spread evenly over its substeps)."""
    fps: float = 16.0
    """Playback frames per second (with Δ = 0.5 s and 2 frames per step: 4× real time)."""
    max_steps: int | None = None
    """Film only the first this many control steps (None: the whole episode)."""

    def __post_init__(self) -> None:
        for name in ("width", "height", "frames_per_step"):
            require_int(getattr(self, name), f"video.{name}", 1)
        if not (self.width <= 1280 and self.height <= 1280):
            raise ConfigError(
                f"video.width/height: at most 1280 (the model's offscreen buffer), got "
                f"{self.width}×{self.height}"
            )
        if not (math.isfinite(self.fps) and self.fps > 0):
            raise ConfigError(f"video.fps: must be > 0, got {self.fps!r}")
        if self.max_steps is not None:
            require_int(self.max_steps, "video.max_steps", 1)


class FrameRenderer:
    """Renders RGB frames [H, W, 3] uint8 of a robot's model from a fixed overview camera."""

    def __init__(self, robot: MujocoRobot, width: int = 480, height: int = 480) -> None:
        try:
            self._renderer = mujoco.Renderer(robot.model, height=height, width=width)
        except Exception as exc:  # the GL back-ends raise various types
            raise RenderError(
                f"offscreen rendering is not available with MUJOCO_GL={gl_backend()!r}: {exc}. "
                "Install Debian's libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0 (EGL) or "
                "libosmesa6 (OSMesa) and set MUJOCO_GL=egl or osmesa before Python starts."
            ) from exc
        self._camera = cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        scenario = robot.scenario
        pts = np.vstack(
            [scenario.reference_table()[:, :2], np.array(scenario.initial_state[:2])[None]]
            + [np.array([[o.x, o.y]]) for o in scenario.obstacles]
        )
        center = (pts.min(axis=0) + pts.max(axis=0)) / 2
        span = float(np.max(pts.max(axis=0) - pts.min(axis=0))) + 1.5
        cam.lookat[:] = (center[0], center[1], 0.0)
        cam.distance, cam.elevation, cam.azimuth = span * 1.55, -72.0, 90.0
        self.robot = robot
        # Shadows and reflections cost most of a software-rendered frame and show little here.
        flags = self._renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0

    def render(self, label: str | None = None) -> np.ndarray:
        """One frame of the robot's current state; ``label`` is drawn in the top-left corner."""
        self._renderer.update_scene(self.robot.data, camera=self._camera)
        frame = np.array(self._renderer.render(), copy=True)
        if label:
            from PIL import Image, ImageDraw

            img = Image.fromarray(frame)
            ImageDraw.Draw(img).text((8, 6), label, fill=(0, 0, 0))
            frame = np.asarray(img)
        return frame

    def close(self) -> None:
        self._renderer.close()

    def __enter__(self) -> FrameRenderer:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class _Film:
    """Frames of one robot's episode, labelled with the step, (v, ω) and the contact steps."""

    def __init__(
        self, cam: FrameRenderer, plant: MujocoPlant, video: VideoConfig, name: str, seed: int
    ) -> None:
        self.cam, self.plant = cam, plant
        self.every = max(1, plant.substeps // video.frames_per_step)
        self.prefix = f"{name} seed {seed}"
        self.k = self.contact_steps = 0
        self.frames = [cam.render(f"{self.prefix}  k=0  t=0.0 s")]

    def _label(self) -> str:
        v, w = (float(c) for c in self.plant.commands[0])
        return (
            f"{self.prefix}  k={self.k}  t={self.k * self.plant.scenario.dt:.1f} s  "
            f"v={v:.2f} w={w:+.2f}  contact steps {self.contact_steps}"
        )

    def on_substep(self, row: int, i: int) -> None:
        if (i + 1) % self.every == 0 and (i + 1) < self.plant.substeps:
            self.frames.append(self.cam.render(self._label()))

    def on_step(self, event: StepEvent) -> None:
        self.frames.append(self.cam.render(self._label()))
        self.contact_steps += int(event.info["collision"][0])
        self.k = event.t + 1


def render_episode(
    scenario: Scenario,
    policy: Policy,
    seed: int,
    robot: RobotConfig | None = None,
    video: VideoConfig | None = None,
    name: str = "",
) -> list[np.ndarray]:
    """Frames [H, W, 3] uint8 of one seed's MuJoCo episode: the evaluator's closed loop for that
    seed (the first ``video.max_steps`` of its noise), so the film shows the run that was scored."""
    video = video or VideoConfig()
    plant = MujocoPlant(scenario, robot)
    steps = min(scenario.episode_steps, video.max_steps or scenario.episode_steps)
    noise = draw_noise(scenario, seed, scenario.episode_steps)[None, :steps]
    with FrameRenderer(plant.robots[0], video.width, video.height) as cam:
        film = _Film(cam, plant, video, name, seed)
        plant.on_substep = film.on_substep
        closed_loop(plant, policy, [seed], steps, noise=noise, on_step=film.on_step)
    return film.frames


def write_video(frames: Sequence[np.ndarray], path: str | Path, fps: float = 16.0) -> Path:
    """Write frames to ``.gif`` (Pillow) or ``.mp4`` (imageio-ffmpeg), atomically; RenderError
    for an unknown suffix, no frames, or ``.mp4`` without imageio-ffmpeg."""
    from torchctrl.io import atomic_write

    path = Path(path)
    if not frames:
        raise RenderError("video: no frames to write")
    suffix = path.suffix.lower()
    if suffix == ".gif":
        from PIL import Image

        images = [Image.fromarray(np.asarray(f)) for f in frames]
        duration = int(round(1000.0 / fps))  # ms per frame
        options = {"save_all": True, "append_images": images[1:], "duration": duration, "loop": 0}
        atomic_write(path, lambda tmp: images[0].save(tmp, "GIF", **options))
        return path
    if suffix != ".mp4":
        raise RenderError(f"video: {path.name!r} must end in .gif or .mp4")
    try:
        import imageio_ffmpeg
    except ImportError as exc:
        raise RenderError(
            "video: writing .mp4 needs the imageio-ffmpeg package (pip install "
            "imageio-ffmpeg); or ask for a .gif, which needs only Pillow"
        ) from exc
    height, width = np.asarray(frames[0]).shape[:2]

    def write_mp4(tmp: Path) -> None:
        options = {"codec": "libx264", "pix_fmt_out": "yuv420p", "macro_block_size": 16}
        writer = imageio_ffmpeg.write_frames(
            str(tmp), (width, height), fps=fps, output_params=["-f", "mp4"], **options
        )
        writer.send(None)
        for f in frames:
            writer.send(np.ascontiguousarray(f))
        writer.close()

    atomic_write(path, write_mp4)
    return path
