"""Scene features for the distilled policy: everything in the robot frame.

For a state (x, y, θ) at step k, R(−θ) the rotation into the robot frame, p = (x, y) and the
reference offsets o_0 = 0 < o_1 < … < o_{H−1}:

* reference points   R(−θ)(r_{k+o_j} − p)                                (2 per offset)
* reference headings R(−θ)(cos α_{k+o_j}, sin α_{k+o_j}) = (cos(α−θ), sin(α−θ))  (2 per offset)
* obstacle centres   R(−θ)(c_m − p)                                       (2 per obstacle)
* clearances         ‖c_m − p‖ − ρ_m − r_robot                            (1 per obstacle)

invariant to a rigid motion of robot, reference and obstacles together (TorchScript-compiled)."""

import math

import numpy as np
import torch
from torch import nn


class SceneFeatures(nn.Module):
    """``features[B, F] = SceneFeatures(state[B, 3], k[B])``, F = 4H + 3M (see module doc), from
    ``reference_table`` [N, 3] (rx, ry, α) over one period, ``obstacles`` [M, 3] (x, y, radius),
    r_robot and the offsets o_j. Buffers: ``points`` [N, 2H + M, 2], ``position_mask``
    [2H + M, 1] (1: a position row, 0: a heading), ``obstacles`` [M, 3], ``keep_out`` [M]."""

    period: int
    n_offsets: int
    n_obstacles: int
    points: torch.Tensor
    position_mask: torch.Tensor
    obstacles: torch.Tensor
    keep_out: torch.Tensor

    def __init__(
        self,
        reference_table: np.ndarray,
        obstacles: np.ndarray,
        robot_radius: float,
        ref_offsets: tuple[int, ...],
    ) -> None:
        super().__init__()
        ref = np.asarray(reference_table, dtype=np.float64)
        obs = np.asarray(obstacles, dtype=np.float64).reshape(-1, 3)
        offsets = [int(o) for o in ref_offsets]
        n, h, m = ref.shape[0], len(offsets), obs.shape[0]
        idx = (np.arange(n)[:, None] + np.asarray(offsets)[None, :]) % n  # [N, H]
        window = ref[idx]  # [N, H, 3]
        positions = window[..., :2]
        headings = np.stack([np.cos(window[..., 2]), np.sin(window[..., 2])], axis=-1)
        centres = np.broadcast_to(obs[None, :, :2], (n, m, 2))
        table = np.concatenate([positions, headings, centres], axis=1)  # [N, 2H + M, 2]
        mask = np.concatenate([np.ones(h), np.zeros(h), np.ones(m)])[:, None]
        self.period, self.n_offsets, self.n_obstacles = n, h, m
        self.register_buffer("points", torch.tensor(table, dtype=torch.float32))
        self.register_buffer("position_mask", torch.tensor(mask, dtype=torch.float32))
        self.register_buffer("obstacles", torch.tensor(obs, dtype=torch.float32))
        keep_out = obs[:, 2] + float(robot_radius)
        self.register_buffer("keep_out", torch.tensor(keep_out, dtype=torch.float32))

    @property
    def n_features(self) -> int:
        """F = 4H + 3M."""
        return 4 * self.n_offsets + 3 * self.n_obstacles

    def forward(self, state: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """state [B, 3] float32 (x, y, θ), k [B] int64 → features [B, F] float32."""
        batch = state.size(0)
        pts = self.points[torch.remainder(k, self.period)]  # [B, P, 2]
        rel = pts - state[:, :2].unsqueeze(1) * self.position_mask  # [B, P, 2]
        c, s = torch.cos(state[:, 2]), torch.sin(state[:, 2])
        # row vector [X, Y] @ [[c, −s], [s, c]] = [cX + sY, −sX + cY] = R(−θ)[X, Y]
        rot = torch.stack([c, -s, s, c], dim=1).view(batch, 2, 2)
        local = torch.bmm(rel, rot).reshape(batch, -1)  # [B, 2P]
        dist = torch.linalg.vector_norm(rel[:, 2 * self.n_offsets :, :], dim=2)  # [B, M]
        return torch.cat([local, dist - self.keep_out], dim=1)


def feature_names(ref_offsets: tuple[int, ...], n_obstacles: int) -> list[str]:
    """Names of the F features in :class:`SceneFeatures` order (for logs and debugging)."""
    rows = [f"ref{o}" for o in ref_offsets] + [f"head{o}" for o in ref_offsets]
    rows += [f"obs{m}" for m in range(n_obstacles)]
    names = [f"{row}_{axis}" for row in rows for axis in ("fwd", "left")]
    return names + [f"clear{m}" for m in range(n_obstacles)]


def _rotation(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s], [s, c]])


def rigid_transform_scene(
    reference_table: np.ndarray, obstacles: np.ndarray, angle: float, shift: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray]:
    """Reference [N, 3] (α + angle) and obstacles [M, 3] rotated by ``angle``, then shifted."""
    rot = _rotation(angle)
    ref = np.array(reference_table, dtype=np.float64, copy=True)
    ref[:, :2] = ref[:, :2] @ rot.T + np.asarray(shift)
    ref[:, 2] = ref[:, 2] + angle
    obs = np.array(obstacles, dtype=np.float64, copy=True).reshape(-1, 3)
    obs[:, :2] = obs[:, :2] @ rot.T + np.asarray(shift)
    return ref, obs


def rigid_transform_states(
    states: torch.Tensor, angle: float, shift: tuple[float, float]
) -> torch.Tensor:
    """The same rigid motion of states [..., 3]: (x, y) rotated and shifted, θ + angle."""
    rot = torch.tensor(_rotation(angle), dtype=states.dtype)
    xy = states[..., :2] @ rot.T + torch.tensor(shift, dtype=states.dtype)
    return torch.cat([xy, states[..., 2:3] + angle], dim=-1)
