"""Tests of protocol.recording: round trips, metadata, info, truncation and a real SIGKILL."""

from __future__ import annotations

import io
import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from datetime import datetime
from pathlib import Path

import pytest
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.stream_reader import breakup_chunk
from mcap.writer import Writer as McapWriter

from protocol import frames as f
from protocol.codec import decode_strict, encode
from protocol.recording import (
    RecordedMessage,
    RecordingError,
    RecordingReader,
    RecordingWriter,
    format_info,
    write_frames,
)
from protocol.recording import writer as recording_writer
from protocol.version import PROTOCOL_VERSION
from tests.helpers import MCAP_MAGIC, top_level_records

REPO = Path(__file__).resolve().parents[1]
MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_METADATA, OP_CHUNK = 0x01, 0x02, 0x0C, 0x06


# -- helpers ------------------------------------------------------------------------------------


def skeleton(i: int, t_ns: int, performer: int = 0) -> f.Skeleton:
    return f.Skeleton(
        seq=i,
        t_ns=t_ns,
        src_t_ns=t_ns,
        performer=performer,
        source="test",
        pos=[0.001 * i + 0.01 * j for j in range(45)],
        conf=[1.0 if j % 3 else 0.5 for j in range(15)],
        flags=f.SKEL_TRACKED,
    )


def pose(i: int, t_ns: int) -> f.CreaturePose:
    return f.CreaturePose(seq=i, t_ns=t_ns, src_t_ns=t_ns, dof_set="dog#1", values=[i * 0.1, -1.5])


def heartbeat(i: int, t_ns: int) -> f.Heartbeat:
    return f.Heartbeat(seq=i, t_ns=t_ns, service="mapping", pid=42, rate_hz=30.0)


def session_frames() -> list[tuple[str, f.Frame]]:
    """Two seconds of a plausible session: 30 Hz skeletons (two performers), poses, heartbeats."""
    out: list[tuple[str, f.Frame]] = []
    for i in range(61):
        t = 1_000_000_000 + i * 33_333_333
        out.append(("capture.skeleton", skeleton(i, t)))
        out.append(("p2/capture.skeleton", skeleton(i, t + 1_000, performer=1)))
        out.append(("creature.pose", pose(i, t + 2_000)))
    for i in range(3):
        out.append(("sys.heartbeat", heartbeat(i, 1_000_000_000 + i * 1_000_000_000 + 500)))
    out.sort(key=lambda tf: tf[1].t_ns)
    return out


def expected_messages(frames: list[tuple[str, f.Frame]]) -> list[RecordedMessage]:
    return [
        RecordedMessage(topic, fr.t_ns, fr.t_ns, fr.seq, encode(fr))
        for topic, fr in sorted(frames, key=lambda tf: tf[1].t_ns)
    ]


def chunk_message_counts(data: bytes) -> list[tuple[int, int]]:
    """(end offset, messages) of each chunk record, decoded with the mcap library."""
    out = []
    for pos, opcode, end in top_level_records(data):
        if opcode == OP_CHUNK:
            chunk = Chunk.read(ReadDataStream(io.BytesIO(data[pos + 9 : end])))
            msgs = [r for r in breakup_chunk(chunk) if type(r).__name__ == "Message"]
            out.append((end, len(msgs)))
    return out


def read_all(path: Path) -> list[RecordedMessage]:
    with RecordingReader(path) as reader:
        return list(reader.messages())


# -- round trips --------------------------------------------------------------------------------


def test_round_trip_is_byte_exact_for_several_topics(tmp_path: Path) -> None:
    frames = session_frames()
    path = tmp_path / "session.mcap"
    # Small chunks so the file has many of them and the merge across chunks is exercised.
    with RecordingWriter(path, chunk_size=2048) as writer:
        for topic, fr in frames:
            writer.write_frame(topic, fr)
        assert writer.messages_written == len(frames)
    assert writer.chunks_written > 5
    with RecordingReader(path) as reader:
        assert not reader.truncated
        got = list(reader.messages())
        assert got == expected_messages(frames)
        decoded = list(reader.frames())
    assert [(t, lt) for t, lt, _ in decoded] == [(m.topic, m.log_time_ns) for m in got]
    assert [fr for _, _, fr in decoded] == [fr for _, fr in sorted(frames, key=lambda x: x[1].t_ns)]
    assert {m.topic for m in got} == {
        "capture.skeleton",
        "p2/capture.skeleton",
        "creature.pose",
        "sys.heartbeat",
    }


def test_write_keeps_raw_payload_times_and_sequence(tmp_path: Path) -> None:
    path = tmp_path / "raw.mcap"
    payload = encode(pose(7, 123))
    with RecordingWriter(path) as writer:
        writer.write("creature.pose", payload, log_time_ns=999, publish_time_ns=123, sequence=7)
        writer.write("creature.pose", bytearray(payload), log_time_ns=1000)
        writer.write("p3/creature.pose", memoryview(payload), 1001, sequence=2**32 + 5)
    assert read_all(path) == [
        RecordedMessage("creature.pose", 999, 123, 7, payload),
        RecordedMessage("creature.pose", 1000, 1000, 0, payload),
        RecordedMessage("p3/creature.pose", 1001, 1001, 5, payload),  # sequence is u32 in MCAP
    ]


def test_messages_are_in_log_time_order_across_out_of_order_chunks(tmp_path: Path) -> None:
    path = tmp_path / "ooo.mcap"
    rng = random.Random(3)
    times = [rng.randrange(0, 10_000) for _ in range(400)]
    with RecordingWriter(path, chunk_size=1024) as writer:
        for i, t in enumerate(times):
            writer.write("sys.log", encode(f.Log(seq=i, t_ns=t, message=f"m{i}")), t, sequence=i)
    with RecordingReader(path) as reader:
        got = list(reader.messages())
    # Sorted by log time; equal times keep the order they were written in.
    assert [m.sequence for m in got] == sorted(range(len(times)), key=lambda i: (times[i], i))
    # The same order when the file has lost its summary (sequential recovery path).
    data = path.read_bytes()
    cut = tmp_path / "ooo-cut.mcap"
    cut.write_bytes(data[: chunk_message_counts(data)[-1][0]])
    with RecordingReader(cut) as reader:
        assert [m.sequence for m in reader.messages()] == [m.sequence for m in got]
        assert reader.truncated


def test_topic_and_time_filters(tmp_path: Path) -> None:
    frames = session_frames()
    path = tmp_path / "f.mcap"
    write_frames(path, frames)
    everything = expected_messages(frames)
    t0, t1 = 1_300_000_000, 1_700_000_000
    with RecordingReader(path) as reader:
        only = list(reader.messages(["p2/capture.skeleton", "sys.heartbeat"]))
        assert only == [
            m for m in everything if m.topic in ("p2/capture.skeleton", "sys.heartbeat")
        ]
        assert list(reader.messages("creature.pose")) == [
            m for m in everything if m.topic == "creature.pose"
        ]
        window = list(reader.messages(start_ns=t0, end_ns=t1))
        assert window == [m for m in everything if t0 <= m.log_time_ns < t1]
        assert list(reader.messages(["no.such.topic"])) == []
        assert [t for t, _, _ in reader.frames(["sys.heartbeat"])] == ["sys.heartbeat"] * 3


def test_write_frames_returns_count_and_file_is_standard_mcap(tmp_path: Path) -> None:
    frames = session_frames()
    path = tmp_path / "std.mcap"
    assert write_frames(path, frames) == len(frames)
    # The plain mcap library reads it through its summary, with our schema and encoding.
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == len(frames)
        assert {c.message_encoding for c in summary.channels.values()} == {"msgpack"}
        assert {s.name for s in summary.schemas.values()} == {
            "creature_puppetry.skeleton",
            "creature_puppetry.creature_pose",
            "creature_puppetry.heartbeat",
        }
        got = [(c.topic, m.data) for _, c, m in reader.iter_messages()]
    assert got == [(m.topic, m.payload) for m in expected_messages(frames)]


# -- metadata -----------------------------------------------------------------------------------


def test_metadata_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "meta.mcap"
    launch = "[services.capture]\nkind = 'kinect'\n"
    with RecordingWriter(path, {"launch": launch, "source": "bvh importer 1.0"}) as writer:
        writer.write_frame("sys.heartbeat", heartbeat(0, 5))
    with RecordingReader(path) as reader:
        meta = reader.metadata
        assert reader.protocol_version == PROTOCOL_VERSION
    assert meta["launch"] == launch
    assert meta["source"] == "bvh importer 1.0"
    assert meta["protocol_version"] == str(PROTOCOL_VERSION)
    assert meta["package_version"] not in ("",)
    assert datetime.fromisoformat(meta["created"]).tzinfo is not None


def test_reserved_or_non_string_metadata_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="protocol_version"):
        RecordingWriter(tmp_path / "a.mcap", {"protocol_version": "9"})
    with pytest.raises(TypeError, match="str"):
        RecordingWriter(tmp_path / "b.mcap", {"n": 3})  # type: ignore[dict-item]


# -- info ---------------------------------------------------------------------------------------


def test_info_counts_rates_and_duration(tmp_path: Path) -> None:
    path = tmp_path / "info.mcap"
    write_frames(path, session_frames(), {"source": "unit test"})
    with RecordingReader(path) as reader:
        info = reader.info()
    assert info.path == path
    assert info.size_bytes == path.stat().st_size
    assert info.protocol_version == PROTOCOL_VERSION
    assert info.message_count == 3 * 61 + 3
    assert not info.truncated
    assert info.start_ns == 1_000_000_000
    assert info.end_ns == 1_000_000_000 + 60 * 33_333_333 + 2_000  # the last pose
    assert info.duration_s == pytest.approx((60 * 33_333_333 + 2_000) / 1e9)
    by = {t.topic: t for t in info.topics}
    assert [t.topic for t in info.topics] == sorted(by)
    assert by["capture.skeleton"].count == 61
    assert by["capture.skeleton"].frame_kind == "skeleton"
    assert by["capture.skeleton"].first_ns == 1_000_000_000
    assert by["capture.skeleton"].last_ns == 1_000_000_000 + 60 * 33_333_333
    assert by["capture.skeleton"].rate_hz == pytest.approx(30.0, rel=1e-6)
    assert by["p2/capture.skeleton"].count == 61
    assert by["creature.pose"].frame_kind == "creature_pose"
    assert by["sys.heartbeat"].count == 3
    assert by["sys.heartbeat"].rate_hz == pytest.approx(1.0)
    assert info.metadata["source"] == "unit test"


def test_info_of_truncated_file_matches_the_recovered_messages(tmp_path: Path) -> None:
    path = tmp_path / "info.mcap"
    with RecordingWriter(path, chunk_size=4096) as writer:
        for topic, fr in session_frames():
            writer.write_frame(topic, fr)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    with RecordingReader(cut) as reader:
        msgs = list(reader.messages())
        info = reader.info()
    assert info.truncated and 0 < info.message_count == len(msgs) < 3 * 61 + 3
    for t in info.topics:
        mine = [m.log_time_ns for m in msgs if m.topic == t.topic]
        assert (t.count, t.first_ns, t.last_ns) == (len(mine), min(mine), max(mine))


def test_format_info_lists_topics_and_counts(tmp_path: Path) -> None:
    path = tmp_path / "fmt.mcap"
    write_frames(path, session_frames(), {"launch": "a\nb\nc\n"})
    with RecordingReader(path) as reader:
        text = format_info(reader.info())
    assert str(path) in text
    assert "Messages:" in text and str(3 * 61 + 3) in text
    assert "Duration:" in text and "2.000 s" in text
    assert "Protocol version: 1" in text or f"Protocol version:  {PROTOCOL_VERSION}" in text
    lines = text.splitlines()
    row = next(line for line in lines if line.strip().startswith("p2/capture.skeleton"))
    assert row.split() == ["p2/capture.skeleton", "skeleton", "61", "30.00"]
    row = next(line for line in lines if line.strip().startswith("sys.heartbeat"))
    assert row.split() == ["sys.heartbeat", "heartbeat", "3", "1.00"]
    assert "truncated" not in text
    assert "<4 lines>" in text or "<3 lines>" in text  # the launch file is not dumped

    data = path.read_bytes()
    cut = tmp_path / "fmt-cut.mcap"
    cut.write_bytes(data[:-10])
    with RecordingReader(cut) as reader:
        assert "truncated (recovered up to the last complete chunk)" in format_info(reader.info())


# -- truncation and crashes ---------------------------------------------------------------------


def test_truncated_at_every_97th_byte_yields_the_complete_chunks(tmp_path: Path) -> None:
    frames = session_frames()
    path = tmp_path / "full.mcap"
    with RecordingWriter(path, {"launch": "x = 1\n"}, chunk_size=1500) as writer:
        for topic, fr in frames:
            writer.write_frame(topic, fr)
    data = path.read_bytes()
    original = read_all(path)
    assert original == expected_messages(frames)
    records = top_level_records(data)
    assert [op for _, op, _ in records[:2]] == [OP_HEADER, OP_METADATA]
    metadata_end = records[1][2]
    chunks = chunk_message_counts(data)
    assert len(chunks) > 10

    cut_path = tmp_path / "cut.mcap"
    offsets = sorted(set(range(0, len(data), 97)) | set(range(len(data) - 64, len(data) + 1)))
    last_count = 0
    for n in offsets:
        cut_path.write_bytes(data[:n])
        if n < metadata_end:
            # Nothing was recorded yet: a clear error, never a crash or an empty success.
            with pytest.raises(RecordingError, match="empty|truncated before its metadata"):
                RecordingReader(cut_path)
            continue
        with RecordingReader(cut_path) as reader:
            got = list(reader.messages())
            assert reader.truncated == (n < len(data))
            assert reader.info().message_count == len(got)
        # Exactly the messages of the chunks that are complete within the first n bytes.
        expected = sum(count for end, count in chunks if end <= n)
        assert len(got) == expected, n
        assert got == original[: len(got)], n
        assert len(got) >= last_count
        last_count = len(got)
    assert last_count == len(original)


def test_zero_filled_tail_after_power_loss_is_recovered(tmp_path: Path) -> None:
    path = tmp_path / "z.mcap"
    with RecordingWriter(path, chunk_size=2000) as writer:
        for topic, fr in session_frames():
            writer.write_frame(topic, fr)
    data = path.read_bytes()
    chunks = chunk_message_counts(data)
    end, _ = chunks[3]
    damaged = tmp_path / "zeros.mcap"
    damaged.write_bytes(data[:end] + b"\x00" * 8192)
    got = read_all(damaged)
    assert got == read_all(path)[: sum(c for _, c in chunks[:4])]


def test_damaged_chunk_is_skipped_and_recovery_goes_on(tmp_path: Path) -> None:
    path = tmp_path / "d.mcap"
    with RecordingWriter(path, chunk_size=2000) as writer:
        for topic, fr in session_frames():
            writer.write_frame(topic, fr)
    data = bytearray(path.read_bytes())
    chunks = chunk_message_counts(bytes(data))
    third_start = chunks[1][0]  # the third chunk follows the second's end (plus its indexes)
    third_end = chunks[2][0]
    data[(third_start + third_end) // 2] ^= 0xFF  # flip a byte inside the third chunk
    del data[chunks[5][0] :]  # and lose the summary, as after a crash
    damaged = tmp_path / "flip.mcap"
    damaged.write_bytes(bytes(data))
    with RecordingReader(damaged) as reader:
        got = list(reader.messages())
        assert reader.truncated
        assert reader.damaged_chunks == 1  # the third chunk: skipped, counted, not the end
    everything = read_all(path)
    before = chunks[0][1] + chunks[1][1]
    assert got == everything[:before] + everything[before + chunks[2][1] : sum(c for _, c in chunks[:6])]


def test_messages_reach_the_disk_within_the_flush_interval(tmp_path: Path) -> None:
    path = tmp_path / "live.mcap"
    with RecordingWriter(path, chunk_size=1 << 30, flush_interval_s=0.05) as writer:
        for i in range(5):
            writer.write_frame("sys.heartbeat", heartbeat(i, i))
        # No further write: the flusher thread must cut the chunk on its own.
        deadline = time.monotonic() + 10.0
        got: list[RecordedMessage] = []
        while time.monotonic() < deadline:
            got = read_all(path)
            if got:
                break
            time.sleep(0.01)
        assert [m.sequence for m in got] == [0, 1, 2, 3, 4]
        assert writer.chunks_written == 1
        with RecordingReader(path) as reader:
            assert reader.truncated  # still being written: no footer yet


def test_chunks_are_cut_at_chunk_size_and_flushed(tmp_path: Path) -> None:
    path = tmp_path / "size.mcap"
    with RecordingWriter(path, chunk_size=4096, flush_interval_s=3600) as writer:
        for i in range(200):
            writer.write_frame("capture.skeleton", skeleton(i, i * 1000))
        assert writer.chunks_written >= 10
        # Everything in the cut chunks is already readable while the writer is open.
        live = read_all(path)
        chunks = chunk_message_counts(path.read_bytes())
        assert len(chunks) == writer.chunks_written
        assert len(live) == sum(c for _, c in chunks) >= 180
        assert [m.sequence for m in live] == list(range(len(live)))
        writer.flush()
        assert len(read_all(path)) == 200
    assert len(read_all(path)) == 200


CRASH_CHILD = textwrap.dedent(
    """
    import sys
    from protocol.frames import Skeleton
    from protocol.recording import RecordingWriter

    with RecordingWriter(sys.argv[1], {"source": "crash test"}, chunk_size=1 << 20,
                         flush_interval_s=0.02) as w:
        i = 0
        while True:
            t = 1_000 + i * 1_000_000
            w.write_frame("capture.skeleton", Skeleton(
                seq=i, t_ns=t, src_t_ns=t, source="crash",
                pos=[(i % 97) * 0.01] * 45, conf=[1.0] * 15))
            i += 1
    """
)


def crash_frame(i: int) -> f.Skeleton:
    t = 1_000 + i * 1_000_000
    return f.Skeleton(
        seq=i, t_ns=t, src_t_ns=t, source="crash", pos=[(i % 97) * 0.01] * 45, conf=[1.0] * 15
    )


def test_sigkilled_recorder_leaves_a_readable_prefix(tmp_path: Path) -> None:
    path = tmp_path / "crash.mcap"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    child = subprocess.Popen(
        [sys.executable, "-c", CRASH_CHILD, str(path)],
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + 60.0
        seen_chunks = 0
        while time.monotonic() < deadline:
            assert child.poll() is None, child.stderr.read().decode() if child.stderr else ""
            # The file exists a moment before its magic is written (seen on a loaded machine).
            data = path.read_bytes() if path.exists() else b""
            if data.startswith(MCAP_MAGIC):
                seen_chunks = len(chunk_message_counts(data))
                if seen_chunks >= 5:
                    break
            time.sleep(0.01)
        assert seen_chunks >= 5, "the child wrote too few chunks in time"
        child.send_signal(signal.SIGKILL)
        assert child.wait(timeout=30) == -signal.SIGKILL
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        if child.stderr:
            child.stderr.close()

    data = path.read_bytes()
    chunks = chunk_message_counts(data)
    assert len(chunks) >= 5
    with RecordingReader(path) as reader:
        assert reader.truncated
        assert reader.metadata["source"] == "crash test"
        got = list(reader.messages())
        frames = list(reader.frames())
        info = reader.info()
    assert len(got) == sum(c for _, c in chunks) > 0
    assert info.truncated and info.message_count == len(got)
    for i, (m, (topic, log_time, fr)) in enumerate(zip(got, frames, strict=True)):
        expected = crash_frame(i)
        assert m.topic == topic == "capture.skeleton"
        assert m.payload == encode(expected)
        assert m.log_time_ns == log_time == expected.t_ns and m.sequence == i
        assert fr == expected


# -- refusals -----------------------------------------------------------------------------------


def test_newer_protocol_version_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "future.mcap"
    with monkeypatch.context() as m:
        m.setattr(recording_writer, "PROTOCOL_VERSION", PROTOCOL_VERSION + 1)
        write_frames(path, [("sys.heartbeat", heartbeat(0, 1))])
    with pytest.raises(RecordingError) as err:
        RecordingReader(path)
    assert str(err.value) == (
        f"recording {path} was written with protocol version {PROTOCOL_VERSION + 1}; "
        f"this build reads up to {PROTOCOL_VERSION}: upgrade creature-puppetry"
    )
    # Older recordings are read.
    with monkeypatch.context() as m:
        m.setattr(recording_writer, "PROTOCOL_VERSION", 0)
        write_frames(path, [("sys.heartbeat", heartbeat(0, 1))])
    with RecordingReader(path) as reader:
        assert reader.protocol_version == 0
        assert len(list(reader.messages())) == 1


def test_files_that_are_not_recordings_are_refused_clearly(tmp_path: Path) -> None:
    missing = tmp_path / "missing.mcap"
    with pytest.raises(RecordingError, match="does not exist"):
        RecordingReader(missing)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(RecordingError, match=r"empty \(0 bytes\)"):
        RecordingReader(empty)
    noise = tmp_path / "noise.mcap"
    noise.write_bytes(random.Random(1).randbytes(5000))
    with pytest.raises(RecordingError, match="not an MCAP file"):
        RecordingReader(noise)
    text = tmp_path / "notes.mcap"
    text.write_text("hello\n")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        RecordingReader(text)
    with pytest.raises(RecordingError, match="directory"):
        RecordingReader(tmp_path)
    # A valid MCAP file from another program (no creature_puppetry metadata).
    foreign = tmp_path / "foreign.mcap"
    with open(foreign, "wb") as fh:
        w = McapWriter(fh)
        w.start()
        ch = w.register_channel("capture.skeleton", "msgpack", 0)
        w.add_message(ch, 1, b"\x80", 1)
        w.finish()
    with pytest.raises(RecordingError, match="not a creature-puppetry recording"):
        RecordingReader(foreign)


def test_unchunked_mcap_with_our_metadata_is_read(tmp_path: Path) -> None:
    path = tmp_path / "flat.mcap"
    payload = encode(heartbeat(3, 10))
    with open(path, "wb") as fh:
        w = McapWriter(fh, use_chunking=False)
        w.start()
        w.add_metadata("creature_puppetry", {"protocol_version": "1"})
        ch = w.register_channel("sys.heartbeat", "msgpack", 0)
        w.add_message(ch, 10, payload, 10, sequence=3)
        w.finish()
    with RecordingReader(path) as reader:
        assert list(reader.messages()) == [RecordedMessage("sys.heartbeat", 10, 10, 3, payload)]
        assert not reader.truncated
        assert reader.info().topics[0].frame_kind == "heartbeat"


def test_unknown_topic_and_wrong_frame_type_are_refused_on_write(tmp_path: Path) -> None:
    with RecordingWriter(tmp_path / "w.mcap") as writer:
        with pytest.raises(ValueError, match="'capture.skeletn'"):
            writer.write("capture.skeletn", b"\x80", 1)
        with pytest.raises(ValueError, match="'p2/nope'"):
            writer.write_frame("p2/nope", heartbeat(0, 1))
        with pytest.raises(ValueError, match="Heartbeat.*capture.skeleton|capture.skeleton"):
            writer.write_frame("capture.skeleton", heartbeat(0, 1))
        with pytest.raises(TypeError):
            writer.write("sys.log", "text", 1)  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="log_time_ns"):
            writer.write("sys.log", b"\x80", -1)
        assert writer.messages_written == 0


def test_close_is_idempotent_and_closed_writer_refuses_writes(tmp_path: Path) -> None:
    path = tmp_path / "c.mcap"
    writer = RecordingWriter(path)
    writer.write_frame("sys.heartbeat", heartbeat(0, 1))
    writer.close()
    writer.close()
    with pytest.raises(RecordingError, match="closed"):
        writer.write_frame("sys.heartbeat", heartbeat(1, 2))
    with RecordingReader(path) as reader:
        assert not reader.truncated and reader.info().message_count == 1


def test_interleaved_iterators_share_one_reader(tmp_path: Path) -> None:
    path = tmp_path / "two.mcap"
    with RecordingWriter(path, chunk_size=1024) as writer:
        for topic, fr in session_frames():
            writer.write_frame(topic, fr)
    with RecordingReader(path) as reader:
        a, b = reader.messages(), reader.messages(["creature.pose"])
        from_a: list[RecordedMessage] = []
        from_b: list[RecordedMessage] = []
        # Alternate between the two generators: each seeks the shared file on its own.
        for m in b:
            from_b.append(m)
            from_a.append(next(a))
        from_a.extend(a)
    assert from_a == read_all(path)
    assert from_b == [m for m in from_a if m.topic == "creature.pose"]
    reader_after = RecordingReader(path)
    it = reader_after.messages()
    reader_after.close()
    with pytest.raises(RecordingError, match="closed"):
        next(it)


def test_an_empty_recording_reads_as_empty(tmp_path: Path) -> None:
    path = tmp_path / "nothing.mcap"
    with RecordingWriter(path, {"source": "idle"}):
        pass
    with RecordingReader(path) as reader:
        assert list(reader.messages()) == []
        info = reader.info()
    assert (info.message_count, info.duration_s, info.topics, info.truncated) == (0, 0.0, [], False)
    assert "(no messages)" in format_info(info)


def test_undecodable_payload_raises_recording_error_from_frames(tmp_path: Path) -> None:
    path = tmp_path / "bad.mcap"
    with RecordingWriter(path) as writer:
        writer.write("capture.skeleton", encode(heartbeat(0, 1)), 1)
    with RecordingReader(path) as reader:
        assert len(list(reader.messages())) == 1  # raw bytes are still readable
        with pytest.raises(RecordingError, match="capture.skeleton.*Skeleton"):
            list(reader.frames())
    assert decode_strict(read_all(path)[0].payload) == heartbeat(0, 1)
