"""Point Label Aware Superpixels: sparse coral-reef point labels to dense masks.

The public entry point for Stage One is :func:`plas.propagate`; everything else lives in
sub-packages named after what they do (``engine``, ``labels``, ``store``, ``segment`` ...).
"""

from plas.version import __version__

__all__ = ["__version__", "propagate"]


def __getattr__(name: str):
    # Lazy so that `import plas` (for the CLI, or a catalogue read) does not pay for torch.
    if name == "propagate":
        from plas.engine.pipeline import propagate

        return propagate
    raise AttributeError(name)
