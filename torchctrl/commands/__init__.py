"""Subcommands of the ``torchctrl`` CLI (one module each, see :mod:`torchctrl.cli`)."""
