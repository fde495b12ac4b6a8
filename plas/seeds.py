"""Per-item random seeds: one rule everywhere, from a run's seed and the item's identity.

An item's draws must not depend on its neighbours, its position in a batch or the order of a
folder listing, so every per-image generator (the engine's pixel draws, points sampled from
dense masks) is seeded from what the image *is*: its content hash (image id) or its pixels.
"""

from __future__ import annotations

from typing import Any

from plas.cache_keys import stable_hash


def derive_seed(seed: int, identity: Any) -> int:
    """A 63-bit seed from ``seed`` and ``identity`` (a str, bytes or a pixel array)."""
    return int(stable_hash(seed, identity)[:16], 16) >> 1
