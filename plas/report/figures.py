"""Figures for the benchmark and the ecologists' outputs (matplotlib's Agg canvas, no display).

Figures are built on ``matplotlib.figure.Figure`` directly rather than pyplot, so that no global
backend or figure registry is touched (safe in worker processes and threads).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from plas.labels.labelset import LabelSet
from plas.labels.points import Points
from plas.report.overlay import blend, colour_mask, draw_points, palette_for
from plas.report.uncertainty import disagreement


def _figure(width: float, height: float) -> Figure:
    figure = Figure(figsize=(width, height), dpi=100)
    FigureCanvasAgg(figure)
    return figure


def _save(figure: Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=figure.dpi, bbox_inches="tight")
    return path


def plot_miou_vs_points(table: pd.DataFrame, path: str | Path) -> Path:
    """mIoU (%) against points per image, one line per method (log-scaled x)."""
    figure = _figure(6.4, 4.2)
    axes = figure.add_subplot()
    for method, rows in table.groupby("method", sort=False):
        rows = rows.sort_values("points_per_image")
        axes.plot(rows["points_per_image"], 100 * rows["miou"], marker="o", label=str(method))
    axes.set_xscale("log")
    ticks = sorted(table["points_per_image"].unique())
    axes.set_xticks(ticks, [str(t) for t in ticks])
    axes.minorticks_off()
    axes.set_xlabel("points per image")
    axes.set_ylabel("mIoU (%)")
    axes.grid(alpha=0.3)
    axes.legend(fontsize="small")
    images = int(table["images"].max()) if len(table) else 0
    axes.set_title(f"mIoU against points per image ({images} images)")
    return _save(figure, path)


def plot_cover_by_survey(per_survey: pd.DataFrame, path: str | Path) -> Path:
    """Percent cover per class for each survey: bars from the masks, point estimates with their
    confidence interval as error bars."""
    surveys = list(dict.fromkeys(per_survey["survey"]))
    codes = list(dict.fromkeys(per_survey["code"]))
    figure = _figure(max(6.4, 0.5 * len(codes) * max(len(surveys), 1) + 2), 4.2)
    axes = figure.add_subplot()
    width = 0.8 / max(len(surveys), 1)
    x = np.arange(len(codes))
    for index, survey in enumerate(surveys):
        rows = per_survey[per_survey["survey"] == survey].set_index("code").reindex(codes)
        offset = x - 0.4 + width * (index + 0.5)
        axes.bar(
            offset, rows["mask_cover_percent"].fillna(0), width, label=f"{survey} (mask)", alpha=0.8
        )
        point = rows["point_cover_percent"].to_numpy(float)
        error = np.vstack(
            [
                point - rows["point_ci_low_percent"].to_numpy(float),
                rows["point_ci_high_percent"].to_numpy(float) - point,
            ]
        )
        if np.isfinite(point).any():
            axes.errorbar(
                offset,
                point,
                yerr=error,
                fmt="o",
                color="black",
                markersize=3,
                capsize=2,
                label=f"{survey} (points, CI)",
            )
    axes.set_xticks(x, codes, rotation=45, ha="right")
    axes.set_ylabel("cover (%)")
    axes.set_title("Percent cover by survey")
    axes.legend(fontsize="small")
    axes.grid(axis="y", alpha=0.3)
    return _save(figure, path)


def plot_disagreement(
    image: np.ndarray, agreement: np.ndarray, num_members: int, path: str | Path, title: str = ""
) -> Path:
    """The image beside the same image, greyed, with a heat map where the members disagree
    (transparent where all agree)."""
    height, width = agreement.shape
    panel_width = 4.0 * width / max(height, 1)
    figure = _figure(2 * panel_width + 1.0, 4.0)
    left, right = figure.subplots(1, 2)
    left.imshow(image)
    left.set_title(title or "image")
    grey = image.astype(np.float32).mean(axis=2)  # [H, W]
    right.imshow(grey, cmap="gray", vmin=0, vmax=255)
    shown = disagreement(agreement, num_members)
    heat = right.imshow(np.ma.masked_equal(shown, 0.0), cmap="magma_r", vmin=0, vmax=1, alpha=0.75)
    fraction = float((agreement >= num_members).mean())
    right.set_title(f"where members disagree ({100 * fraction:.1f} % full agreement)")
    for axes in (left, right):
        axes.set_axis_off()
    figure.colorbar(
        heat, ax=right, fraction=0.046, pad=0.02, label="1 - agreeing members / members"
    )
    return _save(figure, path)


@dataclass(frozen=True)
class GridRow:
    """One image of the qualitative grid: the image, its points, ground truth, each method's mask."""

    name: str
    image: np.ndarray
    points: Points
    truth: np.ndarray
    predictions: Mapping[str, np.ndarray]


def plot_qualitative_grid(
    rows: Sequence[GridRow], labelset: LabelSet, path: str | Path, title: str = ""
) -> Path:
    """Image (with points) | ground truth | each method, one image per row, masks blended."""
    if not rows:
        raise ValueError("a qualitative grid needs at least one image")
    palette = palette_for(labelset)
    methods = list(rows[0].predictions)
    columns = 2 + len(methods)
    height, width = rows[0].truth.shape
    panel = 2.6
    figure = _figure(columns * panel * width / height, len(rows) * panel + 0.9)
    axes = figure.subplots(len(rows), columns, squeeze=False)
    for r, row in enumerate(rows):
        panels = [draw_points(row.image, row.points, palette), colour_mask(row.truth, palette)]
        panels += [blend(row.image, row.predictions[m], palette, alpha=0.6) for m in methods]
        titles = [f"{row.name} ({len(row.points)} points)", "ground truth", *methods]
        for c, (picture, name) in enumerate(zip(panels, titles, strict=True)):
            axes[r, c].imshow(picture)
            axes[r, c].set_title(name, fontsize=8)
            axes[r, c].set_axis_off()
    present = sorted(set(np.unique(np.concatenate([row.truth.ravel() for row in rows]))) - {255})
    handles = [
        Patch(color=palette[i] / 255.0, label=labelset.names[i])
        for i in present
        if i < len(labelset)
    ]
    figure.legend(
        handles=handles, loc="lower center", ncol=min(len(handles), 6), fontsize=8, frameon=False
    )
    if title:
        figure.suptitle(title)
    figure.subplots_adjust(wspace=0.03, hspace=0.15, bottom=0.9 / (len(rows) * panel + 0.9))
    return _save(figure, path)
