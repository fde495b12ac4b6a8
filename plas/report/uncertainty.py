"""The ensemble agreement map as an uncertainty layer.

``agreement`` (from plas.propagate) counts the members that voted for each pixel's winning class:
``num_members`` means full agreement, fewer means the members disagree there, 0 means no member
gave a label.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pandas as pd


def disagreement(agreement: np.ndarray, num_members: int) -> np.ndarray:
    """Per-pixel disagreement in [0, 1]: 0 where every member agrees, 1 where none gave a label."""
    if num_members < 1:
        raise ValueError(f"num_members must be at least 1, got {num_members}")
    return 1.0 - np.clip(agreement.astype(np.float32), 0, num_members) / num_members  # [H, W]


def full_agreement_fraction(agreement: np.ndarray, num_members: int) -> float:
    """Fraction of the image's pixels on which all members agree."""
    return float((agreement >= num_members).mean())


def agreement_table(agreements: Mapping[str, np.ndarray], num_members: int) -> pd.DataFrame:
    """Per image: pixels, fraction with full agreement, mean disagreement, fraction unlabelled."""
    rows = [
        {
            "image": image,
            "pixels": int(agreement.size),
            "full_agreement_fraction": full_agreement_fraction(agreement, num_members),
            "mean_disagreement": float(disagreement(agreement, num_members).mean()),
            "unlabelled_fraction": float((agreement == 0).mean()),
        }
        for image, agreement in sorted(agreements.items())
    ]
    return pd.DataFrame(
        rows,
        columns=[
            "image",
            "pixels",
            "full_agreement_fraction",
            "mean_disagreement",
            "unlabelled_fraction",
        ],
    )
