"""The synthetic dataset's command-line options, shared by the scripts that generate one
(``bench/*.py``, ``tools/compare_lifting.py``): one definition of names, types and help."""

from __future__ import annotations

import argparse

SMOKE_HELP = "tiny sizes: the script runs end to end (CI), no timing worth reading"


def add_synthetic_args(parser: argparse.ArgumentParser, *, frames: int, scenes: int, width: int, height: int,
                       seed: int = 0) -> None:
    """``--frames --scenes --width --height --seed`` of a generated dataset, with these defaults."""
    parser.add_argument("--frames", type=int, default=frames, help="synthetic frames")
    parser.add_argument("--scenes", type=int, default=scenes, help="synthetic scenes")
    parser.add_argument("--width", type=int, default=width, help="camera image width (px)")
    parser.add_argument("--height", type=int, default=height, help="camera image height (px)")
    parser.add_argument("--seed", type=int, default=seed, help="generator seed")


def add_smoke_arg(parser: argparse.ArgumentParser) -> None:
    """``--smoke``: the tiny end-to-end mode CI runs every bench script in."""
    parser.add_argument("--smoke", action="store_true", help=SMOKE_HELP)
