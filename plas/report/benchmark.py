"""Side-by-side evaluation of propagation methods on images with dense ground-truth masks.

Points are sampled from each mask with a seed from the run seed and the mask (the same points for
every method); each method runs over all images, its masks are scored with a pooled confusion
matrix (plas.metrics), and its wall time per image is recorded. :func:`run_benchmark` is pure
(data in, tables out); :func:`write_benchmark` writes the Parquet/Markdown table, the mIoU plot
and the qualitative grid; :func:`load_benchmark_data` reads a catalog's surveys with masks.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from plas.baselines.common import resample_nearest, resize_image, working_shape
from plas.baselines.registry import MethodRegistry, check_method_names
from plas.catalog import Catalog, effective_labelset, index_remap, load_labelset
from plas.images import read_image
from plas.ingest import MASK_SUFFIXES, decode_mask, ensure_demo, mask_stem
from plas.labels.labelset import LabelSet
from plas.labels.masks import sample_points
from plas.labels.points import Points
from plas.metrics import confusion_matrix, scores
from plas.quarantine import Rejection
from plas.report import DEFAULT_METHODS, DEFAULT_POINTS, output_paths
from plas.report.figures import GridRow, plot_miou_vs_points, plot_qualitative_grid
from plas.store.archive import Member, iter_members
from plas.store.outputs import OutputFolder

# Images per method call: the engine batches inside a call; results are scored and dropped after.
IMAGES_PER_CALL = 8


@dataclass(frozen=True)
class BenchmarkData:
    """Images and their dense masks (uint8, 255 = ignore), with names and the label set."""

    images: list[np.ndarray]
    masks: list[np.ndarray]
    names: list[str]
    labelset: LabelSet

    def __post_init__(self) -> None:
        if not (len(self.images) == len(self.masks) == len(self.names)):
            raise ValueError(
                f"{len(self.images)} images, {len(self.masks)} masks and {len(self.names)} names differ"
            )
        for name, image, mask in zip(self.names, self.images, self.masks, strict=True):
            if image.shape[:2] != mask.shape:
                raise ValueError(
                    f"{name}: image {image.shape[:2]} and mask {mask.shape} differ in size"
                )


@dataclass
class BenchmarkResult:
    """The table (one row per method and points per image) and the grid's pictures."""

    table: pd.DataFrame
    labelset: LabelSet
    grid_rows: list[GridRow] = field(default_factory=list)
    grid_points: int | None = None


def run_benchmark(
    data: BenchmarkData,
    *,
    methods: Sequence[str] = DEFAULT_METHODS,
    points_per_image: Sequence[int] = DEFAULT_POINTS,
    seed: int = 0,
    registry: MethodRegistry | None = None,
    grid_images: int = 3,
    grid_points: int | None = None,
    progress: Callable[[str], None] | None = None,
) -> BenchmarkResult:
    """Run every method at every points count and score it; see the module docstring."""
    check_method_names(methods)
    if not data.images:
        raise ValueError("the benchmark needs at least one image with a dense mask")
    if not points_per_image or min(points_per_image) < 1:
        raise ValueError(f"points per image must be positive counts, got {list(points_per_image)}")
    registry = registry or MethodRegistry()
    grid_points = grid_points if grid_points is not None else max(points_per_image)
    if grid_points not in points_per_image:
        raise ValueError(
            f"the grid's points count {grid_points} is not one of {list(points_per_image)}"
        )
    grid_count = min(grid_images, len(data.images))
    num_classes = len(data.labelset)
    rows: list[dict[str, object]] = []
    grid_predictions: list[dict[str, np.ndarray]] = [{} for _ in range(grid_count)]
    grid_points_of: list[Points] = []
    for count in points_per_image:
        points = [sample_points(mask, count, seed) for mask in data.masks]
        if count == grid_points:
            grid_points_of = points[:grid_count]
        for name in methods:
            method = registry.method(name)
            matrix = np.zeros((num_classes, num_classes + 1), np.int64)
            elapsed = 0.0
            for start in range(0, len(data.images), IMAGES_PER_CALL):
                chunk = slice(start, start + IMAGES_PER_CALL)
                began = time.perf_counter()
                results = method(data.images[chunk], points[chunk])
                elapsed += time.perf_counter() - began
                for offset, (result, mask) in enumerate(
                    zip(results, data.masks[chunk], strict=True)
                ):
                    matrix += confusion_matrix(result.mask, mask, num_classes)
                    if count == grid_points and start + offset < grid_count:
                        grid_predictions[start + offset][name] = result.mask
            rows.append(_table_row(name, count, len(data.images), elapsed, matrix, data.labelset))
            if progress is not None:
                row = rows[-1]
                progress(
                    f"{name} @ {count} points: mIoU {100 * row['miou']:.1f}, "
                    f"{row['seconds_per_image']:.3f} s/image"
                )
    grid_rows = [
        GridRow(
            data.names[i], data.images[i], grid_points_of[i], data.masks[i], grid_predictions[i]
        )
        for i in range(grid_count)
        if grid_points_of
    ]
    return BenchmarkResult(
        pd.DataFrame(rows), data.labelset, grid_rows, grid_points if grid_rows else None
    )


def _table_row(
    method: str, count: int, images: int, seconds: float, matrix: np.ndarray, labelset: LabelSet
) -> dict[str, object]:
    score = scores(matrix)
    row: dict[str, object] = {
        "method": method,
        "points_per_image": count,
        "images": images,
        "seconds_per_image": seconds / images,
        "pa": score.pa,
        "mpa": score.mpa,
        "miou": score.miou,
    }
    for index, code in enumerate(labelset.codes):
        row[f"iou_{code}"] = score.per_class_iou.get(index, math.nan)
    return row


def table_markdown(table: pd.DataFrame, labelset: LabelSet) -> str:
    """The table as Markdown: accuracy in %, one column per class present (NaN classes left out)."""
    iou_columns = [f"iou_{code}" for code in labelset.codes if table[f"iou_{code}"].notna().any()]
    header = ["method", "points/image", "images", "s/image", "PA", "mPA", "mIoU"]
    header += [column.removeprefix("iou_") for column in iou_columns]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] * len(header)) + "|"]
    for _, row in table.iterrows():
        cells = [
            str(row["method"]), str(row["points_per_image"]), str(row["images"]),
            f"{row['seconds_per_image']:.3f}",
            *(f"{100 * row[c]:.1f}" for c in ("pa", "mpa", "miou")),
            *("" if math.isnan(row[c]) else f"{100 * row[c]:.1f}" for c in iou_columns),
        ]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_benchmark(result: BenchmarkResult, out_dir: str | Path) -> dict[str, str]:
    """Write benchmark.parquet, benchmark.md, miou_vs_points.png and grid.png into ``out_dir``
    (a folder or a URL, see :mod:`plas.store.outputs`); returns where each one is."""
    folder = OutputFolder(out_dir)
    paths = output_paths(
        folder.local,
        table_parquet="benchmark.parquet",
        table_markdown="benchmark.md",
        plot="miou_vs_points.png",
    )
    result.table.to_parquet(paths["table_parquet"], index=False)
    paths["table_markdown"].write_text(table_markdown(result.table, result.labelset))
    plot_miou_vs_points(result.table, paths["plot"])
    if result.grid_rows:
        paths["grid"] = plot_qualitative_grid(
            result.grid_rows,
            result.labelset,
            folder.local_path("grid.png"),
            title=f"{result.grid_points} points per image",
        )
    folder.publish(path.name for path in paths.values())
    return {name: folder.uri_of(path.name) for name, path in paths.items()}


def downscale_pair(
    image: np.ndarray, mask: np.ndarray, max_side: int | None
) -> tuple[np.ndarray, np.ndarray]:
    """Image (anti-aliased) and mask (nearest, labels stay labels) with the longest side at most
    ``max_side``: 690 gives EilatMixx's 1380x920 tiles at half resolution."""
    shape = working_shape(*mask.shape, max_side)
    return resize_image(image, shape), resample_nearest(mask, shape)


def load_benchmark_data(
    catalog: Catalog,
    survey_id: str,
    *,
    limit: int | None = None,
    max_side: int | None = None,
    rejections: list[Rejection] | None = None,
) -> BenchmarkData:
    """Images and dense masks of one catalog survey (folder, archive or URL; masks matched to
    images by file stem), downscaled to ``max_side``. Unreadable files and images without a
    mask are skipped and, when ``rejections`` is given, recorded there."""
    survey = catalog.survey(survey_id)
    if survey.masks is None:
        raise ValueError(f"survey {survey_id} has no dense masks to benchmark against")
    rejected = rejections if rejections is not None else []
    ensure_demo(survey)  # the built-in demo survey writes its files on first use
    original = load_labelset(survey)
    labelset = effective_labelset(survey, original)
    remap = index_remap(original, labelset, survey)
    max_bytes = catalog.ingest.max_member_bytes
    mask_of: dict[str, Member] = {}
    for member in iter_members(survey.masks.path, max_bytes=max_bytes, suffixes=MASK_SUFFIXES):
        if isinstance(member, Rejection):
            rejected.append(member)
        else:
            mask_of[mask_stem(member.name)] = member
    images, masks, names = [], [], []
    suffixes = tuple(s.lower() for s in catalog.ingest.image_extensions)
    for member in iter_members(survey.images, max_bytes=max_bytes, suffixes=suffixes):
        if limit is not None and len(images) >= limit:
            break
        if isinstance(member, Rejection):
            rejected.append(member)
            continue
        mask_member = mask_of.get(mask_stem(member.name))
        if mask_member is None:
            rejected.append(
                Rejection(survey.images, member.name, None, "no dense mask with this stem")
            )
            continue
        try:
            image = read_image(member.data, max_pixels=catalog.ingest.max_pixels, name=member.uri)
            mask = decode_mask(
                mask_member.data, survey.masks, original, remap, name=mask_member.uri
            )
            if image.shape[:2] != mask.shape:
                raise ValueError(f"image {image.shape[:2]} and mask {mask.shape} differ in size")
        except ValueError as error:
            rejected.append(Rejection(survey.images, member.name, None, str(error)))
            continue
        image, mask = downscale_pair(image, mask, max_side)
        images.append(image)
        masks.append(mask)
        names.append(member.name)
    if not images:
        raise ValueError(
            f"survey {survey_id}: no usable image with a mask in {survey.images} / "
            f"{survey.masks.path} (masks are matched by file stem)"
        )
    return BenchmarkData(images, masks, names, labelset)
