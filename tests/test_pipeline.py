"""The whole puppetry pipeline under the supervisor: capture (replay) -> mapping, classify, blend -> recorder.

Real processes on the real bus: a capture service with ``source = "replay"`` (as
launch/demo.toml runs it) plays a slice of the process-replay input at real time (30 Hz,
restamped like a live capture), once, conditioning it (the one place, issue 15), and its end
shuts the stack down. The recorder, started before the capture, keeps everything. Then: no frame
is lost on any topic, the skeletons are the input's where observed and capture's estimates where
not (``age_s`` says which), and every output equals what the cores compute in-process, in
lockstep, from the very skeleton frames the stack received (same values within 1e-9, same seq,
flags, classes and frame indices; publish times naturally differ), and the blend never had to
run without a partner.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from protocol import frames as f
from protocol.recording import RecordingReader, write_frames
from tests import process_replay as pr
from tests.faultstack import pipeline_launch
from tests.helpers import private_run_base
from tests.test_supervisor import Stack

#: 16 s of the input: rest, the walk's onset and offset, free motion, the ear flap's onset.
SLICE_FRAMES = 480


@pytest.fixture
def base(monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """A short private directory (ipc:// paths stay under 100 chars) as PUPPET_RUN_BASE."""
    with private_run_base(monkeypatch, "pl-") as d:
        yield d


def test_pipeline_under_supervisor_loses_nothing_and_equals_lockstep(base: Path) -> None:
    frames = pr.load_input()[:SLICE_FRAMES]
    # The synthetic take starts at time 0, and the replay leaves a zero src_t_ns alone (zero
    # means "no source time"), so start the slice's clock at 1 s for every frame to carry one.
    for sk in frames:
        sk.t_ns += 1_000_000_000
        sk.src_t_ns += 1_000_000_000
    take, out = base / "take.mcap", base / "out.mcap"
    write_frames(take, [("capture.skeleton", sk) for sk in frames])
    # Every consumer is up and subscribed before the first frame leaves; the replay's end
    # (no loop) shuts the stack down.
    launch = pipeline_launch(
        None, recording=out, take=take, name="pipeline", heartbeat_s=0.25,
        heartbeat_timeout_s=3.0, start_timeout_s=10.0, stop_timeout_s=3.0,
        wait_subscribers_s=5.0, replay={"speed": 1.0, "loop": False},
        replay_extra='on_exit = "shutdown"\nrestart = "never"', capture=True,
        # Equality with the lockstep run needs every pose joined with its partner: on a loaded
        # machine classify can lag the 30 ms default by more, and the blend (rightly) goes on
        # without it. The join itself, timeout included, is tested in test_blend.py.
        # The lockstep references run with the rest-pose auto-calibration off (process_replay).
        configs={"blend": {"join_timeout_ms": 1000.0}, "mapping": {"auto_calibrate": False},
                 "classify": {"auto_calibrate": False}},
    )
    stack = Stack(base, "pipeline", launch)
    try:
        # Bounded: 16 s of real-time replay plus start-up and an orderly stop.
        assert stack.wait_exit(SLICE_FRAMES / 30.0 + 20.0) == 0, stack.stderr()[-4000:]
    finally:
        stack.cleanup()
    got: dict[str, list[Any]] = {t: [] for t in ("capture.skeleton", *pr.OUTPUT_TOPICS)}
    with RecordingReader(out) as reader:
        assert not reader.info().truncated
        for topic, _, fr in reader.frames(list(got)):
            got[topic].append(fr)
    seqs = list(range(SLICE_FRAMES))
    for topic, stream in got.items():
        # Recorded in arrival order; each topic's publisher sends in seq order.
        assert [x.seq for x in stream] == seqs, (
            f"{topic}: {len(stream)} of {SLICE_FRAMES} frames recorded; "
            f"missing seqs {sorted(set(seqs) - {x.seq for x in stream})[:10]}"
        )
    # Capture restamped the times and conditioned once: observed joints are the input's, the
    # missing ones its estimates (close to the lockstep conditioning: the restamped times carry
    # the capture loop's own jitter), and every frame says which (age_s).
    lockstep = pr.condition(frames)
    for sk, g, c in zip(frames, got["capture.skeleton"], lockstep):
        assert g.src_t_ns > 0 and g.conditioned and g.flags & f.SKEL_TRACKED
        est = np.array(g.age_s) > 0
        np.testing.assert_array_equal(est, np.array(sk.conf) < 0.3)
        pos, want = np.array(g.pos).reshape(-1, 3), np.array(sk.pos).reshape(-1, 3)
        np.testing.assert_array_equal(pos[~est], want[~est])
        assert np.abs(pos[est] - np.array(c.pos).reshape(-1, 3)[est]).max(initial=0.0) < 0.05
        assert g.flags == c.flags, g.seq
    # Outputs equal the lockstep run on the received frames (t_ns = publish times, not compared).
    partial = sum(1 for p in got["creature.pose"] if p.flags & f.POSE_PARTIAL)
    assert partial == 0, f"{partial} creature poses blended without their coupled partner"
    expected = pr.run_all(got["capture.skeleton"])
    for topic in pr.OUTPUT_TOPICS:
        m = pr.compare_streams(topic, expected[topic], got[topic], skip=("t_ns",))
        assert m is None, str(m)
    # The slice really exercises coupling (walk active for a while).
    assert any(s.active == 0 for s in got["classify.state"])
