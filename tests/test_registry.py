"""The service registry knows the product's services only; more types come from the
environment (``PUPPET_NODE_TYPES``), which is how the test suite adds its own (conftest.py)."""

from __future__ import annotations

import pytest

from services import registry
from services.runtime.node import Node


def test_the_table_names_no_test_module() -> None:
    assert all(not t.startswith("test") for t in registry.NODE_TYPES)
    assert all(not v.startswith("tests.") for v in registry.NODE_TYPES.values())


def test_the_suite_registers_its_types_through_the_environment() -> None:
    from tests import nodes_for_tests

    assert registry.node_class("test.ticker") is nodes_for_tests.TickerNode
    assert issubclass(registry.node_class("test.relay"), Node)
    assert registry.node_types()["replay"] == registry.NODE_TYPES["replay"]


def test_extra_types_parsing() -> None:
    assert registry.extra_types("") == {}
    assert registry.extra_types(" a = m.n:C , ,b=x:Y") == {"a": "m.n:C", "b": "x:Y"}
    for bad in ("a", "a=m.n", "=m:C", "a=:C", "a=m:"):
        with pytest.raises(ValueError, match="NAME=package.module:Class"):
            registry.extra_types(bad)


def test_an_unknown_type_lists_the_known_ones(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(registry.EXTRA_TYPES_ENV, "")
    with pytest.raises(ValueError, match="known types: blend, capture") as err:
        registry.node_class("test.ticker")
    assert "test." not in str(err.value).split("known types:")[1]
