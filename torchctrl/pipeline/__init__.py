"""``torchctrl pipeline``: the stages (:mod:`.run`), the configuration and where the outputs
go (:mod:`.config`), the up-to-date logic (:mod:`.stages`) and the report (:mod:`.report`)."""

from torchctrl.pipeline.config import OutputDirs, PipelineConfig, output_dirs
from torchctrl.pipeline.run import run_pipeline

__all__ = ["PipelineConfig", "OutputDirs", "output_dirs", "run_pipeline"]
