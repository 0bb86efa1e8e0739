"""Missing-joint extrapolation: bounded, flagged, never NaN."""

from __future__ import annotations

import numpy as np

from protocol.frames import SKEL_EXTRAPOLATED, SKEL_LOST, SKEL_STALE, SKEL_TRACKED
from puppetry.conditioning import MAX_COORD_M, ConditionerConfig, JointConditioner
from puppetry.human import INDEX

HAND = INDEX["left_hand"]


def moving_body(t: float) -> np.ndarray:
    p = np.tile(np.array([0.0, 0.0, 2.5]), (15, 1)) + np.arange(15)[:, None] * 0.01
    p[HAND, 0] += 0.5 * t  # the hand moves at 0.5 m/s along x
    return p


def test_short_dropout_continues_the_motion_then_settles() -> None:
    cond = JointConditioner(ConditionerConfig(max_extrapolate_s=0.5, velocity_decay_s=0.15))
    fps = 30.0
    for k in range(30):
        out, conf, flags = cond.step(k / fps, moving_body(k / fps), np.ones(15))
        assert flags == SKEL_TRACKED
    last = out[HAND].copy()
    outs = []
    for k in range(30, 60):  # one second of dropout on the hand
        p = moving_body(k / fps)
        p[HAND] = np.nan
        c = np.ones(15)
        c[HAND] = 0.0
        out, conf, flags = cond.step(k / fps, p, c)
        assert np.all(np.isfinite(out)) and conf[HAND] == 0.0
        outs.append((k, out[HAND, 0], flags))
    # continues in the direction of motion, but no further than v * tau
    xs = np.array([x for _, x, _ in outs])
    assert xs[0] > last[0] and np.all(np.diff(xs) >= -1e-12)
    assert xs[-1] - last[0] <= 0.5 * 0.15 + 1e-6
    early = [f for k, _, f in outs if (k - 29) / fps <= 0.5]
    late = [f for k, _, f in outs if (k - 29) / fps > 0.55]
    assert all(f & SKEL_EXTRAPOLATED and not f & SKEL_STALE for f in early)
    assert all(f & SKEL_STALE for f in late)
    # re-acquired: real data again, no flags
    out, _, flags = cond.step(2.0, moving_body(2.0), np.ones(15))
    assert flags == SKEL_TRACKED and np.allclose(out, moving_body(2.0))


def test_lost_performer_and_never_seen_joints_give_no_nan() -> None:
    cond = JointConditioner()
    p = moving_body(0.0)
    p[HAND] = np.nan
    c = np.ones(15)
    c[HAND] = 0
    out, _, flags = cond.step(0.0, p, c)
    assert np.all(np.isfinite(out)) and flags & SKEL_STALE
    assert np.allclose(out[HAND], out[INDEX["left_elbow"]])  # borrowed from its parent
    out, conf, flags = cond.step(0.033, np.full((15, 3), np.nan), np.zeros(15))
    assert flags & SKEL_LOST and np.all(np.isfinite(out)) and not np.any(conf)


def test_a_joint_beyond_any_sensor_range_counts_as_missing() -> None:
    """A finite but absurd coordinate (a valid frame from a hostile publisher, or a source in
    millimetres) is no body: the joint is extrapolated as a missing one, on both the
    all-tracked path and the general one, with full confidence reported nowhere."""
    for far in (MAX_COORD_M * 1.01, -1e300, 1.7e308):
        cond = JointConditioner()
        fps = 30.0
        for k in range(10):
            cond.step_positions(k / fps, moving_body(k / fps).reshape(-1).tolist(), [1.0] * 15)
        p = moving_body(10 / fps)
        p[HAND, 1] = far
        out, flags = cond.step_positions(10 / fps, p.reshape(-1).tolist(), [1.0] * 15)
        assert flags & SKEL_EXTRAPOLATED and abs(out[HAND, 1] - p[INDEX["left_elbow"], 1]) < 1.0
        out, conf, flags = cond.step(11 / fps, p, np.ones(15))  # the general path, twice far
        assert flags & SKEL_EXTRAPOLATED and conf[HAND] == 0.0 and np.all(np.abs(out) < MAX_COORD_M)
        # in range again: used as given
        out, flags = cond.step_positions(12 / fps, moving_body(12 / fps).reshape(-1).tolist(), [1.0] * 15)
        assert flags == SKEL_TRACKED and np.allclose(out, moving_body(12 / fps))
    # A first frame with a far joint: borrowed from its parent, as a never-seen joint is.
    cond = JointConditioner()
    p = moving_body(0.0)
    p[HAND] = 1e6
    out, conf, flags = cond.step(0.0, p, np.ones(15))
    assert flags & SKEL_STALE and conf[HAND] == 0.0
    assert np.allclose(out[HAND], out[INDEX["left_elbow"]])
