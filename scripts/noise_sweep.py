"""Robustness to the noise level: mean stage cost and colliding seeds against a noise scale.

Runs :func:`torchctrl.robustness.noise_sweeps` (the same seeds for every policy and scale:
seed b's noise at scale s is s·w^(b)) for the baseline and the given policy files on each
scenario, writes one figure per scenario, and prints one JSON object (the sweeps, with the
provenance). ``torchctrl pipeline`` runs the same sweep in its evaluation stage; this script
runs it on files that already exist::

    python scripts/noise_sweep.py --scenario seed course2025 --seeds 100 --figures docs \
        checkpoints/gpi.pt checkpoints/mlp_distilled.pt checkpoints/mlp.pt
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from torchctrl.io import provenance
from torchctrl.robustness import DEFAULT_SCALES, noise_sweeps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="*", help="policy files (the baseline is always added)")
    parser.add_argument("--scenario", nargs="+", default=["seed"], help="presets or files")
    parser.add_argument("--seeds", type=int, default=100, help="noise seeds 0 … N − 1")
    parser.add_argument("--scales", type=float, nargs="+", default=list(DEFAULT_SCALES))
    parser.add_argument("--figures", type=Path, default=None, help="directory for the PNGs")
    args = parser.parse_args()
    policies = {"baseline": "baseline", **{Path(f).stem: f for f in args.files}}
    sweeps = noise_sweeps(policies, args.scenario, range(args.seeds), args.figures, args.scales)
    print(json.dumps({"sweeps": sweeps, "provenance": provenance()}, indent=2))


if __name__ == "__main__":
    main()
