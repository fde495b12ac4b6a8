"""Evaluation and the outputs ecologists use: the benchmark, percent cover, uncertainty,
point suggestions and figures."""

from pathlib import Path

# The benchmark's defaults (kept here, import-light, for argument parsing).
DEFAULT_METHODS: tuple[str, ...] = (
    "nearest",
    "random-walker",
    "coralseg",
    "fast-multilevel",
    "feature-nn",
    "feature-xy-nn",
    "plas-single",
    "plas-ensemble",
)
DEFAULT_POINTS: tuple[int, ...] = (10, 25, 50, 100, 300)


def output_paths(out_dir: str | Path, **files: str) -> dict[str, Path]:
    """``{name: out_dir / file}`` for a report's files, with ``out_dir`` created: every writer
    returns the same kind of map, so a caller (a flow, the CLI) can list or upload them."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return {name: out / file for name, file in files.items()}
