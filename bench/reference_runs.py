"""Reference runs for ``bench/stage_one.py``: the authors' released code, and this project's code
at another git revision, each in a child process on the same tiles as the current code.

The tiles travel as files (``write_tiles``): PNG images plus one ``.npz`` of points and masks, so a
child needs nothing from the parent's memory. Both children are timed from inside, after their
imports, so start-up is not counted:

- ``--official DIR`` runs a checkout of sgraine/point-label-aware-superpixels unchanged (its
  ``propagate.py`` as ``__main__``, ensemble, ``--points``) with a seeded random-init encoder
  (the authors' checkpoint is not public here; speed does not depend on the weights). Its one
  compiled dependency, ``torch_scatter.scatter(..., reduce="mean")``, and the unused
  ``torchmetrics`` import are stood in for by small modules placed on its path.
- ``--compare REV`` runs ``plas.propagate`` from a ``git worktree`` of REV (imported ahead of
  the installed package) and returns its masks, so the table can show pixel agreement, and its
  encoder share. This checkout's code runs the same way, and the two take turns on rounds of
  the tiles (:func:`alternated`): a VM's speed drifts by up to 40 % within a bench here, and
  two codes timed one after the other would carry that drift into their ratio.
"""

from __future__ import annotations

import json
import os
import resource
import runpy
import subprocess
import sys
import tempfile
import textwrap
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from PIL import Image

REPO = Path(__file__).resolve().parents[1]
EILAT_CLASSES = 10
# The authors' script loads its encoder from this file name in the working directory.
OFFICIAL_CHECKPOINT = "standardization_C=100_step70000.pth"

TORCH_SCATTER_STANDIN = textwrap.dedent(
    '''\
    """Stand-in for torch_scatter.scatter as the authors' code calls it (reduce="mean")."""
    import torch


    def scatter(src, index, dim=-1, out=None, dim_size=None, reduce="sum"):
        if reduce != "mean" or out is not None:
            raise NotImplementedError("only scatter(..., reduce='mean') is stood in for")
        dim = dim % src.dim()
        flat_index = index.movedim(dim, 0).reshape(index.shape[dim], -1)[:, 0]
        size = dim_size if dim_size is not None else int(flat_index.max()) + 1
        shape = list(src.shape)
        shape[dim] = size
        result = torch.zeros(shape, dtype=src.dtype, device=src.device)
        return result.index_reduce_(dim, flat_index, src, "mean", include_self=False)
    '''
)


@dataclass(frozen=True)
class ReferenceRun:
    """What a child measured: wall and CPU seconds per image, rusage per image, the masks."""

    label: str
    seconds_per_image: float
    cpu_seconds_per_image: float
    system_seconds_per_image: float
    minor_faults_per_image: float
    masks: list[np.ndarray]
    encoder_share: float | None = None  # features phase / engine total; this project's code only
    engine_seconds: float = 0.0  # the engine's own total over the tiles (weights the share)


def encoder_share(results) -> float:
    """The features phase's share of the engine's time over ``plas.propagate`` results."""
    features = sum(result.timings["features"] for result in results)
    return features / sum(result.timings["total"] for result in results)


def write_tiles(folder: Path, names, images, masks, points) -> Path:
    """Images as PNG and one ``tiles.npz`` (names, masks, points) for the children."""
    (folder / "images").mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {"names": np.array(names)}
    for i, (name, image, mask, p) in enumerate(zip(names, images, masks, points)):
        Image.fromarray(image).save(folder / "images" / f"{Path(name).stem}.png")
        arrays[f"mask{i}"] = mask
        arrays[f"points{i}"] = np.stack((p.rows, p.cols, p.classes)).astype(np.int32)
    np.savez(folder / "tiles.npz", **arrays)
    return folder


def run_official(checkout: Path, tiles: Path, limit: int) -> ReferenceRun:
    """The authors' ensemble on the first ``limit`` tiles."""
    if not (checkout / "propagate.py").is_file():
        raise FileNotFoundError(f"{checkout}: no propagate.py (a checkout of the authors' code?)")
    work = Path(tempfile.mkdtemp(prefix="plas-official-"))
    (work / "standins").mkdir()
    (work / "standins" / "torch_scatter.py").write_text(TORCH_SCATTER_STANDIN)
    (work / "standins" / "torchmetrics.py").write_text('"""Unused with --points."""\n')
    return _child("official", [str(checkout), str(tiles), str(work), str(limit)], work)


@contextmanager
def revision_tree(revision: str) -> Iterator[Path]:
    """A detached git worktree of ``revision``, removed afterwards."""
    tree = Path(tempfile.mkdtemp(prefix="plas-compare-")) / "tree"
    subprocess.run(
        ["git", "-C", str(REPO), "worktree", "add", "--detach", str(tree), revision],
        check=True,
        capture_output=True,
    )
    try:
        yield tree
    finally:
        subprocess.run(
            ["git", "-C", str(REPO), "worktree", "remove", "--force", str(tree)],
            check=False,
            capture_output=True,
        )


def run_code(tree: Path, label: str, tiles: Path, method: str, batch: int) -> ReferenceRun:
    """``plas.propagate`` of the code in ``tree`` (a worktree, or :data:`REPO`) on ``tiles``."""
    work = Path(tempfile.mkdtemp(prefix="plas-run-"))
    return _child(label, ["revision", str(tree), str(tiles), method, str(batch)], work)


def alternated(
    runs: Sequence[Callable[[Path], ReferenceRun]], rounds: Sequence[Path]
) -> list[ReferenceRun]:
    """Every run on every round's tiles, the runs taking turns round by round, so that a drift
    in the machine's speed slows each alike; each run's rounds joined in tile order."""
    parts: list[list[ReferenceRun]] = [[] for _ in runs]
    for tiles in rounds:
        for part, run in zip(parts, runs, strict=True):
            part.append(run(tiles))
    return [_joined(part) for part in parts]


def _joined(parts: list[ReferenceRun]) -> ReferenceRun:
    """One run from its rounds: per-image figures weighted by each round's images, the encoder
    share by each round's engine seconds."""
    images = np.array([len(part.masks) for part in parts], dtype=float)

    def mean(field: str) -> float:
        return float(np.average([getattr(part, field) for part in parts], weights=images))

    engine = [part.engine_seconds for part in parts]
    shares = [part.encoder_share for part in parts]
    share = None if None in shares else float(np.average(shares, weights=engine))
    return replace(
        parts[0],
        seconds_per_image=mean("seconds_per_image"),
        cpu_seconds_per_image=mean("cpu_seconds_per_image"),
        system_seconds_per_image=mean("system_seconds_per_image"),
        minor_faults_per_image=mean("minor_faults_per_image"),
        masks=[mask for part in parts for mask in part.masks],
        encoder_share=share,
        engine_seconds=sum(engine),
    )


def _child(label: str, arguments: list[str], work: Path) -> ReferenceRun:
    if arguments[0] != "revision":
        arguments = ["official", *arguments]
    report = work / "report.json"
    subprocess.run(
        [sys.executable, __file__, *arguments, str(report)],
        check=True,
        env=dict(os.environ, PYTHONDONTWRITEBYTECODE="1"),
    )
    data = json.loads(report.read_text())
    masks = [np.asarray(Image.open(path)) for path in data.pop("masks")]
    data.pop("label")
    return ReferenceRun(label=label, masks=masks, **data)


def _load_tiles(tiles: Path):
    data = np.load(tiles / "tiles.npz")
    names = [str(n) for n in data["names"]]
    return names, data


class _Meter:
    """Wall, CPU, system seconds and minor page faults of this process over a span."""

    def __enter__(self) -> _Meter:
        self.wall, self.usage = time.perf_counter(), resource.getrusage(resource.RUSAGE_SELF)
        return self

    def __exit__(self, *_) -> None:
        end = resource.getrusage(resource.RUSAGE_SELF)
        self.seconds = time.perf_counter() - self.wall
        self.cpu = end.ru_utime + end.ru_stime - self.usage.ru_utime - self.usage.ru_stime
        self.system = end.ru_stime - self.usage.ru_stime
        self.faults = end.ru_minflt - self.usage.ru_minflt

    def report(self, images: int, label: str, masks: list[str], **extra: float) -> dict:
        return {
            **extra,
            "label": label,
            "seconds_per_image": self.seconds / images,
            "cpu_seconds_per_image": self.cpu / images,
            "system_seconds_per_image": self.system / images,
            "minor_faults_per_image": self.faults / images,
            "masks": masks,
        }


def _official_child(checkout: str, tiles_dir: str, work_dir: str, limit: str, report: str) -> None:
    import torch

    tiles, work = Path(tiles_dir), Path(work_dir)
    names, data = _load_tiles(tiles)
    names = names[: int(limit)]
    images, sparse, out = work / "images", work / "sparse", work / "labels"
    for folder in (images, sparse, out):
        folder.mkdir()
    height = width = 0
    for i, name in enumerate(names):
        stem = Path(name).stem
        image = Image.open(tiles / "images" / f"{stem}.png")
        image.save(images / f"{stem}.png")
        width, height = image.size
        rows, cols, classes = data[f"points{i}"]
        labels = np.zeros((height, width), np.uint8)
        labels[rows, cols] = classes + 1  # the authors' sparse format: 0 = unlabelled
        Image.fromarray(labels).save(sparse / f"{stem}.png")
    sys.path[:0] = [str(work / "standins"), checkout]
    from ssn import CNN  # the authors' encoder, from the checkout

    torch.manual_seed(0)
    encoder = CNN(5, 64, 100)
    torch.save({"net": {f"CNN.{k}": v for k, v in encoder.state_dict().items()}},
               work / OFFICIAL_CHECKPOINT)  # fmt: skip
    sys.argv = [
        "propagate.py", "-r", str(images), "-g", str(sparse), "-l", str(out), "--ensemble",
        "--points", "-y", str(height), "-w", str(width),
        "-c", str(EILAT_CLASSES + 1), "-u", str(EILAT_CLASSES),
    ]  # fmt: skip
    os.chdir(work)
    with _Meter() as meter:
        runpy.run_path(str(Path(checkout) / "propagate.py"), run_name="__main__")
    masks = [str(out / f"{Path(n).stem}.png") for n in names]
    Path(report).write_text(json.dumps(meter.report(len(names), "authors' code", masks)))


def _revision_child(tree: str, tiles_dir: str, method: str, batch: str, report: str) -> None:
    sys.path.insert(0, tree)
    import plas

    if not plas.__file__.startswith(tree):
        raise RuntimeError(f"plas imported from {plas.__file__}, not from the worktree {tree}")
    from plas import propagate
    from plas.config import PropagationConfig
    from plas.engine.features import build_encoder
    from plas.labels.points import Points

    tiles = Path(tiles_dir)
    names, data = _load_tiles(tiles)
    images = [np.asarray(Image.open(tiles / "images" / f"{Path(n).stem}.png")) for n in names]
    points = [Points(*data[f"points{i}"]) for i in range(len(names))]
    config = PropagationConfig(ensemble=method != "single")
    encoder = build_encoder(config.engine)
    propagate(images[0], points[0], config, encoder=encoder)  # warm-up, as the parent does
    with _Meter() as meter:
        results = propagate(images, points, config, encoder=encoder, batch_size=int(batch))
    out = Path(report).parent / f"masks-{method}"
    out.mkdir(exist_ok=True)
    masks = []
    for name, result in zip(names, results):
        masks.append(str(out / f"{Path(name).stem}.png"))
        Image.fromarray(result.mask).save(masks[-1])
    engine = sum(result.timings["total"] for result in results)
    measured = meter.report(
        len(names), method, masks, encoder_share=encoder_share(results), engine_seconds=engine
    )
    Path(report).write_text(json.dumps(measured))


if __name__ == "__main__":
    kind, *rest = sys.argv[1:]
    {"official": _official_child, "revision": _revision_child}[kind](*rest)
