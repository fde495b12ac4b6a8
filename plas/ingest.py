"""Ingest surveys named in the catalogue into the Parquet catalogues and the mask store.

For each survey: stream its images out of the folder or archive (never unpacking it), identify
each by the SHA-256 of its bytes, decode it once to prove it is whole, and record it; read its
point labels (or draw them from its dense masks); import its dense masks into the mask store
(kind ``ground_truth``) so evaluation finds them. Anything unusable becomes a quarantine row with
its reason and the rest carries on. Re-ingesting adds nothing; a grown archive adds only the new
images (with their points and masks). Points and masks are written before the image rows, so an
interrupted run is simply repeated: an image counts as ingested only once its row exists.
"""

from __future__ import annotations

import hashlib
import itertools
import os
import re
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import PurePosixPath
from typing import TypeVar

import numpy as np
import pandas as pd

from plas.catalog import (
    Catalog,
    CatalogError,
    MasksSource,
    SamplePoints,
    Survey,
    effective_labelset,
    index_remap,
    label_map,
    load_labelset,
)
from plas.images import ImageError, verify_image
from plas.labels import IGNORE
from plas.labels.coralnet import read_point_csv
from plas.labels.labelset import LabelSet
from plas.labels.masks import read_colour_mask, read_index_mask, sample_points
from plas.labels.mlc import read_mlc_points
from plas.labels.points import Points
from plas.labels.table import POINT_COLUMNS
from plas.quarantine import Rejection
from plas.store import parquet
from plas.store.archive import ArchiveError, Member, iter_members
from plas.store.masks import MaskStore, MaskToWrite

MASK_SUFFIXES = (".png", ".bmp", ".tif", ".tiff", ".gif")
MASKS_PER_CALL = 32  # mask files a decode-and-store call gets: its bytes travel with it

T = TypeVar("T")
MapCalls = Callable[[Callable[..., T], Sequence[tuple]], list[T]]


@dataclass
class IngestReport:
    """What one survey's ingest did; ``rejections`` holds every refusal seen this run."""

    survey: str
    images_added: int = 0
    images_skipped: int = 0
    points_added: int = 0
    points_excluded: int = 0
    masks_added: int = 0
    rejected: int = 0
    newly_quarantined: int = 0
    seconds: float = 0.0
    bytes: int = 0
    rejections: list[Rejection] = field(default_factory=list)

    @property
    def images_per_second(self) -> float:
        return (self.images_added + self.images_skipped) / self.seconds if self.seconds else 0.0

    @property
    def megabytes_per_second(self) -> float:
        return self.bytes / 1e6 / self.seconds if self.seconds else 0.0

    def summary(self, max_examples: int = 5) -> str:
        lines = [
            f"survey {self.survey}: {self.images_added} images added, {self.images_skipped} "
            f"already present, {self.points_added} points added"
            + (f" ({self.points_excluded} excluded by label rules)" if self.points_excluded else "")
            + f", {self.masks_added} dense masks, {self.rejected} rejected "
            f"({self.newly_quarantined} new in quarantine); {self.seconds:.1f} s, "
            f"{self.images_per_second:.1f} images/s, {self.megabytes_per_second:.1f} MB/s"
        ]
        if self.rejections:
            kinds = Counter(_reason_kind(r.reason) for r in self.rejections)
            lines.append(
                "  rejected by reason: " + ", ".join(f"{k} x{n}" for k, n in kinds.most_common())
            )
            lines.extend(f"  {r}" for r in self.rejections[:max_examples])
            if len(self.rejections) > max_examples:
                lines.append(f"  ... {len(self.rejections) - max_examples} more (see quarantine)")
        return "\n".join(lines)


def _reason_kind(reason: str) -> str:
    """A reason without its particulars (names, numbers), to count rejections by kind."""
    general = re.sub(r"'[^']*'|\d[\d,.x]*", "_", reason.split("(")[0].split(":")[0])
    return " ".join(general.split())


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def ensure_demo(survey: Survey) -> None:
    """Write the built-in demo survey's files when they are not there yet."""
    if survey.demo is None:
        return
    from plas.demo import demo_survey_exists, write_demo_survey

    if not demo_survey_exists(survey.folder):
        write_demo_survey(survey.folder, n_images=survey.demo.n_images, seed=survey.demo.seed)


def _check_labelset(root: str, survey: Survey, labelset: LabelSet) -> None:
    """A survey's classes may not change order under points and masks already stored."""
    try:
        stored = parquet.read_labelset(root, survey.id)
    except KeyError:
        return
    if stored.codes != labelset.codes:
        raise CatalogError(
            f"survey {survey.id}: label set changed since the last ingest (stored "
            f"{list(stored.codes)}, catalog now gives {list(labelset.codes)}); "
            "ingest it under a new survey id or a fresh storage root"
        )


def _image_lookup(names_to_ids: Mapping[str, str]) -> dict[str, str]:
    """Point files name images by file name, path, or stem (MLC): map each spelling to an id,
    dropping spellings that two images share."""
    lookup: dict[str, str] = {}
    ambiguous: set[str] = set()
    for name, image_id in names_to_ids.items():
        lookup[name] = image_id
    for name, image_id in names_to_ids.items():
        for alias in {PurePosixPath(name).name, PurePosixPath(name).stem}:
            if alias in names_to_ids:
                continue
            if alias in lookup and lookup[alias] != image_id:
                ambiguous.add(alias)
            lookup.setdefault(alias, image_id)
    for alias in ambiguous:
        lookup.pop(alias, None)
    return lookup


def decode_mask(
    data: bytes,
    masks: MasksSource,
    original: LabelSet,
    remap: np.ndarray,
    *,
    name: str,
) -> np.ndarray:
    """A dense mask file as effective class indices (uint8 [H, W], 255 = ignore).

    Index masks: ``masks.ignore`` becomes 255; any other value outside the label set is an error.
    Colour masks: matched to ``masks.palette`` (default the label set's colours)."""
    if masks.format == "index_png":
        raw = read_index_mask(data, name=name)
        labelled = raw != masks.ignore
        bad = np.unique(raw[labelled & (raw >= len(original))])
        if bad.size:
            raise ImageError(
                name,
                f"mask values {bad.tolist()} are not classes of the "
                f"{len(original)}-class label set",
            )
        return np.where(labelled, remap[raw], IGNORE).astype(np.uint8)
    palette = masks.palette or original.colours
    raw = read_colour_mask(data, palette, threshold=masks.threshold, name=name)
    return remap[raw]


@dataclass
class _NewImage:
    image_id: str
    name: str
    uri: str
    height: int
    width: int
    size: int
    mask_uri: str | None = None


class _SurveyIngest:
    """One survey's ingest: what the tables already hold (names, ids and sizes of its images),
    the label sets, and what this run refused and counted; each step returns what it found."""

    def __init__(self, catalog: Catalog, survey: Survey) -> None:
        self.catalog, self.survey = catalog, survey
        self.report = IngestReport(survey=survey.id)
        self.rejections: list[Rejection] = []
        self.original = load_labelset(survey)
        self.labelset = effective_labelset(survey, self.original)
        existing = parquet.read_images(catalog.storage.root, survey.id)
        self.names_to_ids: dict[str, str] = dict(zip(existing["name"], existing["image_id"]))
        self.ids_to_names = {i: n for n, i in self.names_to_ids.items()}
        self.sizes_by_id: dict[str, tuple[int, int]] = {
            i: (int(h), int(w))
            for i, h, w in zip(existing["image_id"], existing["height"], existing["width"])
        }

    def scan_images(self) -> tuple[list[_NewImage], list[Member]]:
        """Stream the image source; decode new images on a few threads (Pillow releases the GIL),
        with a bounded window so memory stays flat however large the archive."""
        limits = self.catalog.ingest
        image_suffixes = tuple(s.lower() for s in limits.image_extensions)
        extra = _point_file_wanted(self.survey)
        point_files: list[Member] = []
        new_images: list[_NewImage] = []
        source = self.survey.images
        threads = max(1, min(4, os.cpu_count() or 1))
        pending: deque[tuple[Member, str, Future]] = deque()

        def settle(item: Member, image_id: str, future: Future) -> None:
            try:
                height, width = future.result()
            except ImageError as error:
                self.rejections.append(Rejection(source, item.name, None, error.reason))
                del self.names_to_ids[item.name], self.ids_to_names[image_id]
                return
            new_images.append(
                _NewImage(image_id, item.name, item.uri, height, width, len(item.data))
            )
            self.sizes_by_id[image_id] = (height, width)

        with ThreadPoolExecutor(max_workers=threads) as pool:
            try:
                members = iter_members(
                    source, max_bytes=limits.max_member_bytes, suffixes=image_suffixes + extra
                )
                for item in members:
                    if isinstance(item, Rejection):
                        self.rejections.append(item)
                        continue
                    if extra and item.name.lower().endswith(extra):
                        point_files.append(item)
                        continue
                    self.report.bytes += len(item.data)
                    image_id = sha256_hex(item.data)
                    if image_id in self.ids_to_names:
                        if self.ids_to_names[image_id] == item.name:
                            self.report.images_skipped += 1
                        else:
                            reason = (
                                f"duplicate image: same bytes as {self.ids_to_names[image_id]!r}"
                            )
                            self.rejections.append(Rejection(source, item.name, None, reason))
                        continue
                    if item.name in self.names_to_ids:
                        reason = (
                            "image name already ingested with different content "
                            f"(stored id {self.names_to_ids[item.name][:12]}...)"
                        )
                        self.rejections.append(Rejection(source, item.name, None, reason))
                        continue
                    self.names_to_ids[item.name] = image_id
                    self.ids_to_names[image_id] = item.name
                    future = pool.submit(
                        verify_image, item.data, max_pixels=limits.max_pixels, name=item.name
                    )
                    pending.append((item, image_id, future))
                    while len(pending) > 2 * threads:
                        settle(*pending.popleft())
            except OSError as error:
                reason = (
                    str(error)
                    if isinstance(error, ArchiveError)
                    else f"unreadable source ({error})"
                )
                self.rejections.append(
                    Rejection(source, "", None, reason.removeprefix(f"{source}: "))
                )
            while pending:
                settle(*pending.popleft())
        return new_images, point_files

    def read_points(self, new_ids: set[str], point_files: list[Member]) -> pd.DataFrame:
        config = self.survey.points
        assert config is not None
        lookup = _image_lookup(self.names_to_ids)
        image_sizes = {alias: self.sizes_by_id[image_id] for alias, image_id in lookup.items()}
        mapping = label_map(self.survey)
        try:
            if config.format == "mlc":
                if config.path is not None:
                    files = [
                        (m.name, m.data)
                        for m in iter_members(config.path, suffixes=(".txt",))
                        if isinstance(m, Member)
                    ]
                else:
                    files = [(m.name, m.data) for m in point_files]
                frame, rejected = read_mlc_points(
                    files, self.labelset, label_map=mapping, image_sizes=image_sizes
                )
            else:
                if config.path is not None:
                    source, name = config.path, config.path
                else:
                    found = [
                        m for m in point_files if m.name.lower() == (config.member or "").lower()
                    ]
                    if not found:
                        self.rejections.append(
                            Rejection(
                                self.survey.images,
                                config.member or "",
                                None,
                                "point file not found in the image source",
                            )
                        )
                        return pd.DataFrame()
                    source, name = found[0].data, found[0].uri
                frame, rejected = read_point_csv(
                    source, self.labelset, label_map=mapping, image_sizes=image_sizes, name=name
                )
        except (OSError, ValueError) as error:
            self.rejections.append(
                Rejection(config.path or self.survey.images, config.member or "", None, str(error))
            )
            return pd.DataFrame()
        self.rejections.extend(rejected)
        frame["image_id"] = frame["image"].map(lookup)
        frame["origin"] = "annotated"
        if new_ids:
            self.report.points_excluded = int(frame.attrs.get("excluded", 0))
        return frame

    def import_masks(
        self, new_images: list[_NewImage], map_calls: MapCalls, parts: int
    ) -> pd.DataFrame:
        """Store the dense masks of new images as ground truth; sample points from them when asked."""
        masks = self.survey.masks
        assert masks is not None
        by_id = {image.image_id: image for image in new_images}
        targets = {
            mask_stem(i.name): _Target(i.image_id, i.name, i.height, i.width) for i in new_images
        }
        sampled: list[pd.DataFrame] = []
        stored = _store_masks(
            self.catalog, self.survey, masks, self.original, self.labelset, targets, self.rejections,
            kind="ground_truth", reject_unmatched=False, sample=self.survey.sample_points,
            map_calls=map_calls, parts=parts,
        )  # fmt: skip
        found: set[str] = set()
        for written in stored:
            target = written.target
            by_id[target.image_id].mask_uri = written.uri
            found.add(target.image_id)
            self.report.masks_added += 1
            if written.points is not None:
                drawn = written.points
                sampled.append(
                    pd.DataFrame(
                        {
                            "image_id": target.image_id,
                            "image": target.name,
                            "row": drawn.rows,
                            "column": drawn.cols,
                            "label_code": [self.labelset.codes[c] for c in drawn.classes],
                            "class_index": drawn.classes,
                            "annotator": None,
                            "date": None,
                            "origin": "sampled",
                        }
                    )
                )
        if self.survey.sample_points is not None:
            for image in new_images:
                if image.image_id not in found:
                    reason = "no usable dense mask to sample points from"
                    self.rejections.append(Rejection(self.survey.images, image.name, None, reason))
        return pd.concat(sampled, ignore_index=True) if sampled else pd.DataFrame()


def ingest_survey(
    catalog: Catalog, survey_id: str, map_calls: MapCalls | None = None, parts: int = 1
) -> IngestReport:
    """Ingest one survey (idempotent); returns counts, timing and every rejection.

    Dense masks are decoded and stored in ``parts`` calls at a time through ``map_calls``
    (``map_calls(function, [args, ...])`` -> results, e.g. on a cluster's workers; default: one
    after another here): storing is most of an ingest with masks (5-6 ms of CPU a mask, in
    blocks of ``MASKS_PER_CALL``, most of it in Zarr) and runs on as many processes as it is
    given."""
    started = time.perf_counter()
    survey = catalog.survey(survey_id)
    root = catalog.storage.root
    ensure_demo(survey)
    state = _SurveyIngest(catalog, survey)
    report, rejections, labelset = state.report, state.rejections, state.labelset
    _check_labelset(root, survey, labelset)
    new_images, point_files = state.scan_images()

    new_ids = {image.image_id for image in new_images}
    points = pd.DataFrame(columns=[*POINT_COLUMNS, "image_id", "origin"])
    if survey.masks is not None and new_images:
        points = state.import_masks(new_images, map_calls or _one_after_another, parts)
    if survey.points is not None:
        points = state.read_points(new_ids, point_files)

    if not points.empty:
        points = points[points["image_id"].isin(new_ids)]
        parquet.write_part(root, "points", survey.id, points)
        report.points_added = len(points)
    parquet.write_labelset(root, survey.id, labelset)
    if new_images:
        parquet.write_part(root, "images", survey.id, _images_frame(survey, new_images))
    report.images_added = len(new_images)
    if report.masks_added:
        MaskStore(root).compact_index()
    report.rejections = rejections
    report.rejected = len(rejections)
    report.newly_quarantined = parquet.append_quarantine(root, survey.id, rejections)
    report.seconds = time.perf_counter() - started
    return report


def ingest_catalog(catalog: Catalog, survey_ids: Iterable[str] | None = None) -> list[IngestReport]:
    """Ingest several surveys (all by default), one after the other."""
    ids = list(survey_ids) if survey_ids is not None else [s.id for s in catalog.surveys]
    return [ingest_survey(catalog, survey_id) for survey_id in ids]


def _point_file_wanted(survey: Survey) -> tuple[str, ...]:
    """Extra member suffixes to collect from the image source (points kept beside images)."""
    points = survey.points
    if points is None or points.path is not None:
        return ()
    return (".txt",) if points.format == "mlc" else (points.member.lower(),)  # type: ignore[union-attr]


@dataclass(frozen=True)
class _Target:
    """An ingested image a mask file may belong to."""

    image_id: str
    name: str
    height: int
    width: int


def mask_stem(name: str) -> str:
    """The one rule that matches a mask file to its image: the same path inside its source,
    without the suffix (``site-a/img_001.png`` masks ``site-a/img_001.jpg``, never
    ``site-b/img_001.jpg``)."""
    return PurePosixPath(name).with_suffix("").as_posix()


def _matched_members(
    masks: MasksSource,
    targets: Mapping[str, _Target],
    max_bytes: int,
    rejections: list[Rejection],
    *,
    reject_unmatched: bool,
) -> Iterator[tuple[_Target, Member]]:
    """Stream the mask source; yield (image, member) for each mask file whose stem names one of
    ``targets`` (stem -> image)."""
    try:
        for item in iter_members(masks.path, max_bytes=max_bytes, suffixes=MASK_SUFFIXES):
            if isinstance(item, Rejection):
                rejections.append(item)
                continue
            target = targets.get(mask_stem(item.name))
            if target is None:
                if reject_unmatched:
                    reason = "no ingested image with this name"
                    rejections.append(Rejection(masks.path, item.name, None, reason))
                continue
            yield target, item
    except OSError as error:
        rejections.append(Rejection(masks.path, "", None, f"unreadable mask source ({error})"))


@dataclass(frozen=True)
class _StoredMask:
    """A mask file stored for an image, with the points drawn from it when the survey asks."""

    target: _Target
    uri: str
    points: Points | None


@dataclass(frozen=True)
class _MaskWriter:
    """Decode mask files, check each against its image's size and store it as ``kind``: a
    picklable callable, so the files of one ingest can be stored by several processes (one
    writer per image group, which the store allows)."""

    root: str
    survey: Survey
    masks: MasksSource
    original: LabelSet
    remap: np.ndarray
    attrs: dict
    kind: str
    sample: SamplePoints | None

    def __call__(self, items: list[tuple[_Target, Member]]) -> list[_StoredMask | Rejection]:
        """One result per item, in order: what was stored, or why the file was refused. The
        block's masks go to the store in one call, with one index file."""
        checked = [(target, item, self._checked_mask(target, item)) for target, item in items]
        MaskStore(self.root).write_many(
            self.survey.id,
            [
                MaskToWrite(target.image_id, mask, None, self.attrs)
                for target, _, mask in checked
                if not isinstance(mask, Rejection)
            ],
            kind=self.kind,
        )
        results: list[_StoredMask | Rejection] = []
        for target, item, mask in checked:
            if isinstance(mask, Rejection):
                results.append(mask)
                continue
            drawn = (
                None
                if self.sample is None
                else sample_points(mask, self.sample.n, self.sample.seed)
            )
            results.append(_StoredMask(target, item.uri, drawn))
        return results

    def _checked_mask(self, target: _Target, item: Member) -> np.ndarray | Rejection:
        """The mask file decoded, or why it cannot be the target image's mask."""
        try:
            mask = decode_mask(item.data, self.masks, self.original, self.remap, name=item.name)
        except ImageError as error:
            return Rejection(self.masks.path, item.name, None, error.reason)
        if mask.shape != (target.height, target.width):
            reason = (
                f"mask is {mask.shape[0]}x{mask.shape[1]} but image {target.name} is "
                f"{target.height}x{target.width}"
            )
            return Rejection(self.masks.path, item.name, None, reason)
        return mask


def _store_masks(
    catalog: Catalog,
    survey: Survey,
    masks: MasksSource,
    original: LabelSet,
    labelset: LabelSet,
    targets: Mapping[str, _Target],
    rejections: list[Rejection],
    *,
    kind: str,
    reject_unmatched: bool,
    sample: SamplePoints | None = None,
    map_calls: MapCalls | None = None,
    parts: int = 1,
) -> Iterator[_StoredMask]:
    """Write every mask file that matches one of ``targets`` into the mask store as ``kind``
    (ingested label indices); yield each one once it is stored, in the source's order.

    The source is read here, ``MASKS_PER_CALL`` files per call, and ``parts`` calls at a time
    decode and store them through ``map_calls`` (default: here, one after another)."""
    writer = _MaskWriter(
        catalog.storage.root,
        survey,
        masks,
        original,
        index_remap(original, labelset, survey),
        {
            "method": "imported",
            "parameters": {"format": masks.format, "source": masks.path},
            "labelset": labelset,
        },
        kind,
        sample,
    )
    run = map_calls or _one_after_another
    matched = _matched_members(
        masks, targets, catalog.ingest.max_member_bytes, rejections,
        reject_unmatched=reject_unmatched,
    )  # fmt: skip
    while batch := list(itertools.islice(matched, MASKS_PER_CALL * parts)):
        calls = [(batch[part::parts],) for part in range(min(parts, len(batch)))]
        answers = run(writer, calls)
        for position in range(len(batch)):
            result = answers[position % len(calls)][position // len(calls)]
            if isinstance(result, Rejection):
                rejections.append(result)
            else:
                yield result


def _one_after_another(function: Callable[..., T], calls: Sequence[tuple]) -> list[T]:
    return [function(*args) for args in calls]


def _images_frame(survey: Survey, images: list[_NewImage]) -> pd.DataFrame:
    stamp = parquet.now()
    return pd.DataFrame(
        {
            "image_id": [i.image_id for i in images],
            "name": [i.name for i in images],
            "uri": [i.uri for i in images],
            "width": np.array([i.width for i in images], np.int32),
            "height": np.array([i.height for i in images], np.int32),
            "bytes": np.array([i.size for i in images], np.int64),
            "source": survey.images,
            "source_photo": [survey.source_photo_of(i.name) for i in images],
            "site": survey.site,
            "date": survey.date,
            "depth_m": survey.depth_m,
            "mask_uri": [i.mask_uri for i in images],
            "ingested_at": stamp,
        }
    )


def import_masks(
    catalog: Catalog,
    survey_id: str,
    masks: MasksSource,
    *,
    kind: str = "ground_truth",
) -> tuple[int, list[Rejection]]:
    """Import existing dense masks (matched to the survey's ingested images by file stem) into
    the mask store as ``kind``; returns how many were stored and what was refused."""
    survey = catalog.survey(survey_id)
    root = catalog.storage.root
    images = parquet.read_images(root, survey.id)
    if images.empty:
        raise KeyError(f"survey {survey.id} has no ingested images; run `plas ingest` first")
    original = load_labelset(survey)
    labelset = parquet.read_labelset(root, survey.id)
    targets = {
        mask_stem(n): _Target(i, n, int(h), int(w))
        for n, i, h, w in zip(images["name"], images["image_id"], images["height"], images["width"])
    }
    rejections: list[Rejection] = []
    stored = sum(
        1
        for _ in _store_masks(
            catalog,
            survey,
            masks,
            original,
            labelset,
            targets,
            rejections,
            kind=kind,
            reject_unmatched=True,
        )  # fmt: skip
    )
    if stored:
        MaskStore(root).compact_index()
    parquet.append_quarantine(root, survey.id, rejections)
    return stored, rejections
