"""The distilled policy: a small MLP on robot-frame scene features, squashed into the bounds:
z = clamp((φ(x, k) − μ)/σ, ±c) (φ: :class:`SceneFeatures`), u = u_mid + u_half·tanh(MLP(z)).

:class:`MLPPolicy` is a :class:`~torchctrl.policies.base.TrackingPolicy` (``kind: "mlp"``,
inputs validated); :func:`export_mlp` writes ``mlp.pt`` (TorchScript, frozen) and ``mlp.pt2``.
No ``from __future__ import annotations``: the module is compiled with TorchScript.
"""

import copy
import io
import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from torchctrl.distill.config import NetworkConfig
from torchctrl.distill.features import SceneFeatures
from torchctrl.export import policy_meta, save_policy
from torchctrl.io import atomic_write_bytes
from torchctrl.policies.base import TrackingPolicy
from torchctrl.policies.shield import ShieldConfig, ShieldedPolicy
from torchctrl.scenario import Scenario

KIND = "mlp"
SHIELDED_KIND = "mlp-shielded"
"""The kind of an MLP exported behind a :class:`~torchctrl.policies.shield.ShieldedPolicy`."""

PT2_SIGNATURE = (
    "u[B, 2] float32 = program(state[B, 3] float32, k[B] int64), B ≥ 1 dynamic; the "
    "inputs are NOT validated (the caller must pass finite float32 states and int64 k: use "
    "the TorchScript mlp.pt for checked calls); output inside the control bounds"
)
"""The calling convention of the ``torch.export`` file (also stored in its meta.json)."""


def _activation(name: str) -> nn.Module:
    kinds = {"tanh": nn.Tanh, "silu": nn.SiLU, "relu": nn.ReLU, "elu": nn.ELU}
    if name not in kinds:
        raise ValueError(f"activation: unknown {name!r}")
    return kinds[name]()


class MLPPolicy(TrackingPolicy):
    """``u[B, 2] = MLPPolicy(state[B, 3] float32, k[B] int64)`` for ``scenario`` (or overrides
    ``reference_table`` [N, 3], ``obstacles`` [M, 3]); buffers ``feature_mean``/``_std`` [F],
    ``u_mid``/``u_half`` [2]."""

    __jit_unused_properties__ = ["n_parameters"]

    clip: float
    feature_mean: torch.Tensor
    feature_std: torch.Tensor
    u_mid: torch.Tensor
    u_half: torch.Tensor

    def __init__(
        self,
        scenario: Scenario,
        config: NetworkConfig | None = None,
        reference_table: np.ndarray | None = None,
        obstacles: np.ndarray | None = None,
    ) -> None:
        super().__init__(scenario)
        self.scenario = scenario
        self.config = config or NetworkConfig()
        ref = scenario.reference_table() if reference_table is None else reference_table
        obs = scenario.obstacle_array() if obstacles is None else obstacles
        ref, expected = np.asarray(ref, dtype=np.float64), (scenario.period_steps, 3)
        if ref.shape != expected:
            raise ValueError(f"reference_table: expected {expected}, got {ref.shape}")
        self.reference = torch.tensor(ref, dtype=torch.float32)
        self.features = SceneFeatures(ref, obs, scenario.robot_radius, self.config.ref_offsets)
        n_in = self.features.n_features
        self.clip = float(self.config.feature_clip)
        self.register_buffer("feature_mean", torch.zeros(n_in))
        self.register_buffer("feature_std", torch.ones(n_in))
        low = torch.tensor(scenario.control_low, dtype=torch.float32)
        high = torch.tensor(scenario.control_high, dtype=torch.float32)
        self.register_buffer("u_mid", (high + low) / 2)
        self.register_buffer("u_half", (high - low) / 2)
        layers: list = []
        width = n_in
        for hidden in self.config.hidden:
            layers += [nn.Linear(width, hidden), _activation(self.config.activation)]
            width = hidden
        layers.append(nn.Linear(width, 2))
        self.net = nn.Sequential(*layers)

    def set_normalisation(self, features: torch.Tensor, min_std: float = 1e-3) -> None:
        """μ, σ from training features [n, F] (σ floored at ``min_std``)."""
        with torch.no_grad():
            self.feature_mean.copy_(features.mean(dim=0))
            self.feature_std.copy_(features.std(dim=0).clamp_min(min_std))

    def normalised(self, features: torch.Tensor) -> torch.Tensor:
        """z = clamp((φ − μ)/σ, ±clip): [B, F]."""
        z = (features - self.feature_mean) / self.feature_std
        return torch.clamp(z, -self.clip, self.clip)

    def head(self, z: torch.Tensor) -> torch.Tensor:
        """tanh(MLP(z)) ∈ [−1, 1]: the control in half-range units, [B, 2]."""
        return torch.tanh(self.net(z))

    def to_control(self, squashed: torch.Tensor) -> torch.Tensor:
        """u = u_mid + u_half · squashed: [B, 2]."""
        return self.u_mid + self.u_half * squashed

    def from_control(self, u: torch.Tensor) -> torch.Tensor:
        """The inverse of :meth:`to_control` (controls → half-range units)."""
        return (u - self.u_mid) / self.u_half

    def act(self, state: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        return self.to_control(self.head(self.normalised(self.features(state, k))))

    @property
    def n_parameters(self) -> int:
        """Trainable parameter count."""
        return sum(p.numel() for p in self.parameters())


class _ActLinear(nn.Module):
    """y = W·act(x) + b (F.linear: one GEMM with the bias, not the mm + add of a scripted addmm)."""

    def __init__(self, act: nn.Module, linear: nn.Linear) -> None:
        super().__init__()
        self.act, self.linear = act, linear

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.nn.functional.linear(self.act(x), self.linear.weight, self.linear.bias)


class FusedMLPPolicy(TrackingPolicy):
    """An :class:`MLPPolicy` with features, normalisation and first layer folded into one weighted
    sum of table rows (without the ±clip, which only acts far outside the training data).

    With c = cos θ, s = sin θ, p = (x, y), W' = W₁ diag(1/σ), b' = b₁ − W'μ, W'_f,j, W'_l,j
    the columns of the forward/left robot-frame coordinates of table row j (m_j = 1 for
    positions, 0 for heading vectors), the first pre-activation is exactly

        a₁ = c·G_c[k] + s·G_s[k] + c·x·M_c,x + c·y·M_c,y + s·x·M_s,x + s·y·M_s,y + Σ_m d_m·W'_d,m + b'',
        G_c[k] = Σ_j W'_f,j T_x,j[k] + W'_l,j T_y,j[k],   G_s[k] = Σ_j W'_f,j T_y,j[k] − W'_l,j T_x,j[k],
        M_c = −(a, b), M_s = (b, −a),  a = Σ_j m_j W'_f,j,  b = Σ_j m_j W'_l,j,

    d_m = ‖c_m − p‖, b'' = b' − W'_d·(ρ + r_robot). Above ``small_batch`` (128) rows: one
    ``embedding_bag`` over ``rows`` [2N + 5 + M, h] (weights (c, s, c·x, c·y, s·x, s·y, d, 1));
    below: ``table`` [N, 2h] = G_c | G_s, ``pos_weight`` [2, 2h] = M_c | M_s, ``dist_weight``
    [M, h], ``bias1`` [h] in two addmm and two addcmul.
    """

    period: int
    hidden: int
    small_batch: int
    rows: torch.Tensor
    table: torch.Tensor
    pos_weight: torch.Tensor
    dist_weight: torch.Tensor
    bias1: torch.Tensor
    row_base: torch.Tensor
    row_k_mask: torch.Tensor
    obstacle_xy: torch.Tensor
    phase: torch.Tensor
    one: torch.Tensor
    u_mid: torch.Tensor
    u_half: torch.Tensor

    def __init__(self, policy: MLPPolicy) -> None:
        super().__init__(policy.scenario)
        feats = policy.features
        first = policy.net[0]
        if not isinstance(first, nn.Linear):
            raise TypeError("the first layer of the MLP must be nn.Linear")
        with torch.no_grad():
            self.reference = policy.reference.clone()
            self.u_low, self.u_high = policy.u_low.clone(), policy.u_high.clone()
            n_pts = feats.points.shape[1]
            n = int(feats.period)
            w = first.weight.double() / policy.feature_std.double()  # W' [h, F]
            b = first.bias.double() - w @ policy.feature_mean.double()  # b'
            wf, wl = w[:, 0 : 2 * n_pts : 2], w[:, 1 : 2 * n_pts : 2]  # [h, P]
            wd = w[:, 2 * n_pts :]  # [h, M]
            tx, ty = feats.points[:, :, 0].double(), feats.points[:, :, 1].double()  # [N, P]
            mask = feats.position_mask[:, 0].double()  # [P]
            g_c = tx @ wf.T + ty @ wl.T  # [N, h]
            g_s = ty @ wf.T - tx @ wl.T
            a, bb = wf @ mask, wl @ mask
            # rows in the order of the weights (c, s, c·x, c·y, s·x, s·y, d_1 … d_M, 1)
            fixed = torch.stack([-a, -bb, bb, -a, *wd.T, b - wd @ feats.keep_out.double()])
            self.register_buffer("rows", torch.cat([g_c, g_s, fixed]).float().contiguous())
            n_obs = wd.shape[1]
            base = torch.cat([torch.tensor([0, n]), 2 * n + torch.arange(4 + n_obs + 1)])
            k_mask = torch.zeros_like(base)
            k_mask[:2] = 1
            self.register_buffer("row_base", base)
            self.register_buffer("row_k_mask", k_mask)
            # the same numbers laid out for the small-batch matmuls
            self.register_buffer("table", torch.cat([g_c, g_s], dim=1).float())
            m_c, m_s = fixed[0:2], fixed[2:4]  # rows x, y of M_c and of M_s
            self.register_buffer("pos_weight", torch.cat([m_c, m_s], dim=1).float())
            self.register_buffer("dist_weight", fixed[4 : 4 + n_obs].float().contiguous())
            self.register_buffer("bias1", fixed[-1].float())
            self.register_buffer("obstacle_xy", feats.obstacles[:, :2].clone())
            self.register_buffer("phase", torch.tensor([0.0, 0.5 * 3.141592653589793]))
            self.register_buffer("one", torch.ones(1, 1))
            self.register_buffer("u_mid", policy.u_mid.clone())
            self.register_buffer("u_half", policy.u_half.clone())
        self.period = int(feats.period)
        self.hidden = int(first.out_features)
        self.small_batch = 128
        rest = list(policy.net)[1:]
        if len(rest) % 2 or not all(isinstance(m, nn.Linear) for m in rest[1::2]):
            raise TypeError("the MLP must alternate activation and nn.Linear layers")
        self.tail = nn.Sequential(
            *[
                _ActLinear(copy.deepcopy(a), copy.deepcopy(lin))  # type: ignore[arg-type]
                for a, lin in zip(rest[::2], rest[1::2], strict=True)
            ]
        )

    def act(self, state: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        pos = state[:, :2]
        cs = torch.cos(state[:, 2:3] - self.phase)  # [B, 2]: (cos θ, sin θ)
        dist = torch.cdist(pos, self.obstacle_xy, compute_mode="donot_use_mm_for_euclid_dist")
        layer = torch.remainder(k, self.period)
        if state.size(0) <= self.small_batch:
            # fewer, smaller ops: a₁ = c·(G_c[k] + p·M_c) + s·(G_s[k] + p·M_s) + W'_d·d + b''
            g = torch.addmm(self.table.index_select(0, layer), pos, self.pos_weight)
            pre = torch.addmm(self.bias1, dist, self.dist_weight)
            pre = torch.addcmul(pre, g[:, : self.hidden], cs[:, 0:1])
            pre = torch.addcmul(pre, g[:, self.hidden :], cs[:, 1:2])
        else:
            # one pass that writes a₁ [B, h] and nothing else (large batches: memory-bound)
            cross = (cs.unsqueeze(2) * pos.unsqueeze(1)).view(-1, 4)  # (c·x, c·y, s·x, s·y)
            weights = torch.cat([cs, cross, dist, self.one.expand(cs.size(0), 1)], dim=1)
            index = torch.addcmul(self.row_base, layer.unsqueeze(1), self.row_k_mask)
            pre = torch.nn.functional.embedding_bag(
                index, self.rows, mode="sum", per_sample_weights=weights
            )
        return torch.addcmul(self.u_mid, self.u_half, torch.tanh(self.tail(pre)))


class UncheckedMLP(nn.Module):
    """``u[B, 2] = UncheckedMLP(state[B, 3] float32, k[B] int64)``: ``act`` clamped into the
    bounds, no input validation (for ``torch.export``; the caller guarantees the inputs)."""

    def __init__(self, policy: TrackingPolicy) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, state: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        u = self.policy.act(state, k)
        return self.policy.clamp(u)


def deployable(
    policy: MLPPolicy,
    fused: bool = True,
    shield: ShieldConfig | None = None,
    small_batch: int | None = None,
) -> TrackingPolicy:
    """The exported module, in eval mode: :class:`FusedMLPPolicy` of ``policy`` or ``policy``,
    behind a :class:`ShieldedPolicy` on ``policy.scenario`` when ``shield`` is given;
    ``small_batch`` overrides the fused module's small-batch threshold."""
    inner: TrackingPolicy = FusedMLPPolicy(policy) if fused else policy
    if isinstance(inner, FusedMLPPolicy) and small_batch is not None:
        inner.small_batch = small_batch
    if shield is not None:
        inner = ShieldedPolicy(inner, policy.scenario, shield)
    return inner.eval()


def export_pt2(
    policy: MLPPolicy,
    path: str | Path,
    meta: dict[str, Any],
    fused: bool = True,
    shield: ShieldConfig | None = None,
) -> None:
    """Write ``torch.export`` of :class:`UncheckedMLP` (dynamic batch, one graph) with meta.json."""
    module = UncheckedMLP(deployable(policy, fused, shield, small_batch=0)).eval()
    example = (torch.tensor([[1.3, 0.0, 1.57], [0.0, 1.0, 0.0]]), torch.tensor([0, 1]))
    batch = torch.export.Dim("batch", min=1, max=1 << 20)
    with torch.no_grad():
        shapes = ({0: batch}, {0: batch})
        program = torch.export.export(module, example, dynamic_shapes=shapes, strict=False)
    extra = {"meta.json": json.dumps({**meta, "signature": PT2_SIGNATURE}, indent=2, default=str)}
    buffer = io.BytesIO()  # (torch.export.save warns about a temporary name not ending in .pt2)
    torch.export.save(program, buffer, extra_files=extra)
    atomic_write_bytes(path, buffer.getvalue())


def load_pt2(path: str | Path) -> tuple[Any, dict[str, Any]]:
    """Load an ``mlp.pt2``: (callable module, meta dict)."""
    extra = {"meta.json": ""}
    program = torch.export.load(str(path), extra_files=extra)
    return program.module(), json.loads(extra["meta.json"])


def export_mlp(
    policy: MLPPolicy,
    path: str | Path,
    scenario: Scenario,
    training: dict[str, Any],
    metrics: dict[str, Any] | None = None,
    fused: bool = True,
    shield: ShieldConfig | None = None,
    pt2: bool = True,
) -> tuple[Path, Path | None]:
    """Write ``path`` (TorchScript, frozen, kind "mlp", or "mlp-shielded" behind ``shield``) and,
    with ``pt2``, its ``.pt2``: (pt_path, pt2_path or None)."""
    path, policy = Path(path), policy.eval()
    cfg = policy.config
    network = {"ref_offsets": list(cfg.ref_offsets), "hidden": list(cfg.hidden)}
    network |= {"activation": cfg.activation, "feature_clip": cfg.feature_clip}
    network |= {"n_features": policy.features.n_features, "n_parameters": policy.n_parameters}
    training = {**training, "network": {**network, "fused_export": fused}}
    if shield is not None:
        training["shield"] = {**asdict(shield), "margins_m": shield.margins(scenario)}
    meta = policy_meta(KIND if shield is None else SHIELDED_KIND, scenario, training)
    meta["metrics"] = dict(metrics or {})
    save_policy(deployable(policy, fused, shield), path, meta, freeze=True)
    if not pt2:
        return path, None
    pt2_path = path.with_suffix(".pt2")
    export_pt2(policy, pt2_path, meta, fused, shield)
    return path, pt2_path
