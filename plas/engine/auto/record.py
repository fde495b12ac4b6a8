"""What a survey's ``auto`` step chose, as plain data: the flow process holds it, caches it and
writes it into mask attributes and the run summary without importing torch, which only the
step itself (:mod:`plas.engine.auto.choice`, on a worker) needs."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

from plas.engine.auto.candidates import Candidate, Score
from plas.engine.auto.estimate import Estimate


@dataclass(frozen=True)
class AutoChoice:
    """What :func:`~plas.engine.auto.choice.choose_settings` chose, the default it kept or
    replaced, every candidate's scores, and the estimate."""

    chosen: Candidate
    default: Candidate
    scores: tuple[Score, ...]
    estimate: Estimate
    image_ids: tuple[str, ...]
    held_out_points: int
    seconds: float

    def to_json(self) -> dict[str, Any]:
        """Plain JSON values, for mask attributes and the run summary."""
        return {
            "rule": self.chosen.rule,
            "conflict_factor": self.chosen.conflict_factor,
            "default_rule": self.default.rule,
            "default_conflict_factor": self.default.conflict_factor,
            "images": len(self.image_ids),
            "held_out_points": self.held_out_points,
            "seconds": round(self.seconds, 3),
            "estimate": asdict(self.estimate),
            "candidates": [
                {
                    "rule": s.candidate.rule,
                    "conflict_factor": s.candidate.conflict_factor,
                    "accuracy": s.accuracy,
                    "class_recall": s.class_recall,
                    "lead": s.lead,
                    "lead_se": s.lead_se,
                }
                for s in self.scores
            ],
        }


def describe(choice: Mapping[str, Any]) -> str:
    """One line for a person: what the survey chose (``AutoChoice.to_json``) and the accuracy
    its masks can expect."""
    estimate = choice["estimate"]
    return (
        f"auto chose {choice['rule']}, conflict factor {choice['conflict_factor']:g} "
        f"(default {choice['default_rule']}, {choice['default_conflict_factor']:g}) on "
        f"{choice['held_out_points']} held-out points of {choice['images']} images; "
        f"expected point accuracy {100 * estimate['accuracy']:.1f} % (standard error "
        f"{100 * estimate['accuracy_se']:.1f}), mean class recall "
        f"{100 * estimate['class_recall']:.1f} % at {estimate['points_per_image']:.1f} points "
        "per image"
    )
