"""``torchctrl pipeline``: from nothing to trained, exported and evaluated policies.

See :mod:`torchctrl.pipeline.run` for the stages, :mod:`torchctrl.pipeline.config` for the
configuration and where the outputs go, and :mod:`torchctrl.pipeline.stages` for the
up-to-date logic.
"""

from torchctrl.pipeline.config import OutputDirs, PipelineConfig, output_dirs
from torchctrl.pipeline.run import run_pipeline

__all__ = ["PipelineConfig", "OutputDirs", "output_dirs", "run_pipeline"]
