"""One DOF-set rule (issue 15 item 5): :func:`puppetry.rig.dofs.dof_set_id` is what the
profile, the servo, the stage, the design recorder and the renderer stamp or expect, and its
strings are the ones they computed before it existed (the ids in recorded takes stay valid)."""

from __future__ import annotations

import hashlib
from types import SimpleNamespace

import pytest

from puppetry.creatures import NAMES, CreatureUnavailableError, load_creature
from puppetry.profile import Profile
from puppetry.rig.dofs import dof_set_id

#: The ids of the built-in creatures' own DOF lists, as every copy of the rule computed them.
BUILT_IN = {
    "dinosaur": "dinosaur-3caa9902",
    "mammoth": "mammoth-eed7853a",
    "shark": "shark-24ec710a",
    "spider": "spider-48871037",
    "fox": "fox-30bd543a",
}


def _old_rule(creature: str, names: list[str]) -> str:
    """The rule as it was written five times before."""
    return f"{creature}-{hashlib.sha256(chr(10).join(names).encode()).hexdigest()[:8]}"


def test_every_built_in_creature_is_listed() -> None:
    assert set(BUILT_IN) == set(NAMES)


@pytest.mark.parametrize("name", sorted(BUILT_IN))
def test_built_in_ids_are_unchanged(name: str) -> None:
    try:
        creature = load_creature(name)
    except CreatureUnavailableError as exc:  # the Fox without its Fox.glb (../shared/data/fox)
        pytest.fail(f"shared test data missing: {exc}")
    names = list(creature.dof_names)
    assert dof_set_id(name, names) == BUILT_IN[name] == _old_rule(name, names)
    # The profile's property, on a stand-in (a fitted profile is not needed for the rule).
    stand_in = SimpleNamespace(creature=name, dof_names=names)
    assert Profile.dof_set.fget(stand_in) == BUILT_IN[name]  # type: ignore[attr-defined]
    from services.cli.design_record import dof_set_id as recorder_id

    assert recorder_id(creature) == BUILT_IN[name]


def test_order_and_names_matter() -> None:
    names = ["a", "b", "c"]
    assert dof_set_id("x", names) == _old_rule("x", names)
    assert dof_set_id("x", tuple(names)) == dof_set_id("x", names)
    assert dof_set_id("x", ["b", "a", "c"]) != dof_set_id("x", names)
    assert dof_set_id("x", ["a", "b"]) != dof_set_id("x", names)
    assert dof_set_id("y", names).startswith("y-") and dof_set_id("y", names)[2:] == dof_set_id("x", names)[2:]
    assert dof_set_id("x", []) == _old_rule("x", [])


def test_servo_without_a_profile_uses_the_rule() -> None:
    """A servo given a puppet file and no profile expects the built-in creature's id."""
    from hw.dynamixel.puppet_file import load_puppet
    from services.servo.node import ServoServiceConfig, _dof_info
    from tests.test_servo import MAMMOTH

    puppet = load_puppet(MAMMOTH)
    names, dof_set, _, _ = _dof_info(ServoServiceConfig(puppet=str(MAMMOTH)), puppet)
    assert dof_set == dof_set_id("mammoth", names) == BUILT_IN["mammoth"]
