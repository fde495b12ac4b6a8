"""Label-propagation baselines with the engine's inputs and outputs: (image, Points) -> result.

The benchmark compares the PLAS engine against these on the user's own data; pick them by name
through :mod:`plas.baselines.registry`.
"""

# Names the registry builds (kept here, import-light, for argument parsing).
METHOD_NAMES: tuple[str, ...] = (
    "coralseg",
    "fast-multilevel",
    "nearest",
    "random-walker",
    "feature-nn",
    "feature-xy-nn",
    "ssn",
    "plas-single",
    "plas-ensemble",
)
