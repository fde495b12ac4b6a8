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
- :mod:`plas.engine.auto.record`: what was chosen (:class:`AutoChoice`)

This package exports the plain-data parts only. The choice and the held-out propagation need
torch, so they are imported from their modules: a flow process that only holds, caches and
reports an :class:`AutoChoice` never loads torch.
"""

from plas.engine.auto.candidates import Candidate, Score, candidates_of
from plas.engine.auto.estimate import (
    DENSITY_EXPONENT,
    Estimate,
    clustered_standard_error,
    correct_per_image,
    estimate_accuracy,
)
from plas.engine.auto.record import AutoChoice

__all__ = [
    "DENSITY_EXPONENT",
    "AutoChoice",
    "Candidate",
    "Estimate",
    "Score",
    "candidates_of",
    "clustered_standard_error",
    "correct_per_image",
    "estimate_accuracy",
]
