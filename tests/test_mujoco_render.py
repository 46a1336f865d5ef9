"""Offscreen rendering: a non-blank frame, a GIF (and an MP4 where imageio-ffmpeg exists).

MuJoCo chooses its OpenGL back-end when it is first imported, so each check runs in a fresh
process with ``MUJOCO_GL`` set: EGL first, then OSMesa. Without either the tests skip and say
which Debian packages provide them.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO_ROOT

_PROBE = """
import json, sys
import numpy as np
from torchctrl.scenario import preset
from torchctrl.mujoco_sim import MujocoRobot
from torchctrl.mujoco_sim.render import FrameRenderer
bot = MujocoRobot(preset("seed"))
with FrameRenderer(bot, 160, 160) as cam:
    frame = cam.render()
print(json.dumps({"shape": list(frame.shape), "dtype": str(frame.dtype)}))
np.save(sys.argv[1], frame)
"""


def _run(code: str, backend: str, *args: str) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ)
    env["MUJOCO_GL"] = backend
    if backend == "osmesa":
        env["PYOPENGL_PLATFORM"] = "osmesa"
    env.setdefault("PYTHONWARNINGS", "ignore::DeprecationWarning")
    return subprocess.run(
        [sys.executable, "-c", code, *args],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )


@pytest.fixture(scope="module")
def gl_backend(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, Path]:
    """The first offscreen back-end that renders here, and the frame it rendered."""
    tmp = tmp_path_factory.mktemp("render")
    errors = []
    for backend in ("egl", "osmesa"):
        target = tmp / f"{backend}.npy"
        proc = _run(_PROBE, backend, str(target))
        if proc.returncode == 0 and target.exists():
            return backend, target
        errors.append(f"{backend}: {proc.stderr.strip().splitlines()[-1:]}")
    pytest.skip(
        "no offscreen OpenGL back-end works here (install Debian's libegl1 libegl-mesa0 "
        "libgl1-mesa-dri libopengl0 for MUJOCO_GL=egl, or libosmesa6 for osmesa): "
        + "; ".join(errors)
    )


def test_rendered_frame_is_not_blank(gl_backend: tuple[str, Path]) -> None:
    import numpy as np

    _, path = gl_backend
    frame = np.load(path)
    assert frame.shape == (160, 160, 3) and frame.dtype == np.uint8
    assert frame.std() > 10, "the frame is (nearly) one colour"
    # The robot's chassis is blue (rgba 0.15 0.35 0.75) and the obstacles grey on the floor.
    blue = (frame[..., 2].astype(int) - frame[..., 0].astype(int)) > 60
    assert blue.sum() > 20, "the robot is not in the picture"
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 50


def test_cli_writes_a_gif(gl_backend: tuple[str, Path], tmp_path: Path) -> None:
    backend, _ = gl_backend
    policy = tmp_path / "p.pt"
    gif = tmp_path / "run.gif"
    code = f"""
import sys
from torchctrl.scenario import preset
from torchctrl.export import save_policy, policy_meta
from torchctrl.policies import ProportionalPolicy
sc = preset("seed")
save_policy(ProportionalPolicy(sc), {str(policy)!r}, policy_meta("baseline", sc, {{}}))
sc.replace(episode_steps=4).to_file({str(tmp_path / "short.json")!r})
from torchctrl.cli import main
sys.exit(main(["mujoco", {str(policy)!r}, "--scenario", {str(tmp_path / "short.json")!r},
               "--seeds", "1", "--no-kinematic", "--no-progress",
               "--json", "--video", {str(gif)!r}, "--video-steps", "3"]))
"""
    proc = _run(code, backend)
    assert proc.returncode == 0, proc.stderr
    printed = json.loads(proc.stdout)
    assert printed["video"]["gl_backend"] == backend
    from PIL import Image

    with Image.open(gif) as img:
        assert img.n_frames == printed["video"]["frames"] == 1 + 3 * 2  # 2 frames per step
        img.seek(img.n_frames - 1)
        last = img.convert("RGB")
    import numpy as np

    assert np.asarray(last).std() > 10


@pytest.mark.skipif(
    importlib.util.find_spec("imageio_ffmpeg") is None,
    reason="writing .mp4 needs the optional imageio-ffmpeg package (GIFs need only Pillow)",
)
def test_mp4_writer(tmp_path: Path) -> None:
    import imageio_ffmpeg
    import numpy as np

    from torchctrl.mujoco_sim.render import write_video

    frames = [np.full((64, 96, 3), 20 * i, dtype=np.uint8) for i in range(8)]
    path = write_video(frames, tmp_path / "clip.mp4", fps=8)
    assert path.read_bytes()[4:8] == b"ftyp"  # an MP4 container
    n_frames, seconds = imageio_ffmpeg.count_frames_and_secs(str(path))
    assert n_frames == len(frames) and seconds == pytest.approx(1.0)


def test_unknown_video_suffix_is_an_error(tmp_path: Path) -> None:
    import numpy as np

    from torchctrl.mujoco_sim.render import RenderError, write_video

    with pytest.raises(RenderError, match=r"\.gif or \.mp4"):
        write_video([np.zeros((8, 8, 3), np.uint8)], tmp_path / "clip.avi")
