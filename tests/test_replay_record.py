"""Replay and recorder services as real processes on the real bus."""

from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
from pathlib import Path

import msgspec
import numpy as np
import pytest

from protocol import codec
from protocol import frames as f
from protocol.recording import RecordingReader, RecordingWriter, write_frames
from services.runtime.config import NodeSpec
from tests.helpers import short_run_dir, skeleton, wait_for

PERIOD_NS = 33_333_333  # 30 Hz


def make_recording(path: Path, n: int, period_ns: int = PERIOD_NS) -> list[bytes]:
    frames = [("capture.skeleton", skeleton(i, t_ns=1_000_000_000 + i * period_ns)) for i in range(n)]
    write_frames(path, frames)
    return [codec.encode(fr) for _, fr in frames]


def start_node(run_dir: Path, name: str, type_: str, config: dict, **kw: object) -> subprocess.Popen[bytes]:
    spec = NodeSpec(name=name, type=type_, run_dir=str(run_dir), config=config, **kw)  # type: ignore[arg-type]
    spec_path = run_dir / f"{name}.spec.json"
    spec_path.write_bytes(msgspec.json.encode(spec))
    return subprocess.Popen([sys.executable, "-m", "services.node", str(spec_path)])


def recorder_ready(run_dir: Path, name: str) -> bool:
    return (run_dir / "peers" / f"{name}.json").exists()


def run_pair(run_dir: Path, src: Path, out: Path, replay_cfg: dict) -> int:
    rec = start_node(run_dir, "rec", "recorder", {"output": str(out), "topics": ["capture.skeleton"]})
    try:
        wait_for(lambda: recorder_ready(run_dir, "rec"), what="recorder announced")
        rep = start_node(
            run_dir, "rep", "replay", {"file": str(src), **replay_cfg},
            expect_subscribers={"capture.skeleton": 1},
        )
        code = rep.wait(60)
    finally:
        rec.send_signal(signal.SIGTERM)
        rec.wait(10)
    assert rec.returncode == 0
    return code


def test_replay_max_is_byte_for_byte(tmp_path: Path) -> None:
    src, out = tmp_path / "in.mcap", tmp_path / "out.mcap"
    original = make_recording(src, 2000)
    with short_run_dir() as d:
        assert run_pair(d, src, out, {"max": True}) == 0
    with RecordingReader(out) as r:
        got = [m.payload for m in r.messages()]
        assert not r.truncated
    assert got == original


def test_replay_real_time_keeps_timing_and_restamps(tmp_path: Path) -> None:
    src, out = tmp_path / "in.mcap", tmp_path / "out.mcap"
    make_recording(src, 60)  # 2 s
    with short_run_dir() as d:
        assert run_pair(d, src, out, {}) == 0
    with RecordingReader(out) as r:
        msgs = list(r.messages())
    assert len(msgs) == 60
    gaps = [(b.log_time_ns - a.log_time_ns) / 1e6 for a, b in itertools.pairwise(msgs)]
    gaps.sort()
    assert abs(gaps[len(gaps) // 2] - 33.33) < 3.0  # median inter-arrival: the recorded period
    total = (msgs[-1].log_time_ns - msgs[0].log_time_ns) / 1e9
    assert total == pytest.approx(59 * PERIOD_NS / 1e9, rel=0.03)
    frames = [codec.decode_strict(m.payload) for m in msgs]
    assert [fr.seq for fr in frames] == list(range(60))
    # restamped as a live capture: t_ns is the publish time, close to the recorder's receive time
    for m, fr in zip(msgs, frames):
        assert 0 <= m.log_time_ns - fr.t_ns < 50_000_000


def test_replay_speed_factor(tmp_path: Path) -> None:
    src, out = tmp_path / "in.mcap", tmp_path / "out.mcap"
    make_recording(src, 61)
    with short_run_dir() as d:
        assert run_pair(d, src, out, {"speed": 4.0}) == 0
    with RecordingReader(out) as r:
        msgs = list(r.messages())
    times = np.array([m.log_time_ns for m in msgs], dtype=np.float64) / 1e9
    # The typical gap says the pace (robust to one stall of a loaded machine, which a span
    # measured end to end is not); the span says no frame was held back or skipped.
    assert float(np.median(np.diff(times))) == pytest.approx((2.0 / 60) / 4.0, rel=0.1)
    assert times[-1] - times[0] == pytest.approx(2.0 / 4.0, rel=0.3)


def test_replay_refuses_newer_protocol(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    src = tmp_path / "new.mcap"
    import protocol.recording.writer as rec_mod  # the writer stamps the version

    monkeypatch.setattr(rec_mod, "PROTOCOL_VERSION", 99)
    with RecordingWriter(src) as w:
        w.write_frame("capture.skeleton", skeleton(0, 1))
    monkeypatch.undo()
    with short_run_dir() as d:
        spec = NodeSpec(name="rep", type="replay", run_dir=str(d), config={"file": str(src)})
        p = d / "s.json"
        p.write_bytes(msgspec.json.encode(spec))
        res = subprocess.run([sys.executable, "-m", "services.node", str(p)], check=False, capture_output=True, text=True, timeout=30)
    assert res.returncode == 3
    assert "protocol version 99" in res.stderr and "upgrade" in res.stderr


def test_sigkilled_recorder_leaves_a_readable_file(tmp_path: Path) -> None:
    src, out = tmp_path / "in.mcap", tmp_path / "out.mcap"
    make_recording(src, 3000, period_ns=2_000_000)  # 500 Hz for 6 s
    with short_run_dir() as d:
        rec = start_node(d, "rec", "recorder", {"output": str(out), "flush_interval_s": 0.1})
        wait_for(lambda: recorder_ready(d, "rec"), what="recorder announced")
        rep = start_node(d, "rep", "replay", {"file": str(src)}, expect_subscribers={"capture.skeleton": 1})
        try:
            wait_for(lambda: out.exists() and out.stat().st_size > 30_000, timeout_s=20, what="recording grows")
            os.kill(rec.pid, signal.SIGKILL)
            rec.wait(5)
        finally:
            rep.kill()
            rep.wait(5)
    with RecordingReader(out) as r:
        msgs = list(r.messages(["capture.skeleton"]))
        assert r.truncated
    assert len(msgs) > 50
    seqs = [codec.decode_strict(m.payload).seq for m in msgs]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # a gap-free prefix of the stream


def test_recorder_skips_invalid_frames_and_counts_them(tmp_path: Path) -> None:
    from services.recorder.node import RecorderConfig, RecorderNode
    from services.runtime.runner import Runner

    out = tmp_path / "r.mcap"
    with short_run_dir() as d:
        node = RecorderNode("rec", RecorderConfig(output=str(out), topics=["capture.skeleton"]))
        runner = Runner(node, NodeSpec(name="rec", type="recorder", run_dir=str(d)))
        burst = [
            ("capture.skeleton", codec.encode(skeleton(0, 5))),
            ("capture.skeleton", b"\xc1junk"),
            ("capture.skeleton", codec.encode(skeleton(1, 6))),
        ]
        runner.bus.recv_all = lambda max_messages=0: burst  # type: ignore[method-assign]
        node.start(0)
        runner.handle_inputs(10)
        node.close(11)
        runner.bus.close()
    assert runner.decoder.rejected == 1
    with RecordingReader(out) as r:
        assert [m.payload for m in r.messages()] == [burst[0][1], burst[2][1]]
        assert isinstance(codec.decode_strict(burst[0][1]), f.Skeleton)


def test_recorder_splits_long_recordings_into_complete_files(tmp_path: Path) -> None:
    from services.recorder.node import RecorderConfig, RecorderNode

    out = tmp_path / "long-{time}.mcap"
    node = RecorderNode("rec", RecorderConfig(output=str(out), split_s=1.0))
    node.start(0)
    payloads = [codec.encode(skeleton(i, 10 + i)) for i in range(30)]
    for i, p in enumerate(payloads):
        t = i * 100_000_000  # 10 Hz for 3 s
        node.on_raw("capture.skeleton", p, codec.decode_strict(p), t)
        node.on_tick(t)
    node.close(3_000_000_000)
    assert len(node.files) == 3
    got: list[bytes] = []
    for i, path in enumerate(node.files):
        with RecordingReader(path) as r:
            assert not r.truncated
            if i:
                assert r.metadata.get("continues") == node.files[i - 1].name
            got += [m.payload for m in r.messages(["capture.skeleton"])]
    assert got == payloads  # nothing lost or repeated across the split
