"""Receding-horizon certainty-equivalent control (CEC) in CasADi: ``CECController.solve(state[3],
k) -> CECSolution`` per robot, :class:`CECPolicy` batched, demonstrations in :mod:`.demos`."""

from torchctrl.cec.config import CECConfig, noise_spread
from torchctrl.cec.controller import STATUSES, CECController, CECPolicy, CECSolution
from torchctrl.cec.nlp import CECNLP

__all__ = ["CECConfig", "noise_spread", "CECController", "CECPolicy", "CECSolution", "CECNLP"]
__all__ += ["STATUSES"]
