"""Stage One benchmark: PLAS variants on the EilatMixx tiles, printed as one table.

Each tile is downscaled (half resolution, 690x460, by default; masks with NEAREST), 300 points are
sampled from its mask exactly as ``plas sample-points --seed 0`` would, each method propagates
them, and PA / mPA / mIoU come from one confusion matrix pooled over all tiles. s/image is the
wall time of one engine call on all the tiles divided by their number (on a CPU the engine runs
one image per torch thread at once; cpu s/image: the process's CPU time, all threads, which stays
readable when other jobs share the machine); the encoder is built once per method and one
warm-up image runs first, neither timed (as a long-running worker would).

    python bench/stage_one.py                   # all methods, 47 tiles, 690x460
    python bench/stage_one.py --limit 2         # smoke test
    python bench/stage_one.py --full-res --methods single,ensemble
    python bench/stage_one.py --methods single,ensemble --compare HEAD --official DIR

``--compare REV`` runs the single and ensemble methods of this checkout and of a git worktree of
REV, each in a child process, taking turns on ``--rounds`` rounds of the tiles (so a drift in
the machine's speed slows both alike), and the table adds REV's pixel agreement with today's
masks; ``--official DIR`` runs a
checkout of the authors' code (sgraine/point-label-aware-superpixels) on the first
``--official-tiles`` tiles (see ``bench/reference_runs.py``). Every row also gives system seconds
and minor page faults per image (getrusage, the numbers ``/usr/bin/time -v`` prints) and, for
this code, the encoder's share of the engine time. The first line names the CPU.
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import resource
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from plas import propagate
from plas.config import EngineConfig, PropagationConfig
from plas.engine.features import build_encoder
from plas.images import list_images, read_image
from plas.labels.labelset import read_labelset
from plas.labels.masks import read_index_mask, sample_points
from plas.labels.points import Points
from plas.metrics import pooled_confusion, scores

sys.path.insert(0, str(Path(__file__).resolve().parent))
from reference_runs import (  # noqa: E402
    ReferenceRun,
    alternated,
    encoder_share,
    revision_tree,
    run_code,
    run_official,
    write_tiles,
)

REPO_ROOT = Path(__file__).resolve().parents[1]
HALF_RES = (690, 460)
FULL_RES = (1380, 920)


@dataclass(frozen=True)
class Tile:
    name: str
    image: np.ndarray  # uint8 [H, W, 3]
    mask: np.ndarray  # uint8 [H, W], 255 = ignore
    points: Points


@dataclass(frozen=True)
class Method:
    label: str
    config: Callable[[argparse.Namespace], PropagationConfig]


METHODS: dict[str, Method] = {
    "single": Method("PLAS single", lambda _: PropagationConfig(ensemble=False)),
    "ensemble": Method("PLAS ensemble", lambda _: PropagationConfig()),
    "fp32": Method(
        "ensemble, faithful fp32",
        lambda _: PropagationConfig(engine=EngineConfig(precision="fp32")),
    ),
    "plain-lab": Method(
        "ensemble, lab_input=plain",
        lambda _: PropagationConfig(engine=EngineConfig(lab_input="plain")),
    ),
    "max-side": Method(
        "ensemble, max-side {max_side}",
        lambda args: PropagationConfig(engine=EngineConfig(max_side=args.max_side)),
    ),
}


def shared_data_dir() -> Path:
    """``../shared/data`` beside the checkout, or $PLAS_SHARED_DATA (as the tests resolve it)."""
    return Path(os.environ.get("PLAS_SHARED_DATA", REPO_ROOT.parent / "shared" / "data"))


def load_tiles(eilat: Path, size: tuple[int, int], limit: int | None, n_points: int, seed: int):
    """The tiles at ``size`` (width, height) with their points, in file-name order."""
    names = list(list_images(eilat / "images"))[:limit]
    tiles = []
    for name in names:
        image = Image.fromarray(read_image(eilat / "images" / name))
        mask = Image.fromarray(read_index_mask(eilat / "labels" / name))
        if image.size != size:
            image = image.resize(size, Image.Resampling.BOX)
            mask = mask.resize(size, Image.Resampling.NEAREST)
        mask_array = np.asarray(mask)
        points = sample_points(mask_array, n_points, seed)
        tiles.append(Tile(name, np.asarray(image), mask_array, points))
    return tiles


@dataclass(frozen=True)
class Measured:
    """One table row: speed, the process's system time and page faults, the masks."""

    seconds: float  # wall, per image
    cpu_seconds: float
    system_seconds: float
    minor_faults: float
    encoder_share: float | None  # features phase / engine total; None for the authors' code
    masks: list[np.ndarray]


def run_method(config: PropagationConfig, tiles: list[Tile], device: str, batch: int) -> Measured:
    """Wall, CPU and system seconds and page faults per image, and the masks of one method."""
    encoder = build_encoder(config.engine, device)
    propagate(tiles[0].image, tiles[0].points, config, device=device, encoder=encoder)
    _synchronise(device)
    usage = resource.getrusage(resource.RUSAGE_SELF)
    began, began_cpu = time.perf_counter(), time.process_time()
    results = propagate(
        [tile.image for tile in tiles],
        [tile.points for tile in tiles],
        config,
        device=device,
        encoder=encoder,
        batch_size=batch,
    )
    _synchronise(device)
    elapsed = time.perf_counter() - began
    cpu = time.process_time() - began_cpu
    end = resource.getrusage(resource.RUSAGE_SELF)
    system = end.ru_stime - usage.ru_stime
    faults = end.ru_minflt - usage.ru_minflt
    masks = [result.mask for result in results]
    n = len(tiles)
    return Measured(elapsed / n, cpu / n, system / n, faults / n, encoder_share(results), masks)


def tiles_confusion(masks: list[np.ndarray], tiles: list[Tile], num_classes: int) -> np.ndarray:
    """The confusion matrix of ``masks`` against the tiles' dense masks, pooled."""
    return pooled_confusion(zip(masks, (t.mask for t in tiles), strict=True), num_classes)[0]


def agreement(masks: list[np.ndarray], reference: list[np.ndarray]) -> float:
    """Share of pixels on which two sets of masks agree."""
    same = sum(int((a == b).sum()) for a, b in zip(masks, reference, strict=True))
    return same / sum(a.size for a in masks)


def cpu_model() -> str:
    """The CPU's model name and the vector units that decide this engine's speed."""
    name, flags = platform.processor() or "unknown CPU", set()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        for line in cpuinfo.read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name":
                name = value.strip()
            elif key.strip() == "flags":
                flags = set(value.split())
    wanted = ("avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")
    units = ", ".join(flag for flag in wanted if flag in flags) or "none of AVX2/AVX-512/AMX"
    return f"{name}, {os.cpu_count()} CPUs ({units})"


def _measured(run: ReferenceRun) -> Measured:
    return Measured(
        run.seconds_per_image, run.cpu_seconds_per_image, run.system_seconds_per_image,
        run.minor_faults_per_image, run.encoder_share, run.masks,
    )  # fmt: skip


def _synchronise(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--full-res", action="store_true", help="1380x920 instead of 690x460")
    parser.add_argument("--limit", type=int, help="use only the first N tiles")
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--methods",
        default=",".join(METHODS),
        help=f"comma-separated, from: {', '.join(METHODS)}",
    )
    parser.add_argument(
        "--max-side", type=int, help="processing side of the max-side method (default: 2/3 of "
        "the image's longest side: 460 at half resolution, 920 at full)"
    )  # fmt: skip
    parser.add_argument("--points", type=int, default=300, help="points sampled per image")
    parser.add_argument("--seed", type=int, default=0, help="point-sampling seed")
    parser.add_argument(
        "--batch", type=int, default=1, help="images per engine call (the CPU default is 1)"
    )
    parser.add_argument("--data", type=Path, help="EilatMixx folder (default: shared data)")
    parser.add_argument(
        "--threads", type=int, help="torch CPU threads (default: torch's choice, one per core)"
    )
    parser.add_argument("--compare", metavar="REV", help="also run this git revision's code")
    parser.add_argument(
        "--rounds",
        type=int,
        default=4,
        help="--compare: rounds of tiles the two codes alternate on",
    )
    parser.add_argument("--official", type=Path, metavar="DIR", help="the authors' checkout")
    parser.add_argument("--official-tiles", type=int, default=3, help="tiles for --official")
    args = parser.parse_args(argv)
    args.size = FULL_RES if args.full_res else HALF_RES
    if args.max_side is None:
        args.max_side = max(args.size) * 2 // 3
    unknown = [m for m in args.methods.split(",") if m not in METHODS]
    if unknown:
        parser.error(f"unknown methods {unknown}; choose from {', '.join(METHODS)}")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    eilat = args.data or shared_data_dir() / "eilatmixx"
    if not (eilat / "images").is_dir():
        print(f"EilatMixx not found at {eilat} (set PLAS_SHARED_DATA or --data)", file=sys.stderr)
        return 2
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    labelset = read_labelset(eilat / "legend.txt", "index_names")
    tiles = load_tiles(eilat, args.size, args.limit, args.points, args.seed)
    width, height = args.size
    print(cpu_model())
    print(
        f"EilatMixx {width}x{height}, {args.points} points/image (seed {args.seed}), "
        f"device {args.device}, torch threads {torch.get_num_threads()}, batch {args.batch}"
    )
    header = (
        f"{'method':<34} {'images':>6} {'s/image':>8} {'cpu s/image':>11} {'sys s/image':>11} "
        f"{'faults/image':>12} {'encoder %':>9} {'agree %':>7} {'PA':>6} {'mPA':>6} {'mIoU':>6}"
    )
    print(header)

    def row(label, count, measured, pooled, reference=None):
        result = scores(pooled)
        share = "" if measured.encoder_share is None else f"{100 * measured.encoder_share:.0f}"
        agree = "" if reference is None else f"{100 * agreement(measured.masks, reference):.2f}"
        print(
            f"{label:<34} {count:>6} {measured.seconds:>8.3f} {measured.cpu_seconds:>11.3f} "
            f"{measured.system_seconds:>11.3f} {measured.minor_faults:>12.0f} {share:>9} "
            f"{agree:>7} {100 * result.pa:>6.1f} {100 * result.mpa:>6.1f} "
            f"{100 * result.miou:>6.1f}",
            flush=True,
        )

    methods = args.methods.split(",")
    compared = [m for m in methods if m in ("single", "ensemble")] if args.compare else []
    for key in methods:
        if key in compared:
            continue
        method = METHODS[key]
        measured = run_method(method.config(args), tiles, args.device, args.batch)
        pooled = tiles_confusion(measured.masks, tiles, len(labelset))
        row(method.label.format(max_side=args.max_side), len(tiles), measured, pooled)
    folders = Path(tempfile.mkdtemp(prefix="plas-bench-tiles-"))

    def tile_folder(name: str, chosen: list[Tile]) -> Path:
        return write_tiles(
            folders / name, [t.name for t in chosen], [t.image for t in chosen],
            [t.mask for t in chosen], [t.points for t in chosen],
        )  # fmt: skip

    if compared:
        rounds = [
            tile_folder(f"round{r}", [tiles[i] for i in part])
            for r, part in enumerate(np.array_split(np.arange(len(tiles)), args.rounds))
            if part.size
        ]
        with revision_tree(args.compare) as tree:
            for key in compared:
                label = METHODS[key].label
                ours, theirs = alternated(
                    [
                        functools.partial(run_code, REPO_ROOT, label, method=key, batch=args.batch),
                        functools.partial(run_code, tree, label, method=key, batch=args.batch),
                    ],
                    rounds,
                )
                row(
                    label,
                    len(tiles),
                    _measured(ours),
                    tiles_confusion(ours.masks, tiles, len(labelset)),
                )
                row(f"{label} at {args.compare}", len(tiles), _measured(theirs),
                    tiles_confusion(theirs.masks, tiles, len(labelset)), ours.masks)  # fmt: skip
    if args.official:
        run = run_official(args.official, tile_folder("all", tiles), args.official_tiles)
        some = tiles[: args.official_tiles]
        pooled = tiles_confusion(run.masks, some, len(labelset))
        row("authors' code, ensemble", len(some), _measured(run), pooled)
    return 0


if __name__ == "__main__":
    sys.exit(main())
