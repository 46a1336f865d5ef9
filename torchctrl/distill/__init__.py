"""Distillation of the CEC into a small MLP policy (behaviour cloning + DAgger): configuration
(:mod:`~.config`), robot-frame scene features (:mod:`~.features`), the exported network
(:mod:`~.network`), demonstrations and DAgger data (:mod:`~.data`), training (:mod:`~.train`),
the library call behind ``torchctrl distill`` (:mod:`~.run`) and fine-tuning (:mod:`~.finetune`).
"""
