"""The seed report's CEC (``scripts/bench_cec.py``'s baseline): each call builds an ``Opti`` NLP in
error coordinates (U ∈ R^{2T}, E ∈ R^{3T}, hard bounds, ‖p_k − c_j‖ ≥ r_j + r_robot) and solves
it cold with IPOPT; a failure applies the last iterate's first control (clipped)."""

import time
from collections import Counter

import casadi as ca
import numpy as np
import torch

from torchctrl.model import error_dynamics, error_state, stage_cost
from torchctrl.scenario import Scenario


class ReportCEC:
    """``u[B, 2] = policy(state[B, 3], k[B])``, rebuilding and cold-solving the NLP per call."""

    def __init__(self, scenario: Scenario, horizon: int = 15, discount: float = 0.98) -> None:
        self.scenario, self.horizon, self.discount = scenario, horizon, discount
        self._ref = scenario.reference_table()
        self.counts: Counter[str] = Counter()
        self.solve_ms: list[float] = []

    def solve(self, state: np.ndarray, k: int) -> np.ndarray:
        """Build the NLP for (state, k), solve it cold with IPOPT, return u_0 [2]."""
        start = time.perf_counter()
        sc, T = self.scenario, self.horizon
        ref = self._ref[(k + np.arange(T + 1)) % sc.period_steps]
        opti = ca.Opti()
        U, E = opti.variable(2, T), opti.variable(3, T)
        e0 = ca.DM(np.asarray(error_state(np.asarray(state, float), ref[0])))
        errors = [e0] + [E[:, i] for i in range(T)]
        J = 0
        for i in range(T):
            J += self.discount**i * stage_cost(errors[i], U[:, i], sc.cost)
            r_now, r_next = ca.DM(ref[i]), ca.DM(ref[i + 1])
            nxt = error_dynamics(errors[i], U[:, i], r_now, r_next, sc.dt, "exact")
            opti.subject_to(E[:, i] == nxt)
            opti.subject_to(opti.bounded(sc.v_bounds[0], U[0, i], sc.v_bounds[1]))
            opti.subject_to(opti.bounded(sc.w_bounds[0], U[1, i], sc.w_bounds[1]))
            px, py = E[0, i] + ref[i + 1, 0], E[1, i] + ref[i + 1, 1]
            for obs in sc.obstacles:
                keep_out = obs.radius + sc.robot_radius
                opti.subject_to((px - obs.x) ** 2 + (py - obs.y) ** 2 >= keep_out**2)
        J += stage_cost(errors[T], ca.DM.zeros(2), sc.cost)
        opti.minimize(J)
        opti.solver("ipopt", {"print_time": False, "expand": True}, {"print_level": 0, "sb": "yes"})
        try:
            sol = opti.solve()
            u = np.asarray(sol.value(U[:, 0])).ravel()
            self.counts["ok"] += 1
        except RuntimeError:
            u = np.asarray(opti.debug.value(U[:, 0])).ravel()
            self.counts["failed"] += 1
        u = np.clip(np.nan_to_num(u), sc.control_low, sc.control_high)
        self.solve_ms.append((time.perf_counter() - start) * 1e3)
        return u

    def __call__(self, state: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        states = state.detach().to(torch.float64).numpy()
        out = np.stack([self.solve(s, int(kk)) for s, kk in zip(states, k.tolist(), strict=True)])
        return torch.from_numpy(out).to(torch.float32)
