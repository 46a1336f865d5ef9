"""Receding-horizon certainty-equivalent control (CEC) in CasADi, and demonstrations from it.

:class:`CECConfig` (the NLP and solver settings; :func:`noise_spread`, its back-off model),
:class:`CECController` (one robot: ``solve(state[3], k) -> CECSolution``), :class:`CECPolicy`
(the batched policy ``u[B, 2] = policy(state[B, 3] float32, k[B] int64)``), :class:`CECNLP` (the
parametric NLP, built once) and :mod:`torchctrl.cec.demos` (demonstration datasets).
"""

from torchctrl.cec.config import CECConfig, noise_spread
from torchctrl.cec.controller import STATUSES, CECController, CECPolicy, CECSolution
from torchctrl.cec.nlp import CECNLP

__all__ = ["CECConfig", "noise_spread", "CECController", "CECPolicy", "CECSolution", "CECNLP"]
__all__ += ["STATUSES"]
