"""The layers hold: the library never loads Prefect or the flows, and nothing installs `flows`."""

from __future__ import annotations

import json
import subprocess
import sys

LOADED_MODULES = """
import json, sys
import plas, plas.cli, plas.engine
print(json.dumps(sorted(sys.modules)))
"""


def test_importing_the_library_loads_neither_prefect_nor_the_flows(tmp_path):
    # A fresh interpreter outside the checkout, so only installed packages can be imported.
    done = subprocess.run(
        [sys.executable, "-c", LOADED_MODULES], cwd=tmp_path, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr
    loaded = json.loads(done.stdout)
    assert "plas.engine" in loaded
    layers = ("prefect", "plas_flows", "flows", "distributed")
    assert not [m for m in loaded if m.split(".")[0] in layers]


def test_the_flows_install_as_plas_flows_not_as_a_top_level_flows(tmp_path):
    done = subprocess.run(
        [sys.executable, "-c", "import importlib.util as u; print(u.find_spec('flows'))"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
    )
    assert done.stdout.strip() == "None", done.stdout
    from plas.cli import build_parser

    args = build_parser().parse_args(["run", "catalog.yaml"])
    assert args.handler.__module__ == "plas_flows.cli"
