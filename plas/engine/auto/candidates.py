"""The settings a survey may choose (unlabelled rule x conflict factor) and a setting's held-out
score, which the choice (:mod:`plas.engine.auto.choice`) and the estimate
(:mod:`plas.engine.auto.estimate`) both read."""

from __future__ import annotations

from dataclasses import dataclass

from plas.config import AutoConfig, MemberConfig, PropagationConfig


@dataclass(frozen=True)
class Candidate:
    """One setting a survey may choose: an unlabelled rule and a factor on the conflict weights."""

    rule: str
    conflict_factor: float

    def apply(self, config: PropagationConfig) -> PropagationConfig:
        """``config`` with this setting: the rule, and every member's conflict weight times the
        factor at every density (``density: fixed``), since that is what was measured."""
        engine = config.engine.model_copy(update={"unlabelled_rule": self.rule, "density": "fixed"})
        members, single = (
            tuple(_scaled(m, self.conflict_factor) for m in config.members),
            _scaled(config.single, self.conflict_factor),
        )
        return config.model_copy(update={"engine": engine, "members": members, "single": single})


def _scaled(member: MemberConfig, factor: float) -> MemberConfig:
    return member.model_copy(update={"conflict_weight": member.conflict_weight * factor})


def candidates_of(auto: AutoConfig, *, survey: bool) -> list[Candidate]:
    """Every rule x conflict factor of ``auto``, in its order (which
    :func:`plas.engine.auto.choice.pick` breaks ties by), without the ``survey`` rule unless its
    classifiers could be fitted (``survey``): one list for auto and for
    ``bench/auto_estimate.py``, which records what auto would score."""
    return [
        Candidate(rule, factor)
        for rule in auto.rules
        for factor in auto.conflict_factors
        if rule != "survey" or survey
    ]


@dataclass(frozen=True)
class Score:
    """A candidate's held-out point accuracy and mean class recall (fractions), and its lead in
    accuracy over the default setting with the lead's standard error (paired on the same points,
    images as clusters: :func:`plas.engine.auto.estimate.clustered_standard_error`)."""

    candidate: Candidate
    accuracy: float
    class_recall: float
    lead: float = 0.0
    lead_se: float = 0.0
