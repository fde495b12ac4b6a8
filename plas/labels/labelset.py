"""Label sets: the ordered classes of a survey. Class index = zero-based row order."""

from __future__ import annotations

import colorsys
import csv
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from plas.labels import IGNORE
from plas.sources import Source, describe, read_text

Colour = tuple[int, int, int]

# Distinct colours first (colour-blind friendly "Tableau 10" order), then evenly spaced hues.
_BASE_COLOURS: tuple[Colour, ...] = (
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
)  # fmt: skip


def default_colours(n: int) -> tuple[Colour, ...]:
    """``n`` deterministic, distinguishable display colours."""
    colours = list(_BASE_COLOURS[:n])
    extra = n - len(colours)
    for i in range(extra):
        r, g, b = colorsys.hsv_to_rgb((i * 0.618034) % 1.0, 0.65, 0.95)
        colours.append((round(r * 255), round(g * 255), round(b * 255)))
    return tuple(colours)


@dataclass(frozen=True)
class LabelSet:
    """Ordered classes: short ``codes`` (as in point files), display ``names``, ``colours``."""

    codes: tuple[str, ...]
    names: tuple[str, ...] = field(default=())
    colours: tuple[Colour, ...] = field(default=())

    def __post_init__(self) -> None:
        codes = tuple(str(c) for c in self.codes)
        if len(codes) > IGNORE:
            raise ValueError(f"a label set holds at most {IGNORE} classes, got {len(codes)}")
        duplicates = sorted({c for c in codes if codes.count(c) > 1})
        if duplicates:
            raise ValueError(f"label set repeats codes {duplicates}")
        names = tuple(str(n) for n in self.names) or codes
        colours = tuple(tuple(int(v) for v in c) for c in self.colours) or default_colours(
            len(codes)
        )
        if len(names) != len(codes) or len(colours) != len(codes):
            raise ValueError(
                f"label set has {len(codes)} codes, {len(names)} names, {len(colours)} colours"
            )
        for colour in colours:
            if len(colour) != 3 or not all(0 <= v <= 255 for v in colour):
                raise ValueError(f"colour {colour} is not an (R, G, B) triple of 0..255")
        object.__setattr__(self, "codes", codes)
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "colours", colours)

    def __len__(self) -> int:
        return len(self.codes)

    def index_of(self, code: str) -> int:
        """Class index of ``code``; KeyError naming the code and the known ones."""
        try:
            return self._index[code]
        except KeyError:
            raise KeyError(
                f"unknown label code {code!r}; known codes: {', '.join(self.codes)}"
            ) from None

    @property
    def _index(self) -> dict[str, int]:
        cached = self.__dict__.get("_index_cache")
        if cached is None:
            cached = {code: i for i, code in enumerate(self.codes)}
            object.__setattr__(self, "_index_cache", cached)
        return cached

    def __contains__(self, code: object) -> bool:
        return code in self._index

    @classmethod
    def from_codes(cls, codes: Iterable[str]) -> LabelSet:
        return cls(codes=tuple(codes))

    @classmethod
    def from_entries(cls, entries: Sequence[str | Mapping[str, object]]) -> LabelSet:
        """From a catalog list: plain codes or ``{code, name, colour}`` mappings."""
        codes, names, colours = [], [], []
        for entry in entries:
            if isinstance(entry, str):
                entry = {"code": entry}
            code = str(entry["code"])
            codes.append(code)
            names.append(str(entry.get("name") or code))
            colours.append(entry.get("colour"))
        if all(c is None for c in colours):
            return cls(tuple(codes), tuple(names))
        if any(c is None for c in colours):
            raise ValueError("give a colour for every label or for none")
        return cls(tuple(codes), tuple(names), tuple(tuple(c) for c in colours))  # type: ignore[arg-type]

    def without(self, codes: Iterable[str]) -> LabelSet:
        """This label set minus ``codes`` (order of the rest kept)."""
        drop = set(codes)
        keep = [i for i, c in enumerate(self.codes) if c not in drop]
        return LabelSet(
            tuple(self.codes[i] for i in keep),
            tuple(self.names[i] for i in keep),
            tuple(self.colours[i] for i in keep),
        )


LabelsetFormat = Literal["coralnet", "index_names"]
LABELSET_FORMAT_BY_SUFFIX: dict[str, LabelsetFormat] = {".csv": "coralnet", ".txt": "index_names"}


def labelset_format(path: str | Path) -> LabelsetFormat:
    """The label set format a file's suffix implies (.csv = CoralNet, .txt = index names)."""
    suffix = Path(str(path)).suffix.lower()
    if suffix not in LABELSET_FORMAT_BY_SUFFIX:
        raise ValueError(
            f"{path}: cannot tell the label set format from the suffix {suffix!r}; "
            "give the format (coralnet or index_names)"
        )
    return LABELSET_FORMAT_BY_SUFFIX[suffix]


def read_labelset(source: Source, format: LabelsetFormat = "coralnet") -> LabelSet:
    """Read a CoralNet labelset CSV (``Short Code``/``Short_Code``, optional ``Name``) or an
    ``index: name`` text file (the ``255`` line names the ignore value and is not a class)."""
    if format == "coralnet":
        return _read_coralnet_labelset(source)
    if format == "index_names":
        return _read_index_names(source)
    raise ValueError(f"unknown label set format {format!r}; expected 'coralnet' or 'index_names'")


def _normalise_header(name: str) -> str:
    return re.sub(r"[\s_]+", "_", name.strip().lower())


def _read_coralnet_labelset(source: Source) -> LabelSet:
    where = describe(source)
    rows = list(csv.reader(read_text(source).splitlines()))
    if not rows:
        raise ValueError(f"{where}: empty label set file")
    header = [_normalise_header(h) for h in rows[0]]
    if "short_code" not in header:
        raise ValueError(
            f"{where}: label set CSV needs a 'Short Code' or 'Short_Code' column, found {rows[0]}"
        )
    code_at = header.index("short_code")
    name_at = header.index("name") if "name" in header else None
    codes, names = [], []
    for line_number, row in enumerate(rows[1:], start=2):
        if not any(cell.strip() for cell in row):
            continue
        code = row[code_at].strip() if code_at < len(row) else ""
        if not code:
            raise ValueError(f"{where} row {line_number}: empty short code")
        codes.append(code)
        name = row[name_at].strip() if name_at is not None and name_at < len(row) else ""
        names.append(name or code)
    try:
        return LabelSet(tuple(codes), tuple(names))
    except ValueError as error:
        raise ValueError(f"{where}: {error}") from None


def _read_index_names(source: Source) -> LabelSet:
    where = describe(source)
    by_index: dict[int, str] = {}
    for line_number, line in enumerate(read_text(source).splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        index_text, sep, name = line.partition(":")
        if not sep or not index_text.strip().isdigit():
            raise ValueError(f"{where} row {line_number}: expected 'index: name', got {line!r}")
        index = int(index_text)
        if index == IGNORE:
            continue
        if index in by_index:
            raise ValueError(f"{where} row {line_number}: index {index} given twice")
        by_index[index] = name.strip()
    if sorted(by_index) != list(range(len(by_index))):
        raise ValueError(
            f"{where}: class indices must run 0..N-1 without gaps, got {sorted(by_index)}"
        )
    names = tuple(by_index[i] for i in range(len(by_index)))
    return LabelSet(codes=names, names=names)
