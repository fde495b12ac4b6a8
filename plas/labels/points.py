"""Sparse point labels of one image, as arrays the engine can index directly."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class Points:
    """Point labels of one image: 0-based pixel ``rows``, ``cols`` and ``classes`` (class index
    into the label set), each ``int32 [P]``."""

    rows: np.ndarray
    cols: np.ndarray
    classes: np.ndarray

    def __post_init__(self) -> None:
        arrays = [np.asarray(a) for a in (self.rows, self.cols, self.classes)]
        for name, array in zip(("rows", "cols", "classes"), arrays):
            if array.ndim != 1:
                raise ValueError(f"Points.{name} must be one-dimensional, got shape {array.shape}")
            if array.size and not np.issubdtype(array.dtype, np.integer):
                if not np.all(np.equal(np.mod(array, 1), 0)):
                    raise ValueError(f"Points.{name} must hold whole numbers")
        if len({a.shape[0] for a in arrays}) != 1:
            raise ValueError(
                "Points.rows, cols and classes must have one length, got "
                f"{[a.shape[0] for a in arrays]}"
            )
        for name, array in zip(("rows", "cols", "classes"), arrays):
            object.__setattr__(self, name, array.astype(np.int32, copy=False))

    def __len__(self) -> int:
        return int(self.rows.shape[0])

    @classmethod
    def empty(cls) -> Points:
        none = np.zeros(0, np.int32)
        return cls(none, none, none)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Points):
            return NotImplemented
        return (
            np.array_equal(self.rows, other.rows)
            and np.array_equal(self.cols, other.cols)
            and np.array_equal(self.classes, other.classes)
        )

    __hash__ = None  # type: ignore[assignment]

    def resized(self, size: tuple[int, int], shape: tuple[int, int]) -> Points:
        """These points of an image of ``size`` (h, w) on the same image resized to ``shape``:
        each lands on the pixel whose area holds its pixel's centre."""
        rows = nearest_index(size[0], shape[0])[self.rows]
        cols = nearest_index(size[1], shape[1])[self.cols]
        return Points(rows, cols, self.classes)


def nearest_index(full: int, working: int) -> np.ndarray:
    """For each coordinate at size ``full``, the coordinate at size ``working`` whose pixel
    holds its centre: int64 [full]. The one rule for moving points and labels between sizes."""
    return np.minimum(((np.arange(full) + 0.5) * working / full).astype(np.int64), working - 1)
