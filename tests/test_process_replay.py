"""Process replay: each puppetry service core, driven by a recorded take, against stored outputs.

See ``tests/process_replay.py`` for the fixtures and how to regenerate them
(``--update-refs``). These tests never write the references.
"""

from __future__ import annotations

from typing import Any

import pytest

from protocol import frames as f
from tests import process_replay as pr


@pytest.fixture(scope="module")
def frames() -> list[f.Skeleton]:
    """The take as the capture service publishes it (conditioned once, there)."""
    return pr.condition(pr.load_input())


@pytest.fixture(scope="module")
def refs() -> dict[str, list[Any]]:
    return pr.load_refs()


def _check(topic: str, expected: list[Any], got: list[Any]) -> None:
    m = pr.compare_streams(topic, expected, got)
    assert m is None, f"{m}\n(if this change is intended: python tests/process_replay.py --update-refs)"


def test_fixtures_are_small_and_cover_the_take(frames: list[f.Skeleton], refs: dict[str, list[Any]]) -> None:
    total = sum(p.stat().st_size for p in pr.DATA.iterdir())
    assert total < 4 * 1024 * 1024, f"puppetry fixtures take {total / 1e6:.1f} MB"
    seqs = [sk.seq for sk in frames]
    assert seqs == list(range(len(frames))) and len(frames) >= 600  # 20 s or more at 30 Hz
    assert any(min(sk.conf) < 0.3 for sk in frames), "the take should exercise missing joints"
    for topic in pr.OUTPUT_TOPICS:
        assert [x.seq for x in refs[topic]] == seqs, f"{topic}: references miss frames"
    # The take shows the classifier switching between cycles, not one class throughout.
    active = {s.active for s in refs["classify.state"]}
    assert {-1, 0, 1, 2} <= active, f"active classes seen: {sorted(active)}"


def test_mapping_matches_references(frames: list[f.Skeleton], refs: dict[str, list[Any]]) -> None:
    _check("mapping.direct", refs["mapping.direct"], pr.run_mapping(frames))


def test_classify_matches_references(frames: list[f.Skeleton], refs: dict[str, list[Any]]) -> None:
    coupled, states = pr.run_classify(frames)
    _check("classify.coupled", refs["classify.coupled"], coupled)
    _check("classify.state", refs["classify.state"], states)


def test_blend_matches_references_from_lockstep_and_from_reference_inputs(
    frames: list[f.Skeleton], refs: dict[str, list[Any]]
) -> None:
    got = pr.run_all(frames)["creature.pose"]
    _check("creature.pose", refs["creature.pose"], got)
    assert not any(p.flags & f.POSE_PARTIAL for p in got), "lockstep blend must join every frame"
    # The blend core alone, fed the stored mapping and classify outputs, reproduces its own.
    again = pr.run_blend(refs["mapping.direct"], refs["classify.coupled"])
    _check("creature.pose", refs["creature.pose"], again)


def test_a_changed_output_is_reported_with_frame_topic_and_field(refs: dict[str, list[Any]]) -> None:
    # The comparison itself: a value off by more than the tolerance is found and named.
    import copy

    got = copy.deepcopy(refs["mapping.direct"])
    got[123].values[4] += 1e-6
    got[500].values[0] += 1e-6
    m = pr.compare_streams("mapping.direct", refs["mapping.direct"], got)
    assert m is not None and (m.index, m.seq, m.field, m.total) == (123, 123, "values[4]", 2)
    assert "mapping.direct: frame 123 (seq 123) differs in values[4]" in str(m)
    got[123].values[4] -= 1e-6 - 1e-12  # within tolerance now
    m = pr.compare_streams("mapping.direct", refs["mapping.direct"], got)
    assert m is not None and m.index == 500
    flags = copy.deepcopy(refs["classify.state"])
    flags[7].active = 2
    m = pr.compare_streams("classify.state", refs["classify.state"], flags)
    assert m is not None and m.field == "active"
    m = pr.compare_streams("creature.pose", refs["creature.pose"], refs["creature.pose"][:-3])
    assert m is not None and m.field == "frame count" and m.total == 3
