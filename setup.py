"""Package list for setuptools (everything else is in pyproject.toml).

The repository keeps its Prefect flows in the top-level ``flows/`` folder (deploy/prefect.yaml
names them by file path), but installs them as the package ``plas_flows``: a top-level module
called ``flows`` in site-packages would clash with any other project's.
"""

from setuptools import find_packages, setup

setup(
    packages=[*find_packages(include=["plas", "plas.*"]), "plas_flows"],
    package_dir={"plas_flows": "flows"},
)
