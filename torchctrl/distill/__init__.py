"""Distillation of the CEC into a small MLP policy: :mod:`~.config`, :mod:`~.features`,
:mod:`~.network`, :mod:`~.data`, :mod:`~.train`, :mod:`~.run` and :mod:`~.finetune`."""
