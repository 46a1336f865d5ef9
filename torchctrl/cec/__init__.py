"""Receding-horizon certainty-equivalent control (CEC) in CasADi, and demonstrations from it:
:class:`CECConfig`, :class:`CECController` (one robot: ``solve(state[3], k) -> CECSolution``),
:class:`CECPolicy` (batched), :class:`CECNLP` and :mod:`torchctrl.cec.demos`."""

from torchctrl.cec.config import CECConfig, noise_spread
from torchctrl.cec.controller import STATUSES, CECController, CECPolicy, CECSolution
from torchctrl.cec.nlp import CECNLP

__all__ = ["CECConfig", "noise_spread", "CECController", "CECPolicy", "CECSolution", "CECNLP"]
__all__ += ["STATUSES"]
