"""The superpixel grid: one shape per image size, used both to scale pixel x, y and to seed the
centres, so the two can never disagree (the authors' code hard-codes 12x8 for the scaling of
every non-square image while seeding from its own sqrt rule)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Grid:
    """``rows x cols`` superpixel cells over an ``height x width`` image."""

    height: int
    width: int
    rows: int
    cols: int

    @property
    def num_cells(self) -> int:
        return self.rows * self.cols

    @property
    def x_scale(self) -> float:
        """Pixel column -> X feature: one unit per superpixel width."""
        return self.cols / self.width

    @property
    def y_scale(self) -> float:
        return self.rows / self.height

    def row_bands(self, device: torch.device | str = "cpu") -> torch.Tensor:
        """Cell row of every pixel row, int64 [H]."""
        return torch.arange(self.height, device=device) * self.rows // self.height

    def col_bands(self, device: torch.device | str = "cpu") -> torch.Tensor:
        """Cell column of every pixel column, int64 [W]."""
        return torch.arange(self.width, device=device) * self.cols // self.width

    def cell_of_pixels(self, device: torch.device | str = "cpu") -> torch.Tensor:
        """Row-major cell index of every pixel, int64 [H * W]; every cell holds >= 1 pixel."""
        rows, cols = self.row_bands(device), self.col_bands(device)
        return (rows[:, None] * self.cols + cols[None, :]).reshape(-1)


def grid_for(height: int, width: int, num_superpixels: int) -> Grid:
    """Grid following the aspect ratio: cols = floor(sqrt(K W / H)), rows = floor(sqrt(K H / W)).

    Each side is at least 1 and at most the image side, so a tiny image gets fewer centres than
    K (one per pixel at most) rather than empty cells. 3:2 gives 12x8, square 10x10, 4:3 11x8.
    """
    if height < 1 or width < 1:
        raise ValueError(f"image must have at least one pixel, got {height}x{width}")
    cols = math.floor(math.sqrt(num_superpixels * width / height))
    rows = math.floor(math.sqrt(num_superpixels * height / width))
    return Grid(height, width, rows=min(max(rows, 1), height), cols=min(max(cols, 1), width))
