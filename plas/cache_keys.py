"""The one way to hash values into stable digests and cache keys.

Every cached step (mask, shard, training, evaluation, prediction) keys its result with
:func:`cache_key`, which always includes :func:`plas.version.code_version`, so changed code is a
cache miss without anyone bumping a number.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

import numpy as np
from pydantic import BaseModel

from plas.version import code_version


def _encode(part: Any) -> bytes:
    if isinstance(part, bytes):
        return part
    if isinstance(part, str):
        return part.encode()
    if isinstance(part, BaseModel):
        return part.model_dump_json().encode()
    if isinstance(part, np.ndarray):
        array = np.ascontiguousarray(part)
        return f"{array.dtype.str}{array.shape}".encode() + array.tobytes()
    return json.dumps(part, sort_keys=True, default=str).encode()


def stable_hash(*parts: Any) -> str:
    """SHA-256 hex digest of ``parts`` (strings, bytes, arrays, pydantic models, JSON values).

    Each part is length-prefixed, so ``("ab", "c")`` and ``("a", "bc")`` differ."""
    digest = hashlib.sha256()
    for part in parts:
        data = _encode(part)
        digest.update(len(data).to_bytes(8, "little"))
        digest.update(data)
    return digest.hexdigest()


def cache_key(kind: str, *parts: Any) -> str:
    """``plas-<kind>-<digest>`` of the code version and ``parts``."""
    return f"plas-{kind}-{stable_hash(code_version(), *parts)}"
