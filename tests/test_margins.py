"""Tests of the CEC's chance-constrained back-off: the noise model, its margins, the teacher's."""

from __future__ import annotations

import math
from statistics import NormalDist

import numpy as np
import pytest
import torch

from torchctrl.cec import CECNLP, CECConfig, noise_spread
from torchctrl.distill.config import DistillConfig
from torchctrl.model import dynamics
from torchctrl.robustness import scaled
from torchctrl.scenario import ConfigError, Scenario, preset


def open_loop_errors(
    scenario: Scenario, x0: np.ndarray, controls: np.ndarray, draws: int, seed: int = 0
) -> np.ndarray:
    """[draws, n, 2] position error of the noisy plant against its noise-free rollout under the
    same controls [n, 2] (the simulator's model and noise)."""
    gen = torch.Generator().manual_seed(seed)
    std = torch.tensor(scenario.noise_std, dtype=torch.float64)
    u = torch.tensor(controls, dtype=torch.float64)
    clean = torch.tensor(x0, dtype=torch.float64)
    noisy = clean.expand(draws, 3).clone()
    errors = []
    for j in range(u.shape[0]):
        clean = dynamics(clean, u[j], scenario.dt, scenario.plant)
        w = torch.randn(draws, 3, generator=gen, dtype=torch.float64) * std
        noisy = dynamics(noisy, u[j].expand(draws, 2), scenario.dt, scenario.plant) + w
        errors.append((noisy - clean)[:, :2])
    return torch.stack(errors, dim=1).numpy()


def test_noise_spread_is_the_formula() -> None:
    sc = preset("seed")
    sp, sth, lever = 0.04, 0.004, 1.0 * 0.5
    for k in range(6):
        heading = sum((lever * (k - j)) ** 2 for j in range(1, k + 1)) * sth**2
        assert noise_spread(sc, k) == pytest.approx(math.sqrt(k * sp**2 + heading), rel=1e-12)
    anisotropic = sc.replace(noise_std=(0.01, 0.05, 0.0))
    assert noise_spread(anisotropic, 3) == pytest.approx(0.05 * math.sqrt(3))


@pytest.mark.parametrize("plant", ["exact", "euler"])
def test_noise_spread_bounds_the_simulated_open_loop_error(plant: str) -> None:
    # heading noise large enough that its lateral part matters; straight at top speed (where
    # the bound is tight) and turning at low speed (where it is loose)
    sc = preset("seed").replace(noise_std=(0.03, 0.02, 0.05), plant=plant)
    n, draws = 8, 40_000
    for controls, tight in (
        (np.tile([1.0, 0.0], (n, 1)), True),
        (np.tile([0.3, 0.8], (n, 1)), False),
    ):
        err = open_loop_errors(sc, np.array([0.2, -0.4, 0.7]), controls, draws)
        for k in range(1, n + 1):
            bound = noise_spread(sc, k)
            cov = np.cov(err[:, k - 1].T)
            worst = math.sqrt(np.linalg.eigvalsh(cov).max())  # std along the worst normal
            assert worst <= bound * 1.02, (k, worst, bound)
            if tight:
                assert worst >= bound * 0.9, (k, worst, bound)


def test_back_off_keeps_the_realised_collision_frequency_below_the_risk() -> None:
    # a plan state exactly on stage k's back-off circle of a disc; the realised state is the
    # plant's noisy open-loop rollout: it enters the disc with frequency ≤ ε
    sc = preset("seed").replace(noise_std=(0.05, 0.05, 0.02))
    eps, n, draws = 0.02, 6, 200_000
    cfg = CECConfig(collision_risk=eps, horizon=n, risk_horizon=n)
    margins = cfg.margins(sc)
    controls = np.tile([1.0, 0.0], (n, 1))
    x0 = np.array([0.0, 0.0, 0.0])
    err = open_loop_errors(sc, x0, controls, draws, seed=1)
    keep_out = 0.5 + sc.robot_radius
    for k in range(1, n + 1):
        # the disc sits to the left of the planned x_k, its edge z_{1−ε}·σ_k away
        planned = np.array([k * 1.0 * sc.dt, 0.0])  # x_k at v = 1 m/s straight ahead
        centre = planned + np.array([0.0, keep_out + margins[k - 1]])
        hits = np.linalg.norm(planned + err[:, k - 1] - centre, axis=1) < keep_out
        freq, se = hits.mean(), math.sqrt(eps * (1 - eps) / draws)
        assert freq <= eps + 3 * se, (k, freq)
        assert freq >= 0.3 * eps, (k, freq)  # the bound is not vacuous


def test_margins_are_the_quantile_of_the_spread_up_to_the_risk_horizon() -> None:
    sc = preset("seed")
    cfg = CECConfig(collision_risk=1e-3, risk_horizon=3, horizon=7)
    z = NormalDist().inv_cdf(1 - 1e-3)
    expected = [z * noise_spread(sc, min(k, 3)) for k in range(1, 8)]
    assert cfg.margins(sc) == pytest.approx(expected, rel=1e-12)
    assert len(cfg.margins(sc)) == cfg.horizon


def test_margins_grow_strictly_with_the_noise_and_with_a_stricter_risk() -> None:
    base, cfg = preset("seed"), CECConfig()
    previous = None
    for factor in (0.25, 0.5, 1.0, 1.5, 2.0, 4.0):
        margins = np.array(cfg.margins(scaled(base, factor)))
        assert np.all(np.diff(margins) >= 0)  # never shrinking along the horizon
        if previous is not None:
            assert np.all(margins > previous)
        previous = margins
    twice = np.array(cfg.margins(scaled(base, 2.0)))
    np.testing.assert_allclose(twice, 2 * np.array(cfg.margins(base)), rtol=1e-12)
    stricter = np.array(CECConfig(collision_risk=cfg.collision_risk / 10).margins(base))
    assert np.all(stricter > np.array(cfg.margins(base)))
    assert CECConfig().margins(base.replace(noise_std=(0.0, 0.0, 0.0))) == [0.0] * cfg.horizon


def test_contact_tier_is_the_same_model_at_the_looser_risk() -> None:
    base = preset("seed")
    cfg = CECConfig(contact_risk=0.05)
    z_c = NormalDist().inv_cdf(0.95)
    for factor in (0.5, 1.0, 2.0):
        sc = scaled(base, factor)
        contact = np.array(cfg.contact_margins(sc))
        expected = [z_c * noise_spread(sc, min(k, cfg.risk_steps(sc))) for k in range(1, 16)]
        np.testing.assert_allclose(contact, expected, rtol=1e-12)
        assert np.all(contact < np.array(cfg.margins(sc)))  # inside the back-off
        nlp = CECNLP(sc, cfg)
        np.testing.assert_allclose(nlp.contact_stages, 0.8 + np.tile(contact[:, None], 2))
    with pytest.raises(ConfigError, match="^contact_risk:"):
        CECConfig(collision_risk=1e-3, contact_risk=1e-4)  # tighter than the back-off


def test_default_scenario_keeps_the_back_off_its_checkpoints_were_made_with() -> None:
    # the shipped controllers were built with 0.17·√k m capped at 0.35 m: the stages the
    # noise reaches first keep it; the later ones grow on until the robot can turn round
    margins = np.array(CECConfig().margins(preset("seed")))
    k = np.arange(1, len(margins) + 1)
    np.testing.assert_allclose(margins[:4], np.minimum(0.17 * np.sqrt(k), 0.35)[:4], atol=0.005)


def test_risk_horizon_is_derived_from_the_turn_rate_unless_given() -> None:
    sc = preset("seed")  # π / (1 rad/s · 0.5 s) = 6.28 steps to turn round
    assert CECConfig().risk_steps(sc) == 6
    assert CECConfig().risk_steps(sc.replace(w_bounds=(-2.0, 2.0))) == 3
    assert CECConfig().risk_steps(sc.replace(w_bounds=(-0.5, 0.5))) == 12
    assert CECConfig(risk_horizon=2).risk_steps(sc) == 2
    margins = CECConfig().margins(sc)
    assert margins[5] > margins[4] and margins[5:] == [margins[5]] * (len(margins) - 5)


def test_teacher_is_the_default_cec_at_its_stricter_risk_and_every_guided_solve() -> None:
    sc = preset("seed")
    distill = DistillConfig()
    teacher = distill.teacher()
    assert isinstance(teacher, CECConfig)
    assert teacher.collision_risk == distill.teacher_collision_risk
    expected = CECConfig(collision_risk=distill.teacher_collision_risk, guide_stride=1)
    assert teacher == expected and distill.teacher_guide_stride == 1
    for factor in (0.5, 1.0, 2.0):
        s = scaled(sc, factor)
        assert np.all(np.array(teacher.margins(s)) > np.array(CECConfig().margins(s)))
    assert (
        DistillConfig(teacher_collision_risk=1e-3).teacher().margins(sc)[0]
        > DistillConfig(teacher_collision_risk=1e-2).teacher().margins(sc)[0]
    )


@pytest.mark.slow
@pytest.mark.parametrize("which", ["twice_the_noise", "random"])
def test_closed_loop_collision_frequency_stays_below_the_design_risk(which: str) -> None:
    from torchctrl.cec import CECPolicy
    from torchctrl.random_scenario import random_scenario
    from torchctrl.sim import simulate

    sc = scaled(preset("seed"), 2.0) if which == "twice_the_noise" else random_scenario(2, 3)
    cfg = CECConfig()
    rollout = simulate(sc, CECPolicy(sc, cfg, record=False), seeds=range(20))
    collided = rollout.collisions[:, 1:]
    assert not bool(collided.any(dim=1).any())  # no colliding seed
    assert float(collided.double().mean()) < cfg.collision_risk
