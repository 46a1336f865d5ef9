"""Receding-horizon certainty-equivalent control (CEC) in CasADi, and demonstrations from it.

Public API:

* :class:`CECConfig` — the NLP and solver settings (horizon, discount, collision risk, solver,
  ...); :func:`noise_spread` — σ_k of the noise accumulated k steps ahead (its back-off model).
* :class:`CECController` — one robot's controller: ``solve(state[3], k, warm_start="previous")
  -> CECSolution`` (control, plan, status, solve time, ...), ``reset()``, ``counts``.
* :class:`CECPolicy` — the batched policy ``u[B, 2] = policy(state[B, 3] float32, k[B] int64)``
  (one controller per batch row) for :func:`torchctrl.sim.simulate` and the evaluators.
* :class:`CECNLP` — the parametric NLP itself (built once; parameters = state + reference window).
* :mod:`torchctrl.cec.demos` — demonstration datasets (``generate_demos``, ``load_demos``).
"""

from torchctrl.cec.config import CECConfig, noise_spread
from torchctrl.cec.controller import STATUSES, CECController, CECPolicy, CECSolution
from torchctrl.cec.nlp import CECNLP

__all__ = [
    "CECConfig",
    "noise_spread",
    "CECController",
    "CECPolicy",
    "CECSolution",
    "CECNLP",
    "STATUSES",
]
