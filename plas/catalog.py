"""The survey catalogue (``catalog.yaml``): what the surveys are, where they live, how to use them.

One validated file says where every archive, point export, label set and dense mask is, which
labels to drop or merge, how images are split for training (by source photo, site or date, never
by tile), and the propagation / training / compute settings. A mistake is reported with the file,
the key and what was expected. Relative paths are resolved against the catalogue's own folder;
anything with ``://`` is an fsspec URL and left as written.
"""

from __future__ import annotations

import datetime as dt
import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import pandas as pd
import yaml
from pydantic import BeforeValidator, Field, ValidationError, field_validator, model_validator

from plas.config import PropagationConfig, Strict, TrainConfig
from plas.images import IMAGE_SUFFIXES
from plas.labels import IGNORE
from plas.labels.labelset import LabelSet, read_labelset
from plas.yaml12 import load_yaml

SURVEY_ID = r"^[A-Za-z0-9][A-Za-z0-9_.-]*$"  # used as a folder / partition name
SPLITS = ("train", "validation", "test")


def _code_text(value: Any) -> Any:
    """A label code written as a bare number (``- 1``) is the code ``"1"``; booleans stay errors."""
    return str(value) if isinstance(value, int) and not isinstance(value, bool) else value


LabelCode = Annotated[str, BeforeValidator(_code_text)]


class CatalogError(ValueError):
    """A catalogue that cannot be used; the message names the file, the key and the problem."""


class StorageConfig(Strict):
    root: str = Field(
        "./var", description="catalogues, masks, models and caches; path or fsspec URL"
    )


class IngestLimits(Strict):
    """Guards against hostile archives."""

    max_pixels: int = Field(
        100_000_000, ge=1, description="refuse images with more pixels (decompression bombs)"
    )
    max_member_bytes: int = Field(
        1 << 30, ge=1, description="refuse archive members larger than this when decompressed"
    )
    image_extensions: tuple[str, ...] = IMAGE_SUFFIXES


class PointsSource(Strict):
    """Sparse point labels: CoralNet export CSV, Moorea-Labeled-Corals txt, or plain CSV."""

    format: Literal["coralnet", "mlc", "csv"]
    path: str | None = Field(
        None,
        description="file (csv formats) or folder of <image>.txt (mlc); omit to read them from "
        "the images folder/archive itself (see member)",
    )
    member: str | None = Field(
        None, description="csv formats: name of the point file inside the images folder/archive"
    )

    @model_validator(mode="after")
    def _where(self) -> PointsSource:
        if self.format != "mlc" and not (self.path or self.member):
            raise ValueError(f"points of format {self.format!r} need 'path' or 'member'")
        return self


class LabelEntry(Strict):
    code: LabelCode
    name: str | None = None
    colour: tuple[int, int, int] | None = None


class LabelsetSource(Strict):
    """The ordered classes: a CoralNet labelset CSV, an ``index: name`` file, or a list here."""

    format: Literal["coralnet", "index_names", "list"]
    path: str | None = None
    labels: tuple[LabelCode | LabelEntry, ...] | None = None

    @model_validator(mode="after")
    def _given(self) -> LabelsetSource:
        if self.format == "list" and not self.labels:
            raise ValueError("format 'list' needs 'labels'")
        if self.format != "list" and not self.path:
            raise ValueError(f"format {self.format!r} needs 'path'")
        return self


class MasksSource(Strict):
    """Dense per-pixel masks, matched to images by file stem."""

    format: Literal["index_png", "colour"]
    path: str
    ignore: int = Field(IGNORE, ge=0, le=255, description="pixel value meaning 'not labelled'")
    palette: tuple[tuple[int, int, int], ...] | None = Field(
        None, description="colour masks: RGB of class 0, 1, ...; default the label set's colours"
    )
    threshold: int | None = Field(
        128, ge=1, le=255, description="colour masks: channels become 0/255 at this value first"
    )


class SamplePoints(Strict):
    """Draw sparse points from the dense masks (uniform over labelled pixels)."""

    n: int = Field(ge=1)
    seed: int = 0


class LabelRules(Strict):
    """Labels a programme does not want as classes."""

    exclude: tuple[LabelCode, ...] = Field(
        (), description="codes whose points are dropped, e.g. Off"
    )
    merge: dict[LabelCode, LabelCode] = Field({}, description="code -> code it is merged into")
    fallback: LabelCode | None = Field(
        None, description="class code for superpixels without points (default: most similar)"
    )

    @model_validator(mode="after")
    def _consistent(self) -> LabelRules:
        clash = set(self.exclude) & (set(self.merge) | set(self.merge.values()))
        if clash:
            raise ValueError(f"codes both excluded and merged: {sorted(clash)}")
        chained = set(self.merge) & set(self.merge.values())
        if chained:
            raise ValueError(f"merge targets must not be merged again: {sorted(chained)}")
        return self


class SourcePhotoRule(Strict):
    """How to find a tile's source photo from its file name (tiles of one photo stay together)."""

    prefix: int | None = Field(None, ge=1, description="the first N characters of the name")
    pattern: str | None = Field(
        None, description="regex; its first group (or the match) is the key"
    )

    @model_validator(mode="after")
    def _one(self) -> SourcePhotoRule:
        if (self.prefix is None) == (self.pattern is None):
            raise ValueError("give exactly one of 'prefix' or 'pattern'")
        if self.pattern is not None:
            try:
                re.compile(self.pattern)
            except re.error as error:
                raise ValueError(f"invalid regex {self.pattern!r}: {error}") from None
        return self

    def key(self, name: str) -> str:
        stem = Path(name).stem
        if self.prefix is not None:
            return stem[: self.prefix]
        match = re.search(self.pattern, stem)  # type: ignore[arg-type]
        if match is None:
            return stem
        return match.group(1) if match.groups() else match.group(0)


class DemoSurvey(Strict):
    n_images: int = Field(6, ge=1)
    seed: int = 0


class Survey(Strict):
    """One survey: its images, its labels, and what is known about it."""

    id: Annotated[str, Field(pattern=SURVEY_ID)]
    images: str = Field(description="a folder, a .zip, a .tar/.tar.gz, or an fsspec URL")
    labelset: LabelsetSource
    points: PointsSource | None = None
    masks: MasksSource | None = None
    sample_points: SamplePoints | None = None
    labels: LabelRules = LabelRules()
    source_photo: SourcePhotoRule | None = Field(
        None, description="default: every image is its own source photo"
    )
    site: str | None = None
    date: dt.date | None = None
    depth_m: float | None = Field(None, ge=0)
    description: str | None = None
    demo: DemoSurvey | None = None

    @model_validator(mode="after")
    def _labels_given(self) -> Survey:
        if self.sample_points and not self.masks:
            raise ValueError("sample_points needs masks to draw from")
        if self.sample_points and self.points:
            raise ValueError("give either points or sample_points, not both")
        if (
            self.masks
            and self.masks.format == "colour"
            and not (self.masks.palette or self.labelset.format == "list")
        ):
            raise ValueError("colour masks need masks.palette (or a labelset list with colours)")
        return self

    @property
    def folder(self) -> Path:
        """Where a demo survey is written: the parent of its images folder."""
        return Path(self.images).parent

    def source_photo_of(self, name: str) -> str:
        return self.source_photo.key(name) if self.source_photo else Path(name).stem


class SplitRule(Strict):
    """Train / validation / test by a key, so that tiles of one photo never straddle splits."""

    by: Literal["source_photo", "site", "date", "survey"] = "source_photo"
    fractions: dict[Literal["train", "validation", "test"], float] = {
        "train": 0.7,
        "validation": 0.15,
        "test": 0.15,
    }
    seed: int = 0

    @field_validator("fractions")
    @classmethod
    def _sum_to_one(cls, value: dict[str, float]) -> dict[str, float]:
        if any(v < 0 for v in value.values()) or abs(sum(value.values()) - 1.0) > 1e-6:
            raise ValueError(f"fractions must be >= 0 and sum to 1, got {value}")
        return value

    def assign(self, keys: Iterable[str]) -> dict[str, str]:
        """Split of each distinct key: keys shuffled by the seed, then cut by the fractions
        (largest remainder), every split with a positive fraction getting a key when possible."""
        distinct = sorted({str(k) for k in keys})
        order = np.random.default_rng(self.seed).permutation(len(distinct))
        names = [s for s in SPLITS if self.fractions.get(s, 0) > 0]
        wanted = np.array([self.fractions[s] for s in names]) * len(distinct)
        counts = np.floor(wanted).astype(int)
        for i in np.argsort(-(wanted - counts))[: len(distinct) - counts.sum()]:
            counts[i] += 1
        for i in range(len(names)):
            if counts[i] == 0 and len(distinct) >= len(names):
                donor = int(np.argmax(counts))
                counts[donor] -= 1
                counts[i] += 1
        result, start = {}, 0
        for split, count in zip(names, counts):
            for position in order[start : start + count]:
                result[distinct[position]] = split
            start += count
        return result


class DatasetConfig(Strict):
    """Which surveys train Stage Two and which are evaluated; how images are split."""

    train: tuple[str, ...] = Field((), description="survey ids; empty = every survey")
    evaluate: tuple[str, ...] = Field((), description="survey ids; empty = every survey with masks")
    split: SplitRule = SplitRule()


class ComputeConfig(Strict):
    scheduler_address: str | None = Field(None, description="Dask scheduler; None = local cluster")
    n_workers: int | None = Field(
        None, ge=1, description="local cluster workers; None = Dask's choice"
    )
    batch_size: int = Field(
        4,
        ge=1,
        description="images per Dask task, the unit the workers share out (a large survey's "
        "Prefect task runs several)",
    )
    device: str = Field("auto", description="'cpu', 'cuda', 'cuda:N' or 'auto'")


class Catalog(Strict):
    storage: StorageConfig = StorageConfig()
    ingest: IngestLimits = IngestLimits()
    surveys: tuple[Survey, ...]
    dataset: DatasetConfig = DatasetConfig()
    propagation: PropagationConfig = PropagationConfig()
    training: TrainConfig = TrainConfig()
    compute: ComputeConfig = ComputeConfig()
    source_file: Path | None = Field(
        None, description="the file this was read from (set by load_catalog)"
    )

    @model_validator(mode="after")
    def _references(self) -> Catalog:
        if not self.surveys:
            raise ValueError("'surveys' must list at least one survey")
        ids = [s.id for s in self.surveys]
        repeated = sorted({i for i in ids if ids.count(i) > 1})
        if repeated:
            raise ValueError(f"survey ids must be unique, repeated: {repeated}")
        for key in ("train", "evaluate"):
            unknown = [i for i in getattr(self.dataset, key) if i not in ids]
            if unknown:
                raise ValueError(f"dataset.{key} names unknown surveys {unknown}; known: {ids}")
        return self

    def survey(self, survey_id: str) -> Survey:
        for survey in self.surveys:
            if survey.id == survey_id:
                return survey
        raise KeyError(
            f"no survey {survey_id!r} in the catalog; known: {[s.id for s in self.surveys]}"
        )

    @property
    def train_surveys(self) -> tuple[Survey, ...]:
        ids = self.dataset.train or tuple(s.id for s in self.surveys)
        return tuple(self.survey(i) for i in ids)

    @property
    def evaluate_surveys(self) -> tuple[Survey, ...]:
        if self.dataset.evaluate:
            return tuple(self.survey(i) for i in self.dataset.evaluate)
        return tuple(s for s in self.surveys if s.masks is not None)

    def propagation_for(self, survey_id: str, labelset: LabelSet) -> PropagationConfig:
        """The propagation config with the survey's fallback class code turned into its index."""
        fallback = self.survey(survey_id).labels.fallback
        if fallback is None:
            return self.propagation
        engine = self.propagation.engine.model_copy(
            update={"fallback_class": labelset.index_of(fallback)}
        )
        return self.propagation.model_copy(update={"engine": engine})


def _is_url(text: str) -> bool:
    return "://" in text or "::" in text


def _resolve(text: str | None, base: Path) -> str | None:
    if text is None or _is_url(text):
        return text
    path = Path(text).expanduser()
    return str(path if path.is_absolute() else (base / path).resolve())


def _resolve_path(path: Path | None, base: Path) -> Path | None:
    return None if path is None else Path(_resolve(str(path), base))  # type: ignore[arg-type]


def _resolve_paths(catalog: Catalog, base: Path) -> Catalog:
    surveys = []
    for survey in catalog.surveys:
        update: dict[str, Any] = {"images": _resolve(survey.images, base)}
        update["labelset"] = survey.labelset.model_copy(
            update={"path": _resolve(survey.labelset.path, base)}
        )
        if survey.points:
            update["points"] = survey.points.model_copy(
                update={"path": _resolve(survey.points.path, base)}
            )
        if survey.masks:
            update["masks"] = survey.masks.model_copy(
                update={"path": _resolve(survey.masks.path, base)}
            )
        surveys.append(survey.model_copy(update=update))
    engine = catalog.propagation.engine
    engine = engine.model_copy(update={"weights": _resolve(engine.weights, base)})
    training = catalog.training.model_copy(
        update={
            "encoder_weights": _resolve_path(catalog.training.encoder_weights, base),
            "model_weights": _resolve_path(catalog.training.model_weights, base),
        }
    )
    return catalog.model_copy(
        update={
            "storage": StorageConfig(root=_resolve(catalog.storage.root, base)),  # type: ignore[arg-type]
            "surveys": tuple(surveys),
            "propagation": catalog.propagation.model_copy(update={"engine": engine}),
            "training": training,
        }
    )


def _key_of(location: Sequence[Any], data: Mapping[str, Any]) -> str:
    """Dotted key of an error location, with survey list positions shown as their ids."""
    parts: list[str] = []
    node: Any = data
    for step in location:
        if isinstance(step, int) and parts:
            label = f"[{step}]"
            if isinstance(node, list) and step < len(node) and isinstance(node[step], dict):
                survey_id = node[step].get("id")
                if survey_id and parts[-1] == "surveys":
                    label = f"[{survey_id}]"
            parts[-1] += label
        elif isinstance(step, str) and not step.startswith(("function-", "literal", "str", "int")):
            parts.append(step)
        else:
            continue
        if isinstance(node, dict) and isinstance(step, str):
            node = node.get(step)
        elif isinstance(node, list) and isinstance(step, int) and step < len(node):
            node = node[step]
    return ".".join(parts) or "(top level)"


def _describe(error: ValidationError, file: str, data: Mapping[str, Any]) -> str:
    lines = [f"{file}: invalid catalog"]
    for item in error.errors():
        key = _key_of(item["loc"], data)
        got = item.get("input")
        shown = "" if isinstance(got, dict | list) else f" (got {got!r})"
        lines.append(f"  {key}: {item['msg']}{shown}")
    return "\n".join(lines)


def parse_catalog(data: Mapping[str, Any], *, base: Path, file: str = "<catalog>") -> Catalog:
    """Validate a catalogue already loaded into Python; paths resolve against ``base``."""
    if not isinstance(data, Mapping):
        raise CatalogError(f"{file}: expected a mapping with 'storage' and 'surveys' at the top")
    try:
        catalog = Catalog.model_validate(dict(data))
    except ValidationError as error:
        raise CatalogError(_describe(error, file, data)) from None
    return _resolve_paths(catalog, base)


def load_catalog(path: str | Path) -> Catalog:
    """Read and validate ``catalog.yaml``; errors name the file, the key and what was expected."""
    path = Path(path).expanduser().resolve()
    try:
        data = load_yaml(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CatalogError(f"{path}: no such catalog file") from None
    except yaml.YAMLError as error:
        raise CatalogError(f"{path}: not valid YAML: {error}") from None
    catalog = parse_catalog(data or {}, base=path.parent, file=str(path))
    return catalog.model_copy(update={"source_file": path})


def load_labelset(survey: Survey) -> LabelSet:
    """The survey's label set as read, before exclude/merge (the class order of its masks)."""
    source = survey.labelset
    if source.format == "list":
        entries = [
            e if isinstance(e, str) else e.model_dump(exclude_none=True)
            for e in source.labels or ()
        ]
        return LabelSet.from_entries(entries)
    return read_labelset(source.path, source.format)  # type: ignore[arg-type]


def effective_labelset(survey: Survey, original: LabelSet | None = None) -> LabelSet:
    """The classes the pipeline uses: the label set minus excluded and merged-away codes."""
    original = original or load_labelset(survey)
    rules = survey.labels
    named = set(rules.exclude) | set(rules.merge) | set(rules.merge.values())
    if rules.fallback:
        named.add(rules.fallback)
    unknown = sorted(named - set(original.codes))
    if unknown:
        raise CatalogError(
            f"survey {survey.id}: labels rules name codes {unknown} that the label set lacks "
            f"(known: {', '.join(original.codes)})"
        )
    return original.without(list(rules.exclude) + list(rules.merge))


def label_map(survey: Survey) -> dict[str, str | None]:
    """Point-code rewrite for the readers: merged code -> target, excluded code -> None."""
    mapping: dict[str, str | None] = {code: None for code in survey.labels.exclude}
    mapping.update(survey.labels.merge)
    return mapping


def index_remap(original: LabelSet, effective: LabelSet, survey: Survey) -> np.ndarray:
    """``uint8 [256]`` lookup from a mask's original class index to the effective one
    (excluded classes and unknown indices -> 255)."""
    table = np.full(256, IGNORE, np.uint8)
    mapping = label_map(survey)
    for index, code in enumerate(original.codes):
        target = mapping.get(code, code)
        if target is not None and target in effective:
            table[index] = effective.index_of(target)
    return table


def split_keys(images: pd.DataFrame, by: str) -> pd.Series:
    """The split key of each row of an images table (``plas.store.parquet.read_images``):
    source photos are qualified by survey; a missing site or date falls back to the survey."""
    survey = images["survey"].astype(str)
    if by == "source_photo":
        return survey + "/" + images["source_photo"].astype(str)
    if by in ("site", "date"):
        values = images[by].astype(object)
        return values.where(values.notna(), survey).astype(str)
    return survey


def assign_splits(images: pd.DataFrame, rule: SplitRule) -> pd.Series:
    """'train' / 'validation' / 'test' for each row of an images table, by ``rule``: every
    image of one key (e.g. all tiles of a source photo) lands in the same split."""
    keys = split_keys(images, rule.by)
    return keys.map(rule.assign(keys))
