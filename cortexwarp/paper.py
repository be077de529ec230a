"""The paper's experiments as data: the six runs, where their scenes are, and the far-field measure.

Shared by ``cortexwarp reproduce`` (one run per scene, :mod:`cortexwarp.reproduce`) and
``reproduce --seeds`` (each scene over phantom seeds, :mod:`cortexwarp.ensemble`), so that
neither imports the other.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .errors import CortexwarpError

__all__ = ["FAR_FROM_PATCH", "RUNS", "correlation", "scene_dir"]

RUNS = ("skull-m0.002", "noskull-m0.002", "skull-m0.004", "noskull-m0.004", "skull-perturbed", "noskull-perturbed")
"""Run names, each ``scenes/paper/<name>.toml``."""

FAR_FROM_PATCH = 3.0
"""Hypothesis 3 compares H maps at vertices farther than this many patch radii from the patch."""


def scene_dir() -> Path:
    """The paper's scenes: ``scenes/paper/``, installed with the package (``cortexwarp/scenes``)
    or beside it in a source checkout."""
    here = Path(__file__).resolve().parent
    for folder in (here / "scenes" / "paper", here.parent / "scenes" / "paper"):
        if folder.is_dir():
            return folder
    raise CortexwarpError(f"the paper's scenes are missing: neither {here / 'scenes' / 'paper'} nor {here.parent / 'scenes' / 'paper'} exists")


def correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Pearson correlation of two per-vertex maps over the vertices where both are finite [1]."""
    keep = np.isfinite(a) & np.isfinite(b)
    a, b = a[keep] - a[keep].mean(), b[keep] - b[keep].mean()
    return float(a @ b / math.sqrt((a @ a) * (b @ b)))
