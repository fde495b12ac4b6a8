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


def _package_imports() -> dict[str, set[str]]:
    """Which of plas's top-level parts (plas.engine, plas.store, ...) each part imports, from
    every import statement in its source, those inside functions included."""
    import ast
    from pathlib import Path

    import plas

    root = Path(plas.__file__).parent
    imports: dict[str, set[str]] = {}
    for path in root.rglob("*.py"):
        part = ".".join(("plas", *path.relative_to(root).with_suffix("").parts[:1]))
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            elif isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            else:
                continue
            for name in names:
                target = ".".join(name.split(".")[:2])
                if name.startswith("plas.") and target != part:
                    imports.setdefault(part, set()).add(target)
    return imports


def test_no_two_parts_of_the_library_import_each_other_even_through_others():
    imports = _package_imports()
    assert "plas.store" in imports["plas.report"]  # the walk sees imports inside functions

    def reaches(start: str, goal: str, seen: set[str]) -> bool:
        for step in imports.get(start, ()):
            if step == goal or (step not in seen and reaches(step, goal, seen | {step})):
                return True
        return False

    cycles = sorted(part for part in imports if reaches(part, part, {part}))
    assert not cycles, f"import cycles through {cycles}: {imports}"
