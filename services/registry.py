"""Service types by name, as launch files refer to them (``type = "replay"``).

Values are ``module:Class`` strings so the supervisor can look a type up without importing
every service's dependencies.
"""

from __future__ import annotations

import importlib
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
    # Test-only node types (supervisor tests); importable wherever the repository is.
    "test.ticker": "tests.nodes_for_tests:TickerNode",
    "test.sink": "tests.nodes_for_tests:SinkNode",
    "test.relay": "tests.nodes_for_tests:RelayNode",
}


def node_class(type_name: str) -> type[Node]:
    """The Node subclass registered as ``type_name``; ValueError listing known types."""
    try:
        target = NODE_TYPES[type_name]
    except KeyError:
        known = ", ".join(sorted(NODE_TYPES))
        raise ValueError(f"unknown service type {type_name!r}; known types: {known}") from None
    module, _, cls = target.partition(":")
    found: type[Node] = getattr(importlib.import_module(module), cls)
    return found
