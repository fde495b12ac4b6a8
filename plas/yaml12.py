"""YAML read with the YAML 1.2 core schema's scalars, not PyYAML's YAML 1.1 ones.

YAML 1.1 (PyYAML's default) reads ``Off``, ``On``, ``Yes``, ``No``, ``Y`` and ``N`` as booleans,
``01`` as an octal number and ``2008-04-15`` as a date. CoralNet uses ``Off`` as a label code, so a
catalogue must read such scalars as the strings they are. Here only ``true``/``false`` (in the
three spellings YAML 1.2 allows) are booleans, only canonical decimals (``0``, ``-7``, ``300``, no
leading zeros) are integers, and dates stay strings for the schema to parse.
"""

from __future__ import annotations

import re
from typing import Any

import yaml

BOOL = re.compile(r"^(?:true|True|TRUE|false|False|FALSE)$")
INT = re.compile(r"^[-+]?(?:0|[1-9][0-9]*)$")
FLOAT = re.compile(
    r"^(?:[-+]?(?:\.[0-9]+|[0-9]+\.[0-9]*)(?:[eE][-+]?[0-9]+)?"
    r"|[-+]?[0-9]+[eE][-+]?[0-9]+|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))$"
)
# The YAML 1.1 resolvers replaced here; null, merge keys and the rest are the same in 1.2.
REPLACED = {
    "tag:yaml.org,2002:bool",
    "tag:yaml.org,2002:int",
    "tag:yaml.org,2002:float",
    "tag:yaml.org,2002:timestamp",
}


class Yaml12Loader(yaml.SafeLoader):
    """SafeLoader whose implicit booleans, integers and floats follow the YAML 1.2 core schema."""

    yaml_implicit_resolvers = {
        first: [(tag, regexp) for tag, regexp in resolvers if tag not in REPLACED]
        for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
    }

    def construct_yaml_bool(self, node: yaml.ScalarNode) -> bool:
        return self.construct_scalar(node).lower() == "true"

    def construct_yaml_int(self, node: yaml.ScalarNode) -> int:
        return int(self.construct_scalar(node))


Yaml12Loader.add_implicit_resolver("tag:yaml.org,2002:bool", BOOL, list("tTfF"))
Yaml12Loader.add_implicit_resolver("tag:yaml.org,2002:int", INT, list("-+0123456789"))
Yaml12Loader.add_implicit_resolver("tag:yaml.org,2002:float", FLOAT, list("-+.0123456789"))
Yaml12Loader.add_constructor("tag:yaml.org,2002:bool", Yaml12Loader.construct_yaml_bool)
Yaml12Loader.add_constructor("tag:yaml.org,2002:int", Yaml12Loader.construct_yaml_int)


def load_yaml(text: str) -> Any:
    """Parse one YAML document with YAML 1.2 scalars (see the module docstring)."""
    return yaml.load(text, Loader=Yaml12Loader)
