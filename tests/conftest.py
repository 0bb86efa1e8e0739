"""Test-suite setup: the suite's own node types (:mod:`tests.nodes_for_tests`).

The service registry knows the product's services only; the supervisor tests' launch files
name ``test.ticker``, ``test.sink`` and ``test.relay``, which are registered here through
``PUPPET_NODE_TYPES`` (:mod:`services.registry`). It is set in this process's environment, so
the supervisors, services and ``puppet`` commands the tests start know them too.
"""

from __future__ import annotations

import os

from services.registry import EXTRA_TYPES_ENV

TEST_NODE_TYPES = {
    "test.ticker": "tests.nodes_for_tests:TickerNode",
    "test.sink": "tests.nodes_for_tests:SinkNode",
    "test.relay": "tests.nodes_for_tests:RelayNode",
}

os.environ[EXTRA_TYPES_ENV] = ",".join(
    p for p in (os.environ.get(EXTRA_TYPES_ENV, ""), *(f"{k}={v}" for k, v in TEST_NODE_TYPES.items())) if p
)
