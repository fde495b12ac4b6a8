"""Evaluation and the outputs ecologists use: the benchmark, percent cover, uncertainty,
point suggestions and figures."""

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
