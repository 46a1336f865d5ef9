"""The model written once: the three back-ends agree, and closed-form cases hold."""

from __future__ import annotations

import math

import casadi
import numpy as np
import pytest
import torch

from torchctrl.model import (
    SINC_TAYLOR_BELOW,
    dynamics,
    error_dynamics,
    error_state,
    reference_state,
    sinc,
    stage_cost,
    wrap_angle,
)
from torchctrl.scenario import Scenario

PLANTS = ("exact", "euler")


def _random_inputs(n: int = 400, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    state = rng.uniform([-4, -4, -10], [4, 4, 10], size=(n, 3))
    control = rng.uniform([0.0, -1.5], [1.5, 1.5], size=(n, 2))
    # ω = 0 exactly and ω near zero (ωΔ/2 either side of the sinc's Taylor threshold, Δ = 0.5)
    near_zero = [
        0.0,
        1e-12,
        -1e-9,
        1e-7,
        4 * SINC_TAYLOR_BELOW * 0.999,
        4 * SINC_TAYLOR_BELOW * 1.001,
        -3e-4,
    ]
    control[: len(near_zero), 1] = near_zero
    noise = rng.normal(0, [0.04, 0.04, 0.004], size=(n, 3))
    return state, control, noise


def _casadi_rows(fn: casadi.Function, *arrays: np.ndarray) -> np.ndarray:
    return np.array([np.array(fn(*[a[i] for a in arrays])).ravel() for i in range(len(arrays[0]))])


@pytest.mark.parametrize("plant", PLANTS)
def test_dynamics_backends_agree(plant: str) -> None:
    state, control, noise = _random_inputs()
    out_np = dynamics(state, control, 0.5, plant, noise)
    out_t = dynamics(
        torch.from_numpy(state), torch.from_numpy(control), 0.5, plant, torch.from_numpy(noise)
    )
    x, u, w = casadi.SX.sym("x", 3), casadi.SX.sym("u", 2), casadi.SX.sym("w", 3)
    fn = casadi.Function("f", [x, u, w], [dynamics(x, u, 0.5, plant, w)])
    out_ca = _casadi_rows(fn, state, control, noise)
    np.testing.assert_allclose(out_t.numpy(), out_np, rtol=0, atol=1e-9)
    np.testing.assert_allclose(out_ca, out_np, rtol=0, atol=1e-9)
    # MX symbols (what a multiple-shooting NLP may use) give the same
    xm, um = casadi.MX.sym("x", 3), casadi.MX.sym("u", 2)
    fn_mx = casadi.Function("f", [xm, um], [dynamics(xm, um, 0.5, plant)])
    np.testing.assert_allclose(
        _casadi_rows(fn_mx, state, control), dynamics(state, control, 0.5, plant), atol=1e-9
    )


@pytest.mark.parametrize("plant", PLANTS)
def test_error_dynamics_and_cost_backends_agree(seed_scenario: Scenario, plant: str) -> None:
    state, control, noise = _random_inputs(seed=1)
    k = np.arange(len(state)) * 7 % 250
    ref, ref_next = reference_state(seed_scenario, k), reference_state(seed_scenario, k + 1)
    err = error_state(state, ref)
    out_np = error_dynamics(err, control, ref, ref_next, 0.5, plant, noise)
    t = torch.from_numpy
    out_t = error_dynamics(t(err), t(control), t(ref), t(ref_next), 0.5, plant, t(noise))
    e, u, r0, r1, w = (
        casadi.SX.sym(n, d) for n, d in [("e", 3), ("u", 2), ("r0", 3), ("r1", 3), ("w", 3)]
    )
    fn = casadi.Function("g", [e, u, r0, r1, w], [error_dynamics(e, u, r0, r1, 0.5, plant, w)])
    out_ca = _casadi_rows(fn, err, control, ref, ref_next, noise)
    np.testing.assert_allclose(out_t.numpy(), out_np, atol=1e-9)
    # wrapped headings may land on either side of ±π: compare the angle through cos/sin
    np.testing.assert_allclose(out_ca[:, :2], out_np[:, :2], atol=1e-9)
    np.testing.assert_allclose(np.cos(out_ca[:, 2] - out_np[:, 2]), 1.0, atol=1e-12)
    cost_np = stage_cost(err, control, seed_scenario.cost)
    cost_t = stage_cost(t(err), t(control), seed_scenario.cost)
    cfn = casadi.Function("L", [e, u], [stage_cost(e, u, seed_scenario.cost)])
    np.testing.assert_allclose(cost_t.numpy(), cost_np, atol=1e-9)
    np.testing.assert_allclose(_casadi_rows(cfn, err, control).ravel(), cost_np, atol=1e-9)
    # the reference itself agrees across back-ends too
    kk = casadi.SX.sym("k")
    rfn = casadi.Function("r", [kk], [reference_state(seed_scenario, kk)])
    np.testing.assert_allclose(_casadi_rows(rfn, k.astype(float)), ref, atol=1e-9)
    np.testing.assert_allclose(
        reference_state(seed_scenario, torch.from_numpy(k)).numpy(), ref, atol=1e-12
    )


def test_error_dynamics_match_report_equations(seed_scenario: Scenario) -> None:
    """Eq. (3)–(4) of the report written out independently."""
    state, control, noise = _random_inputs(seed=2)
    k = np.arange(len(state)) % 100
    ref, ref_next = reference_state(seed_scenario, k), reference_state(seed_scenario, k + 1)
    err = error_state(state, ref)
    v, w = control[:, 0], control[:, 1]
    dt = seed_scenario.dt
    half = w * dt / 2
    gain = dt * v * np.where(half == 0, 1.0, np.sin(half) / np.where(half == 0, 1.0, half))
    heading = err[:, 2] + ref[:, 2] + half
    expected_p = err[:, :2] + gain[:, None] * np.stack([np.cos(heading), np.sin(heading)], 1)
    expected_p += ref[:, :2] - ref_next[:, :2] + noise[:, :2]
    expected_th = err[:, 2] + dt * w + ref[:, 2] - ref_next[:, 2] + noise[:, 2]
    got = error_dynamics(err, control, ref, ref_next, dt, "exact", noise)
    np.testing.assert_allclose(got[:, :2], expected_p, atol=1e-12)
    np.testing.assert_allclose(np.cos(got[:, 2] - expected_th), 1.0, atol=1e-12)
    assert np.all((got[:, 2] >= -math.pi) & (got[:, 2] < math.pi))


@pytest.mark.parametrize("plant", PLANTS)
def test_straight_line(plant: str) -> None:
    x0 = np.array([1.0, -2.0, 0.7])
    out = dynamics(x0, np.array([0.8, 0.0]), 0.5, plant)
    np.testing.assert_allclose(
        out, [1.0 + 0.4 * math.cos(0.7), -2.0 + 0.4 * math.sin(0.7), 0.7], atol=1e-15
    )


@pytest.mark.parametrize("plant", PLANTS)
def test_pure_rotation(plant: str) -> None:
    out = dynamics(np.array([0.3, 0.4, 3.0]), np.array([0.0, -1.0]), 0.5, plant)
    np.testing.assert_allclose(out, [0.3, 0.4, 2.5], atol=1e-15)  # θ is integrated, not wrapped


def test_exact_plant_follows_the_circular_arc() -> None:
    """Constant (v, ω): the exact discretisation lands on the continuous-time circle."""
    v, w, dt, steps = 0.7, 0.9, 0.5, 17
    state = np.array([0.5, -0.2, 0.3])
    x0 = state.copy()
    for _ in range(steps):
        state = dynamics(state, np.array([v, w]), dt, "exact")
    t = steps * dt
    radius = v / w
    expected = [
        x0[0] + radius * (math.sin(x0[2] + w * t) - math.sin(x0[2])),
        x0[1] - radius * (math.cos(x0[2] + w * t) - math.cos(x0[2])),
        x0[2] + w * t,
    ]
    np.testing.assert_allclose(state, expected, atol=1e-12)


def test_omega_to_zero_is_continuous() -> None:
    x0 = np.array([0.0, 0.0, 0.4])
    straight = dynamics(x0, np.array([1.0, 0.0]), 0.5, "exact")
    for w in (1e-3, 1e-5, 1e-8, -1e-8):
        near = dynamics(x0, np.array([1.0, w]), 0.5, "exact")
        assert np.max(np.abs(near - straight)) < 0.6 * abs(w)


def test_sinc_is_the_unnormalised_sinc_and_smooth() -> None:
    x = np.array([0.0, 1e-9, 1e-5, 1e-4, 0.5, 2.0, math.pi])
    expected = np.array([1.0] + [math.sin(v) / v for v in x[1:]])
    np.testing.assert_allclose(sinc(x), expected, rtol=1e-15, atol=1e-16)
    assert not np.allclose(sinc(np.array([0.5])), np.sinc(0.5))
    xt = torch.tensor([0.0, 1e-6, 0.3], dtype=torch.float64, requires_grad=True)
    sinc(xt).sum().backward()
    assert xt.grad is not None and torch.isfinite(xt.grad).all()
    np.testing.assert_allclose(xt.grad.numpy()[:2], [0.0, -1e-6 / 3], atol=1e-12)
    xs = casadi.SX.sym("x")
    grad = casadi.Function("g", [xs], [casadi.jacobian(sinc(xs), xs)])
    assert float(grad(0.0)) == 0.0


def test_wrap_angle() -> None:
    a = np.array([0.0, math.pi, -math.pi, 3 * math.pi, -3 * math.pi, 2 * math.pi, 7.0, -7.0, 1e3])
    w = wrap_angle(a)
    assert np.all((w >= -math.pi) & (w < math.pi))
    np.testing.assert_allclose(np.cos(w - a), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.sin(w - a), 0.0, atol=1e-12)
    assert w[1] == pytest.approx(-math.pi) and w[2] == pytest.approx(-math.pi)
    np.testing.assert_allclose(wrap_angle(torch.from_numpy(a)).numpy(), w, atol=1e-15)


def test_shape_errors_are_clear() -> None:
    with pytest.raises(ValueError, match="last axis of size 2"):
        dynamics(np.zeros(3), np.zeros(3), 0.5, "exact")
    with pytest.raises(ValueError, match="plant"):
        dynamics(np.zeros(3), np.zeros(2), 0.5, "rk4")
