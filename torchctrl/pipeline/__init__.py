"""``torchctrl pipeline``: from nothing to trained, exported and evaluated policies.

See :mod:`torchctrl.pipeline.run` for the stages and :mod:`torchctrl.pipeline.stages` for
the up-to-date logic.
"""

from torchctrl.pipeline.run import PipelineConfig, run_pipeline

__all__ = ["PipelineConfig", "run_pipeline"]
