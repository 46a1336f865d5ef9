"""torchctrl: stochastic optimal control of a differential-drive robot tracking a periodic
reference among obstacles, with batched PyTorch solvers, a CasADi CEC and policy distillation."""

__version__ = "0.1.0"

from torchctrl.scenario import ConfigError, Scenario, load_scenario, preset  # noqa: E402

__all__ = ["__version__", "ConfigError", "Scenario", "load_scenario", "preset"]
