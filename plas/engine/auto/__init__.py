"""``unlabelled_rule: auto``: a survey picks its own settings from its own points.

No single setting serves every survey (on EilatMixx the cross-validation picked ``similarity``,
on the Moorea export ``survey`` gained most), and every survey has points of its own to choose
with. Only the points given to it are read: never a dense mask, never another survey.

- :mod:`plas.engine.auto.candidates`: the settings a survey may choose, and a setting's score
- :mod:`plas.engine.auto.held_out`: the held-out propagation the choice and the estimate share
  (folds of each image's points, one propagation per fold and factor that every rule
  re-labels, the ``survey`` candidate's classifiers)
- :mod:`plas.engine.auto.choice`: :func:`choose_settings`, the margin rule (:func:`pick`) and
  its leave-one-image-out form (:func:`nested_choices`)
- :mod:`plas.engine.auto.estimate`: the accuracy the survey's masks can expect
  (:class:`Estimate`), and its standard errors with images as clusters
"""

from plas.engine.auto.candidates import Candidate, Score, candidates_of
from plas.engine.auto.choice import AutoChoice, choose_settings, nested_choices, pick, sample_order
from plas.engine.auto.estimate import (
    DENSITY_EXPONENT,
    Estimate,
    clustered_standard_error,
    correct_per_image,
    estimate_accuracy,
)
from plas.engine.auto.held_out import (
    candidate_masks,
    full_resolution_features,
    hold_out_groups,
    mean_given,
    out_of_fold,
    point_ranks,
    split_classifiers,
)

__all__ = [
    "DENSITY_EXPONENT",
    "AutoChoice",
    "Candidate",
    "Estimate",
    "Score",
    "candidate_masks",
    "candidates_of",
    "choose_settings",
    "clustered_standard_error",
    "correct_per_image",
    "estimate_accuracy",
    "full_resolution_features",
    "hold_out_groups",
    "mean_given",
    "nested_choices",
    "out_of_fold",
    "pick",
    "point_ranks",
    "sample_order",
    "split_classifiers",
]
