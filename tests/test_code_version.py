"""The code version in every cache key follows the source: an edit is a cache miss, no bump."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from plas.cache_keys import cache_key, stable_hash
from plas.version import __version__, code_version, package_dirs, source_digest
from support.suim import SURVEY, ingest, write_catalog

REPO = Path(__file__).resolve().parents[1]


def test_code_version_is_the_release_plus_a_digest_of_the_installed_source():
    assert code_version().startswith(f"{__version__}+src.")
    dirs = package_dirs()
    assert set(dirs) == {"plas", "plas_flows"}
    assert dirs["plas"] == REPO / "plas" and dirs["plas_flows"] == REPO / "flows"
    assert code_version().endswith(source_digest(package_dirs())[:12])


def test_source_digest_changes_with_any_byte_of_any_module(tmp_path):
    package = tmp_path / "plas"
    shutil.copytree(REPO / "plas", package, ignore=shutil.ignore_patterns("__pycache__"))
    before = source_digest({"plas": package})
    (package / "engine" / "assign.py").write_text(
        (package / "engine" / "assign.py").read_text() + "# edited\n"
    )
    assert source_digest({"plas": package}) != before


def test_stable_hash_separates_parts_and_types():
    assert stable_hash("ab", "c") != stable_hash("a", "bc")
    assert stable_hash(np.array([1, 2], np.int32)) != stable_hash(np.array([1, 2], np.int64))
    assert stable_hash({"b": 1, "a": 2}) == stable_hash({"a": 2, "b": 1})
    assert cache_key("mask", "x").startswith("plas-mask-") and cache_key("mask", "x") != cache_key(
        "mask", "y"
    )


PROPAGATE_RUNS = """
import json, sys
import plas
from plas_flows.params import PropagateParams
from plas_flows.propagate import propagate_survey
from plas.version import code_version
import plas_flows
assert plas.__file__.startswith(sys.argv[3]), plas.__file__
assert plas_flows.__file__.startswith(sys.argv[3]), plas_flows.__file__
for _ in range(int(sys.argv[4])):
    summary = propagate_survey(PropagateParams(catalog=sys.argv[1], survey=sys.argv[2]))
    print(json.dumps({**summary.model_dump(), "code_version": code_version()}))
"""


@pytest.mark.slow
def test_edited_engine_code_recomputes_and_unchanged_code_is_all_cache_hits(
    tmp_path, suim_dir, prefect_api
):
    code = tmp_path / "code"
    for folder, package in (("plas", "plas"), ("flows", "plas_flows")):
        shutil.copytree(REPO / folder, code / package, ignore=shutil.ignore_patterns("__pycache__"))
    catalog = write_catalog(tmp_path / "survey", suim_dir, n_images=2, n_workers=1)
    ingest(catalog)
    env = {**os.environ, "PREFECT_API_URL": prefect_api, "PYTHONPATH": str(code)}
    env.pop("PLAS_DASK_SCHEDULER", None)

    def runs(count: int) -> list[dict]:
        done = subprocess.run(
            [sys.executable, "-c", PROPAGATE_RUNS, str(catalog), SURVEY, str(code), str(count)],
            cwd=code,
            env=env,
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert done.returncode == 0, done.stderr[-3000:]
        return [json.loads(line) for line in done.stdout.splitlines() if line.startswith("{")]

    first, unchanged = runs(2)
    assert (first["computed"], first["already_stored"]) == (2, 0)
    assert (
        unchanged["computed"],
        unchanged["shards"],
        unchanged["already_stored"],
    ) == (0, 0, 2)

    assign = code / "plas" / "engine" / "assign.py"
    assign.write_text(
        assign.read_text() + "\n# an edit that changes no behaviour still changes the code\n"
    )
    (edited,) = runs(1)
    assert edited["code_version"] != first["code_version"]
    assert (edited["computed"], edited["shards"], edited["already_stored"]) == (2, 1, 0)
