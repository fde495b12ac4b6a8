"""The members' per-pixel vote: the most frequent class, "unlabelled" (255) only where every
member says so, and how many members agree with the winner."""

from __future__ import annotations

from typing import Literal

import numpy as np

from plas.labels import IGNORE


def vote(
    masks: np.ndarray, tie_break: Literal["last_member", "lowest_class"]
) -> tuple[np.ndarray, np.ndarray]:
    """Winner and agreement, both uint8 [...], from member masks uint8 [M, ...].

    Ties between classes with equally many votes (e.g. three different answers) go to the
    member configured last among the tied ones (``last_member``: the paper's single-classifier
    setting is the last member) or to the lowest class index (``lowest_class``, what the
    authors' argmax did silently). Agreement is 0 where the winner is unlabelled.
    """
    labelled = masks != IGNORE  # [M, ...]
    agree = ((masks[:, None] == masks[None, :]) & labelled[None, :]).sum(axis=1)  # [M, ...]
    agree = np.where(labelled, agree, 0)
    most = agree.max(axis=0)
    tied = (agree == most) & labelled
    if tie_break == "last_member":
        members = masks.shape[0]
        chosen = members - 1 - np.argmax(tied[::-1], axis=0)
        winner = np.take_along_axis(masks, chosen[None], axis=0)[0]
    else:
        winner = np.where(tied, masks, IGNORE).min(axis=0)
    winner = np.where(most > 0, winner, IGNORE).astype(np.uint8)
    return winner, most.astype(np.uint8)
