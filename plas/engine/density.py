"""Settings that follow the number of points per image (``EngineConfig.density: auto``).

The paper (Raine et al. 2022, the lambda figure) finds the best weight of the conflict loss
grows with the number of points: below 1 for a few points, 10 or more at 300 on its scale. Here
the members' weights (1140-1590, calibrated at 300 points) are multiplied by a factor read off
the schedule below, interpolated linearly in log(points) between its anchors and held flat
outside them. The factors were chosen by photo-level cross-validation on the EilatMixx tiles
(``bench/stage_one_cv.py``; tiles of one photo never on both sides, five point draws per count).
``density: fixed`` keeps factor 1 at every count. Only the conflict weight moves: the members
keep their own bandwidths, so the three members stay three distinct configurations.

    points per image   10     25     50     100    300
    conflict factor    0.01   0.01   0.01   1      1
"""

from __future__ import annotations

import math

# (points per image, factor on every member's conflict weight); factors never decrease.
CONFLICT_SCHEDULE: tuple[tuple[int, float], ...] = (
    (10, 0.01),
    (25, 0.01),
    (50, 0.01),
    (100, 1.0),
    (300, 1.0),
)


def conflict_scale(points: int, density: str = "auto") -> float:
    """The factor on the members' conflict weights for an image with ``points`` point labels."""
    if density == "fixed":
        return 1.0
    anchors = CONFLICT_SCHEDULE
    if points <= anchors[0][0]:
        return anchors[0][1]
    for (low, low_factor), (high, high_factor) in zip(anchors, anchors[1:]):
        if points <= high:
            position = (math.log(points) - math.log(low)) / (math.log(high) - math.log(low))
            # Interpolate the factor's logarithm too: the anchors span two decades.
            return math.exp(
                math.log(low_factor) + position * (math.log(high_factor) - math.log(low_factor))
            )
    return anchors[-1][1]
