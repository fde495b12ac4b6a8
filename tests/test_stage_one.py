"""Survey-level Stage One (plas.stage_one) without Prefect or Dask, on real SUIM scenes."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from plas.config import EngineConfig, PropagationConfig
from plas.engine.features import build_encoder
from plas.labels.points import Points
from plas.stage_one import (
    ImageJob,
    OutcomeTally,
    SurveyStore,
    plan_survey,
    propagate_jobs,
    quarantine_outcomes,
    split_ranges,
)
from plas.store.masks import MaskStore
from plas.store.parquet import read_quarantine

pytestmark = pytest.mark.usefixtures("one_torch_thread")
CONFIG = PropagationConfig(ensemble=False, engine=EngineConfig(max_side=96, max_steps=5))


def points(n: int, height: int = 440, width: int = 470, seed: int = 0) -> Points:
    """Points inside every SUIM scene (the smallest is 480 x 448)."""
    rng = np.random.default_rng(seed)
    return Points(rng.integers(0, height, n), rng.integers(0, width, n), rng.integers(0, 3, n))


def test_bad_images_are_quarantined_the_rest_stored_and_a_rerun_skips_them(tmp_path, suim_dir):
    sources = sorted((suim_dir / "images").glob("*.jpg"))[:3]
    for source in sources:
        shutil.copy(source, tmp_path / source.name)
    good, outside, broken = (tmp_path / s.name for s in sources)
    broken.write_bytes(b"\xff\xd8\xff truncated jpeg")
    far = Points(np.array([5, 100_000]), np.array([5, 5]), np.array([0, 1]))  # off the image
    jobs = [
        ImageJob("good", "good", str(good), points(30), key="key-good"),
        ImageJob("outside", "outside", str(outside), far, key="key-outside"),
        ImageJob("broken", "broken", str(broken), points(30), key="key-broken"),
        ImageJob("empty", "empty", str(good), Points.empty(), key="key-empty"),
    ]
    root = str(tmp_path / "var")
    sink = SurveyStore(root, "suim", attrs={"method": "plas-single"})
    encoder = build_encoder(CONFIG.engine)

    outcomes = propagate_jobs(jobs, CONFIG, sink, encoder=encoder, batch_size=4)
    status = {o.image_id: o.status for o in outcomes}
    assert status == {"good": "computed", "outside": "quarantined", "broken": "quarantined",
                      "empty": "no_points"}  # fmt: skip
    reasons = {o.image_id: o.reason for o in outcomes if o.status == "quarantined"}
    assert all(reasons.values())
    store = MaskStore(root)
    assert store.has("suim", "good") and not store.has("suim", "outside")
    assert store.attrs("suim", "good")["cache_key"] == "key-good"
    mask, agreement = store.read("suim", "good")
    assert mask.shape == (448, 480) and agreement is not None
    tally = OutcomeTally.of(outcomes[:2]) + OutcomeTally.of(outcomes[2:])
    assert tally.counts["quarantined"] == 2 and tally.counts["computed"] == 1
    assert tally.computed_seconds == sum(o.seconds for o in outcomes) > 0
    assert quarantine_outcomes(root, "suim", tally.quarantined) == 2
    assert set(read_quarantine(root, "suim")["item"]) == {"outside", "broken"}

    plan = plan_survey(root, "suim", jobs, overwrite=False)  # only "good" is stored, first
    assert (plan.images, plan.points, plan.pending, plan.pending_images) == (
        4,
        62,
        (range(1, 4),),
        3,
    )
    assert plan_survey(root, "suim", jobs, overwrite=True).pending == (range(4),)

    again = propagate_jobs(jobs, CONFIG, sink, encoder=encoder, batch_size=4)
    assert {o.image_id: o.status for o in again}["good"] == "already_stored"
    rekeyed = [ImageJob("good", "good", str(good), points(30), key="key-changed")]
    (recomputed,) = propagate_jobs(rekeyed, CONFIG, sink, encoder=encoder)
    assert recomputed.status == "computed"
    assert store.attrs("suim", "good")["cache_key"] == "key-changed"


def test_job_positions_split_into_groups_of_at_most_the_size_in_order():
    spans = (range(0, 5), range(7, 9))
    assert split_ranges(spans, 3) == [(range(0, 3),), (range(3, 5), range(7, 8)), (range(8, 9),)]
    assert split_ranges(spans, 10) == [spans]
    assert split_ranges((), 4) == []
