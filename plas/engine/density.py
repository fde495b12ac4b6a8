"""Settings that follow the number of points per image (``EngineConfig.density: auto``).

The paper (Raine et al. 2022, the lambda figure) finds the best weight of the conflict loss
grows with the number of points: below 1 for a few points, 10 or more at 300 on its scale. Here
the members' weights (1140-1590, calibrated at 300 points) are multiplied by a factor read off
the schedule below, interpolated linearly in log(points) (and log factor) between its anchors
and held flat outside them. ``density: fixed`` keeps factor 1 at every count. Only the conflict
weight moves: the members keep their own bandwidths, so the three members stay three distinct
configurations at every density.

    points per image   10     25     300
    conflict factor    0.01   1      1

How it was chosen (``bench/stage_one_cv.py``, EilatMixx tiles at 690x460, three folds of whole
source photos, five point draws): at 10 points factor 0.01 against 1 gave 31.7 +- 0.6 against
31.6 +- 0.7 mIoU over all folds, two of the three folds chose 0.01, and the cross-validated
estimate of choosing it was 31.5 +- 0.6: no measurable gain either way, so the schedule follows
the paper's direction where the data does not object. From 25 points on, factor 1 (only 1 was
measured there).
"""

from __future__ import annotations

import math

# (points per image, factor on every member's conflict weight); factors never decrease.
CONFLICT_SCHEDULE: tuple[tuple[int, float], ...] = (
    (10, 0.01),
    (25, 1.0),
    (300, 1.0),
)


def conflict_scale(points: int, density: str = "auto") -> float:
    """The factor on the members' conflict weights for an image with ``points`` point labels."""
    if density == "fixed":
        return 1.0
    anchors = CONFLICT_SCHEDULE
    if points <= anchors[0][0]:
        return anchors[0][1]
    for (low, low_factor), (high, high_factor) in zip(anchors, anchors[1:], strict=False):
        if points <= high:
            position = (math.log(points) - math.log(low)) / (math.log(high) - math.log(low))
            # Interpolate the factor's logarithm too: the anchors span two decades.
            return math.exp(
                math.log(low_factor) + position * (math.log(high_factor) - math.log(low_factor))
            )
    return anchors[-1][1]
