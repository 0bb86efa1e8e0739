"""Service types by name, as launch files refer to them (``type = "replay"``).

Values are ``module:Class`` strings so the supervisor can look a type up without importing
every service's dependencies.

The table holds the product's services only. More types come from the environment:
``PUPPET_NODE_TYPES="name=package.module:Class,other=..."`` adds (or replaces) names for this
process and the services it starts (they inherit the environment). The test suite registers its
small node types so (``tests/conftest.py``); a type given so is imported like any other, from
``sys.path``, so it gives nobody more than ``PYTHONPATH`` already does.
"""

from __future__ import annotations

import importlib
import os
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from services.runtime.node import Node

NODE_TYPES: dict[str, str] = {
    "replay": "services.replay.node:ReplayNode",
    "recorder": "services.recorder.node:RecorderNode",
    "blend": "services.blend.node:BlendNode",
    "mapping": "services.mapping.node:MappingNode",
    "classify": "services.classify.node:ClassifyNode",
    "servo": "services.servo.node:ServoNode",
    "capture": "services.capture.node:CaptureNode",
    "stage": "services.stage.node:StageNode",
}

#: The environment variable that adds node types (see the module docstring).
EXTRA_TYPES_ENV = "PUPPET_NODE_TYPES"


def extra_types(value: str | None = None) -> dict[str, str]:
    """The types ``PUPPET_NODE_TYPES`` (or ``value``) adds; ValueError for a malformed entry."""
    text = os.environ.get(EXTRA_TYPES_ENV, "") if value is None else value
    out: dict[str, str] = {}
    for item in text.split(","):
        if not item.strip():
            continue
        name, eq, target = (p.strip() for p in item.partition("="))
        module, colon, cls = target.partition(":")
        if not (name and eq and module and colon and cls):
            raise ValueError(f"{EXTRA_TYPES_ENV}: {item.strip()!r} is not NAME=package.module:Class")
        out[name] = target
    return out


def node_types() -> dict[str, str]:
    """Every type name this process knows: the table, then ``PUPPET_NODE_TYPES``."""
    return {**NODE_TYPES, **extra_types()}


def node_class(type_name: str) -> type[Node]:
    """The Node subclass registered as ``type_name``; ValueError listing known types."""
    types = node_types()
    try:
        target = types[type_name]
    except KeyError:
        known = ", ".join(sorted(types))
        raise ValueError(f"unknown service type {type_name!r}; known types: {known}") from None
    module, _, cls = target.partition(":")
    found: type[Node] = getattr(importlib.import_module(module), cls)
    return found
