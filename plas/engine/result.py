"""What :func:`plas.propagate` returns for one image."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class PropagationResult:
    """``mask`` uint8 [H, W] (class index, 255 = unlabelled); ``agreement`` uint8 [H, W] (how
    many members voted for the winning class, 0 where unlabelled); ``segments`` int32 [M, H, W]
    (each member's superpixel ids); ``timings`` seconds per phase (a batch's time is shared
    equally among its images)."""

    mask: np.ndarray
    agreement: np.ndarray
    segments: np.ndarray
    timings: dict[str, float] = field(default_factory=dict)
