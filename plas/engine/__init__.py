"""Stage One: Point Label Aware Superpixels (Raine et al., RA-L 2022), batched and vectorised.

The pipeline (:mod:`plas.engine.pipeline`) runs, per image: features (:mod:`.features`) ->
superpixel centres optimised for every ensemble member at once (:mod:`.superpixels`) -> hard,
connected segments (:mod:`.assign`) -> labels spread into segments (:mod:`.propagate`) -> the
members' per-pixel vote (:mod:`.ensemble`).
"""
