"""Masks out of the store as files people and other tools open: index PNGs, colour PNGs and
agreement maps, one name per image."""

from __future__ import annotations

from pathlib import Path, PurePath

from plas.images import write_png
from plas.report.overlay import colour_mask, palette_for
from plas.store.masks import MaskStore
from plas.store.parquet import read_images, read_labelset


def export_masks(
    root: str | Path, survey: str, out_dir: str | Path, *, kind: str = "propagated"
) -> int:
    """Write every complete ``kind`` mask of ``survey`` as ``out/index/<stem>.png`` (class
    indices, 255 = unlabelled: for TagLab, CVAT or scripts) and ``out/colour/<stem>.png`` (the
    label set's colours: for a person); agreement maps go to ``out/agreement/``.
    Returns how many were written."""
    store = MaskStore(root)
    palette = palette_for(read_labelset(root, survey))
    images = read_images(root, survey)
    stems = {i: PurePath(n).stem for i, n in zip(images["image_id"], images["name"])}
    repeated = {s for s in stems.values() if list(stems.values()).count(s) > 1}
    out = Path(out_dir)
    written = 0
    for image_id in store.index(kind=kind, survey=survey)["image_id"]:
        if not store.has(survey, image_id, kind=kind):
            continue
        mask, agreement = store.read(survey, image_id, kind=kind)
        stem = stems.get(image_id, image_id)
        if stem in repeated:
            stem = f"{stem}-{image_id[:12]}"
        write_png(out / "index" / f"{stem}.png", mask)
        write_png(out / "colour" / f"{stem}.png", colour_mask(mask, palette))
        if agreement is not None:
            write_png(out / "agreement" / f"{stem}.png", agreement)
        written += 1
    return written
