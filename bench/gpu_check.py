"""One prepared GPU check: every figure the throughput issue asks of a CUDA machine, one run.

Prints, with the device name: Stage One ensemble and single images/s at 512x512 and 1380x920 at
several batch sizes; the tiled assignment against the full argmax; the engine's precision
(TF32 convolutions, bf16 encoder) against fp32, as pixel agreement and mIoU on the shared
EilatMixx tiles; Stage Two seconds per epoch-equivalent with AMP; the peak GPU memory of each.
``--dry-run`` runs the same code on the CPU with tiny sizes, so the script is known to work
before a GPU is lent (``bench/gpu_check.sh`` is the entry point on the GPU machine).

    python bench/gpu_check.py [--dry-run] [--tiles N]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from plas import propagate
from plas.config import EngineConfig, PropagationConfig, TrainConfig
from plas.engine.assign import assign_pixels
from plas.engine.features import FullResolutionFeatures, build_encoder
from plas.engine.grid import grid_for
from plas.engine.superpixels import feature_scale, initial_centres
from plas.labels.masks import sample_points
from plas.metrics import confusion_matrix, scores

sys.path.insert(0, str(Path(__file__).resolve().parent))
from stage_one import HALF_RES, load_tiles, shared_data_dir  # noqa: E402


def synchronise(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def peak_memory(device: torch.device) -> str:
    if device.type != "cuda":
        return "n/a (CPU)"
    return f"{torch.cuda.max_memory_allocated() / 2**30:.2f} GiB"


def reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()


def engine_speed(device: torch.device, sizes, batches, images_per_run: int) -> None:
    """Images/s of the ensemble and the single member on random images with 300 points."""
    rng = np.random.default_rng(0)
    print("\n| method | size | batch | images/s | peak GPU memory |")
    print("| --- | --- | ---: | ---: | --- |")
    for ensemble in (True, False):
        config = PropagationConfig(ensemble=ensemble)
        encoder = build_encoder(config.engine, device)
        for height, width in sizes:
            images = [
                rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
                for _ in range(images_per_run)
            ]
            masks = [rng.integers(0, 5, (height, width), dtype=np.uint8) for _ in images]
            points = [sample_points(mask, 300, 0) for mask in masks]
            for batch in batches:
                propagate(images[:batch], points[:batch], config, device=device,
                          encoder=encoder, batch_size=batch)  # fmt: skip
                reset_peak(device)
                synchronise(device)
                started = time.perf_counter()
                propagate(images, points, config, device=device, encoder=encoder,
                          batch_size=batch)  # fmt: skip
                synchronise(device)
                rate = len(images) / (time.perf_counter() - started)
                label = "ensemble" if ensemble else "single"
                print(
                    f"| {label} | {width}x{height} | {batch} | {rate:.2f} | "
                    f"{peak_memory(device)} |",
                    flush=True,
                )


def assignment_check(device: torch.device, height: int, width: int) -> None:
    """The tiled assignment's labels against the argmax over every centre."""
    grid = grid_for(height, width, 100)
    g = torch.Generator().manual_seed(0)
    features = torch.rand(height * width, 95, generator=g).to(device)
    xy = torch.stack(
        torch.meshgrid(
            torch.arange(width, device=device) * grid.x_scale,
            torch.arange(height, device=device) * grid.y_scale,
            indexing="xy",
        ),
        dim=-1,
    ).reshape(-1, 2)
    centres = initial_centres(xy, features[None], grid).repeat(3, 1, 1)
    centres += 0.3 * torch.randn(centres.shape, generator=g).to(device)
    sx = torch.tensor([0.5597, 0.5309, 0.631], device=device)
    st = torch.tensor([0.5539, 0.846, 0.553], device=device)
    source = FullResolutionFeatures(features, grid, height, width)
    synchronise(device)
    started = time.perf_counter()
    tiled = assign_pixels(source, centres, sx, st)
    synchronise(device)
    seconds = time.perf_counter() - started
    rows = torch.cat((xy, features), dim=1)
    scale = feature_scale(centres, sx, st)
    agree = 0
    for m in range(3):
        logits = -0.5 * (
            (rows.square() @ scale[m, 0])[:, None]
            - 2 * rows @ (centres[m] * scale[m]).T
            + (centres[m].square() * scale[m]).sum(-1)[None]
        )
        agree += int((logits.argmax(-1).int() == tiled[m]).sum())
    share = agree / (3 * height * width)
    print(f"\ntiled assignment {width}x{height}: {seconds:.3f} s, {100 * share:.4f} % of pixels "
          f"equal to the full argmax")  # fmt: skip


def precision_check(device: torch.device, tiles) -> None:
    """Masks of the engine's precision settings against fp32 everywhere."""
    fp32 = PropagationConfig(engine=EngineConfig(precision="fp32"))
    fast = PropagationConfig()  # bf16 encoder where supported, TF32 convolutions on CUDA
    rows = {}
    for label, config in (("fp32", fp32), ("default (bf16 / TF32)", fast)):
        encoder = build_encoder(config.engine, device)
        results = propagate([t.image for t in tiles], [t.points for t in tiles], config,
                            device=device, encoder=encoder)  # fmt: skip
        rows[label] = [r.mask for r in results]
    print("\n| precision | tiles | pixel agreement with fp32 % | mIoU |")
    print("| --- | ---: | ---: | ---: |")
    for label, masks in rows.items():
        pooled = sum(confusion_matrix(m, t.mask, 10) for m, t in zip(masks, tiles, strict=True))
        same = sum(int((a == b).sum()) for a, b in zip(masks, rows["fp32"], strict=True))
        total = sum(m.size for m in masks)
        print(f"| {label} | {len(tiles)} | {100 * same / total:.3f} | "
              f"{100 * scores(pooled).miou:.1f} |")  # fmt: skip


def stage_two_speed(device: torch.device, crop: int, steps: int) -> None:
    """DeepLabv3+ training steps (batch 8, AMP on CUDA) as seconds per 100 crops."""
    from plas.segment.model import autocast, build_model, uses_grad_scaler

    model = build_model(TrainConfig(), 10).to(device).train()
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-3)
    scaler = torch.amp.GradScaler(device.type, enabled=uses_grad_scaler(device, "auto"))
    images = torch.rand(8, 3, crop, crop, device=device)
    labels = torch.randint(0, 10, (8, crop, crop), device=device)
    reset_peak(device)
    for step in range(steps + 1):
        if step == 1:
            synchronise(device)
            started = time.perf_counter()
        with autocast(device, "auto"):
            loss = torch.nn.functional.cross_entropy(model(images), labels)
        optimiser.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        scaler.step(optimiser)
        scaler.update()
    synchronise(device)
    per_crop = (time.perf_counter() - started) / (steps * 8)
    print(f"\nStage Two, {crop}x{crop} crops, batch 8, AMP {device.type == 'cuda'}: "
          f"{100 * per_crop:.2f} s per 100 crops; peak GPU memory {peak_memory(device)}")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dry-run", action="store_true", help="tiny sizes, on the CPU")
    parser.add_argument("--tiles", type=int, default=8, help="EilatMixx tiles for precision")
    args = parser.parse_args(argv)
    if args.dry_run:
        device = torch.device("cpu")
        sizes, batches, per_run, tiles, crop, steps = [(64, 64)], [1, 2], 2, 1, 64, 1
    else:
        if not torch.cuda.is_available():
            print("no CUDA device: run with --dry-run to check the script on a CPU")
            return 2
        device = torch.device("cuda")
        sizes, batches, per_run, tiles, crop, steps = (
            [(512, 512), (920, 1380)], [1, 4, 8], 16, args.tiles, 512, 20,
        )  # fmt: skip
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU (dry run)"
    print(f"device: {name}; torch {torch.__version__}")
    engine_speed(device, sizes, batches, per_run)
    assignment_check(device, *(sizes[-1]))
    eilat = shared_data_dir() / "eilatmixx"
    if (eilat / "images").is_dir():
        precision_check(device, load_tiles(eilat, HALF_RES, tiles, 300, 0))
    else:
        print(f"\nprecision check skipped: no EilatMixx tiles at {eilat}")
    stage_two_speed(device, crop, steps)
    return 0


if __name__ == "__main__":
    sys.exit(main())
