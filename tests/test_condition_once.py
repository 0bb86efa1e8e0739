"""Issue 15 item 1: a frame is conditioned once, in capture, and says so on the wire.

Capture publishes ``Skeleton.age_s`` (per joint, seconds since it was observed); mapping and
classify take the positions as given (:class:`puppetry.conditioning.PositionGuard`): a frame
of an old recording (no ``age_s``) still has its low-confidence joints treated as missing, and a
non-finite joint never reaches the math (held, or the frame refused, with a counted reason).
"""

from __future__ import annotations

import math
import warnings

import msgspec
import numpy as np
import pytest

from hw.sources.replay import raw_from_frame
from protocol import codec
from protocol import frames as f
from puppetry.conditioning import MAX_COORD_M, ConditionerConfig, JointConditioner, PositionGuard
from puppetry.human import NUM_JOINTS
from services.capture.node import CaptureConfig, CaptureCore
from services.classify.node import ClassifyNode
from services.mapping.node import MappingNode
from tests import process_replay as pr

S = 1_000_000_000


def _skel(pos: np.ndarray, conf: np.ndarray, **kw: object) -> f.Skeleton:
    return f.Skeleton(pos=pos.reshape(-1).tolist(), conf=conf.tolist(), **kw)  # type: ignore[arg-type]


def test_age_s_is_append_only_and_validated() -> None:
    pos, conf = np.zeros((NUM_JOINTS, 3)), np.ones(NUM_JOINTS)
    # A frame from before the field (no key at all) decodes, with no estimate information.
    old = msgspec.msgpack.encode({"kind": "skeleton", "seq": 1, "pos": pos.reshape(-1).tolist(),
                                  "conf": conf.tolist(), "flags": 1})
    fr = codec.decode_strict(old, f.Skeleton)
    assert fr.age_s == [] and not fr.conditioned
    new = _skel(pos, conf, age_s=[0.0] * NUM_JOINTS)
    assert codec.decode_strict(codec.encode(new), f.Skeleton).conditioned
    for bad in ([0.0] * 3, [-0.1] + [0.0] * 14, [math.nan] + [0.0] * 14):
        with pytest.raises(f.FrameError):
            _skel(pos, conf, age_s=bad)


def test_conditioner_ages_observed_missing_and_never_seen() -> None:
    cond = JointConditioner(ConditionerConfig(max_extrapolate_s=0.5))
    p = np.tile(np.arange(3.0), (NUM_JOINTS, 1))
    c = np.ones(NUM_JOINTS)
    c0 = c.copy()
    c0[3] = 0.0  # joint 3 never seen in the first frame
    cond.step(1.0, p, c0)
    a = cond.ages(1.0)
    assert a[3] == 0.0 and not a.any()  # never seen, but the history began just now
    cond.step(1.1, p, c0)
    assert cond.ages(1.1)[3] == pytest.approx(0.1) and cond.ages(1.1).sum() == pytest.approx(0.1)
    cond.step(1.2, p, c)
    assert not cond.ages(1.2).any()  # every joint observed (the all-tracked path too)
    cond.step(1.3, p, c)
    assert not cond.ages(1.3).any()
    c5 = c.copy()
    c5[5] = 0.1  # below min_conf: missing
    for k, t in enumerate((1.4, 1.5, 2.2)):
        cond.step(t, p, c5)
        assert cond.ages(t)[5] == pytest.approx(t - 1.3) and np.count_nonzero(cond.ages(t)) == 1, k


def test_capture_frames_carry_ages_and_estimates_have_conf_0() -> None:
    raw = pr.load_input()
    out = pr.condition(raw)
    assert len(out) == len(raw)
    est = 0
    for r, o in zip(raw, out):
        age, conf = np.array(o.age_s), np.array(o.conf)
        assert o.conditioned and np.all(np.isfinite(o.pos))
        np.testing.assert_array_equal(age > 0, np.array(r.conf) < 0.3)
        np.testing.assert_array_equal(conf == 0, age > 0)
        est += int(np.count_nonzero(age))
        # Observed joints are the recorded ones, untouched.
        obs = np.repeat(age == 0, 3)
        np.testing.assert_array_equal(np.array(o.pos)[obs], np.array(r.pos)[obs])
        assert bool(o.flags & f.SKEL_EXTRAPOLATED) == bool(age.any())
    assert est > 100


def test_lost_frames_age_every_joint() -> None:
    core = CaptureCore(CaptureConfig(source="replay", lost_timeout_s=0.5, lost_rate_hz=2.0))
    sk = pr.load_input()[0]
    core.step(S, [raw_from_frame(sk, S, "t")])
    out = core.step(2 * S, [])
    assert len(out) == 1
    lost = out[0][1]
    assert isinstance(lost, f.Skeleton) and lost.flags & f.SKEL_LOST
    assert lost.age_s == pytest.approx([1.0] * NUM_JOINTS)


def test_a_recording_of_capture_replays_as_missing_where_it_was_estimated() -> None:
    out = pr.condition(pr.load_input())
    fr = next(o for o in out if any(a > 0 for a in o.age_s))
    raw = raw_from_frame(fr, 0, "t")
    np.testing.assert_array_equal(~raw.valid, np.array(fr.age_s) > 0)


def test_mapping_and_classify_take_conditioned_positions_as_given() -> None:
    frames = pr.condition(pr.load_input())
    mapping, classify, _ = pr.make_cores()
    for sk in frames[:200]:
        pos, reason = mapping.guard.step(sk.pos, sk.conf, sk.age_s)
        assert reason == "" and pos is not None
        np.testing.assert_array_equal(pos.reshape(-1), sk.pos)
    assert mapping.guard.legacy_held == mapping.guard.nan_held == 0
    assert not hasattr(mapping, "conditioner") and not hasattr(classify, "conditioner")


def test_old_recordings_still_treat_low_confidence_as_missing() -> None:
    g = PositionGuard()
    p = np.tile([0.0, 1.0, 2.0], (NUM_JOINTS, 1))
    c = np.ones(NUM_JOINTS)
    got, reason = g.step(p.reshape(-1).tolist(), c.tolist(), [])
    assert reason == "" and got is not None
    q = p + 1.0
    c2 = c.copy()
    c2[4] = 0.0  # missing in an old recording: its (meaningless) position is not used
    got, reason = g.step(q.reshape(-1).tolist(), c2.tolist(), [])
    assert reason == "" and got is not None
    np.testing.assert_array_equal(got[4], p[4])
    np.testing.assert_array_equal(np.delete(got, 4, 0), np.delete(q, 4, 0))
    assert g.legacy_held == 1
    # The same frame, conditioned (age_s present): its estimate is used as given.
    got, _ = g.step(q.reshape(-1).tolist(), c2.tolist(), [0.0] * 4 + [0.1] + [0.0] * 10)
    assert got is not None
    np.testing.assert_array_equal(got, q)


def _nan_frame(sk: f.Skeleton, joint: int) -> f.Skeleton:
    bad = msgspec.structs.replace(sk)
    bad.pos = list(sk.pos)
    bad.pos[3 * joint + 1] = math.nan  # changed after validation: nothing on the wire can
    return bad


def _far_frame(sk: f.Skeleton, joint: int, value: float) -> f.Skeleton:
    """``sk`` with one joint's y at ``value``: finite, so valid on the wire, but no body."""
    bad = msgspec.structs.replace(sk)
    bad.pos = list(sk.pos)
    bad.pos[3 * joint + 1] = value
    return codec.FrameDecoder().decode("capture.skeleton", codec.encode(bad))


@pytest.mark.parametrize("node_cls", [MappingNode, ClassifyNode])
def test_a_nan_joint_never_reaches_the_math(node_cls: type) -> None:
    frames = pr.condition(pr.load_input())[:40]
    node = node_cls("n", node_cls.Config(profile=str(pr.PROFILE)))
    # First frame NaN: nothing to hold, refused and counted.
    assert node.on_frame("capture.skeleton", _nan_frame(frames[0], 2), 0) == []
    assert node.refusals["nan-joint"] == 1
    for sk in frames[1:20]:
        assert node.on_frame("capture.skeleton", sk, 0)
    # Later: held at its last usable position, the frame published, counted.
    out = node.on_frame("capture.skeleton", _nan_frame(frames[20], 7), 0)
    assert out and node.refusals["nan-joint-held"] == 1
    for _topic, fr in out:
        for name in ("values", "mask", "fill"):
            assert all(math.isfinite(v) for v in getattr(fr, name, []))


@pytest.mark.parametrize("node_cls", [MappingNode, ClassifyNode])
def test_a_joint_beyond_any_sensor_range_never_reaches_the_math(node_cls: type) -> None:
    """A valid frame (it decodes) with a joint at 1e300 m: overflowed the features before
    (squared in a window deviation). Now as a NaN joint: refused with nothing to hold, held
    later, counted by reason, and no floating-point warning anywhere on the way."""
    frames = pr.condition(pr.load_input())[:40]
    node = node_cls("n", node_cls.Config(profile=str(pr.PROFILE)))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an overflow or invalid-value RuntimeWarning fails
        assert node.on_frame("capture.skeleton", _far_frame(frames[0], 2, 1e300), 0) == []
        assert node.refusals["far-joint"] == 1
        for sk in frames[1:20]:
            assert node.on_frame("capture.skeleton", sk, 0)
        for k, value in enumerate((1e300, -1.7e308, 2 * MAX_COORD_M)):
            out = node.on_frame("capture.skeleton", _far_frame(frames[20 + k], 7, value), 0)
            assert out and node.refusals["far-joint-held"] == k + 1
            for _topic, fr in out:
                for name in ("values", "mask", "fill"):
                    assert all(abs(v) < 1e6 for v in getattr(fr, name, []))
        for sk in frames[23:40]:
            assert node.on_frame("capture.skeleton", sk, 0)
    assert node.core.guard.far_held == 3 and node.core.guard.nan_held == 0
