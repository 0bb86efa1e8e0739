"""Eq. 7 blending, smoothing, clamping and the blend service's join by seq."""

from __future__ import annotations

import numpy as np
import pytest

from protocol import frames as f
from puppetry.blending import Blender, blend_eq7
from services.blend.node import BlendConfig, BlendCore

LO, HI = np.array([-1.0, -1.0, -1.0]), np.array([1.0, 1.0, 1.0])
MS = 1_000_000


def test_eq7_masks_and_weights() -> None:
    yd, ym = np.array([0.0, 0.0, 0.0]), np.array([1.0, 1.0, 1.0])
    m = np.array([1.0, 0.5, 0.0])
    assert np.allclose(blend_eq7(yd, ym, m, 1.0), [1.0, 0.5, 0.0])
    assert np.allclose(blend_eq7(yd, ym, m, 0.5), [0.5, 0.25, 0.0])
    assert np.allclose(blend_eq7(yd, None, None, 1.0), yd)


def test_blender_smooths_and_clamps() -> None:
    b = Blender(LO, HI, weights=(0.5, 0.3, 0.2))
    assert np.allclose(b.step(np.array([0.0, 0.0, 5.0])), [0.0, 0.0, 1.0])  # clamped
    out = b.step(np.array([1.0, 0.0, 0.0]))
    assert np.allclose(out[0], 0.5 / 0.8)  # weights renormalised over the available history
    noisy = [b.step(np.array([0.2 * (-1) ** k, 0.0, 0.0]))[0] for k in range(20)]
    assert max(abs(x) for x in noisy[5:]) < 0.2  # alternating noise is attenuated


def core(timeout_ms: float = 30.0) -> BlendCore:
    return BlendCore("rig-1", LO, HI, BlendConfig(profile="-", join_timeout_ms=timeout_ms, smoothing=[1.0]))


def d(seq: int, v: float = 0.0, flags: int = 0) -> f.DirectPose:
    return f.DirectPose(seq=seq, src_t_ns=1000 + seq, dof_set="rig-1", values=[v] * 3, flags=flags)


def c(seq: int, v: float = 1.0, w: float = 1.0) -> f.CoupledPose:
    return f.CoupledPose(seq=seq, dof_set="rig-1", values=[v] * 3, active=0, weight=w, mask=[1.0, 0.0, 1.0])


def test_join_by_seq_in_order_with_src_time() -> None:
    k = core()
    assert k.add_direct(d(0), 0) == []  # waits for its partner
    out = k.add_coupled(c(0), 1 * MS)
    assert [p.seq for p in out] == [0] and out[0].src_t_ns == 1000
    assert out[0].values == [1.0, 0.0, 1.0] and out[0].flags == 0
    # coupled first, then direct
    assert k.add_coupled(c(1), 2 * MS) == []
    assert [p.seq for p in k.add_direct(d(1), 3 * MS)] == [1]
    assert k.joined == 2 and k.partial == 0


def test_timeout_blends_with_what_it_has_and_counts() -> None:
    k = core(timeout_ms=30)
    k.add_direct(d(0), 0)
    k.add_coupled(c(0), 0)
    assert k.add_direct(d(1, v=0.5), 10 * MS) == []
    assert k.next_deadline() == 40 * MS
    assert k.flush(39 * MS) == []
    out = k.flush(40 * MS)
    assert [p.seq for p in out] == [1] and out[0].flags & f.POSE_PARTIAL
    assert out[0].values == [1.0, 0.5, 1.0]  # the last coupling state is held for the frame
    assert k.partial == 1
    # a coupled pose that arrives after its direct was emitted is discarded
    assert k.add_coupled(c(1), 41 * MS) == [] and k.late == 1


def test_later_frames_wait_behind_an_earlier_one() -> None:
    k = core(timeout_ms=30)
    k.add_direct(d(5), 0)
    k.add_direct(d(6), 1 * MS)
    assert [p.seq for p in k.add_coupled(c(6), 2 * MS)] == []  # 5 still waiting
    assert [p.seq for p in k.add_coupled(c(5), 3 * MS)] == [5, 6]


def test_wrong_rig_and_hold_flags() -> None:
    k = core()
    bad = f.DirectPose(seq=0, dof_set="other-rig", values=[0.0] * 3)
    assert k.add_direct(bad, 0) == [] and k.wrong_rig == 1
    short = f.DirectPose(seq=0, dof_set="rig-1", values=[0.0] * 2)
    assert k.add_direct(short, 0) == [] and k.wrong_rig == 2
    k.add_direct(d(0, flags=f.SKEL_LOST), 0)
    out = k.flush(100 * MS)
    assert out[0].flags & f.POSE_HOLD and out[0].flags & f.POSE_PARTIAL


@pytest.mark.parametrize("v", [5.0, -7.0])
def test_outputs_never_leave_the_ranges(v: float) -> None:
    k = core()
    k.add_direct(d(0, v=v), 0)
    out = k.add_coupled(c(0, v=v), 0)
    assert all(-1.0 <= x <= 1.0 for x in out[0].values)
