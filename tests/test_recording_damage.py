"""Damaged recordings and decompression bombs (issue 17 items 5 and 6).

Real recordings made with the writer, then damaged: bit flips, a zeroed chunk, a wrong length,
a chunk declaring (or actually holding) far more than the reader's limit.
"""

from __future__ import annotations

import io
import logging
import math
import struct
import time
from pathlib import Path

import msgspec
import pytest
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.records import Chunk

from protocol import recording
from protocol.codec import encode
from protocol.recording import RecordingReader, RecordingWriter, format_info, write_frames
from services.cli.main import main as puppet
from tests.helpers import skeleton, top_level_records

MAGIC = b"\x89MCAP0\r\n"
OP_CHUNK, OP_FOOTER = 0x06, 0x02
PERIOD_NS = 33_333_333


def chunks(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, end, messages) of each chunk."""
    out = []
    for pos, op, end in top_level_records(data):
        if op == OP_CHUNK:
            c = Chunk.read(ReadDataStream(io.BytesIO(data[pos + 9 : end])))
            n = 0
            raw = zstandard.decompress(c.data, c.uncompressed_size)
            p = 0
            while p < len(raw):
                o, ln = struct.unpack_from("<BQ", raw, p)
                n += o == 0x05
                p += 9 + ln
            out.append((pos, end, n))
    return out


def make(path: Path, n: int = 300, chunk_size: int = 2000) -> list[bytes]:
    frames = [skeleton(i, t_ns=1_000_000_000 + i * PERIOD_NS) for i in range(n)]
    with RecordingWriter(path, chunk_size=chunk_size) as w:
        for fr in frames:
            w.write_frame("capture.skeleton", fr)
    return [encode(fr) for fr in frames]


def payloads(path: Path) -> list[bytes]:
    with RecordingReader(path) as r:
        return [m.payload for m in r.messages()]


def info_of(path: Path) -> recording.RecordingInfo:
    with RecordingReader(path) as r:
        return r.info(verify=True)


@pytest.fixture
def rec(tmp_path: Path) -> tuple[Path, bytes, list[tuple[int, int, int]]]:
    path = tmp_path / "good.mcap"
    make(path)
    data = path.read_bytes()
    cs = chunks(data)
    assert len(cs) >= 5
    return path, data, cs


def _damage(tmp_path: Path, data: bytes, edit: object) -> Path:
    buf = bytearray(data)
    edit(buf)  # type: ignore[operator]
    out = tmp_path / "damaged.mcap"
    out.write_bytes(bytes(buf))
    return out


def test_info_reports_a_bit_flip_and_replay_skips_that_chunk(tmp_path: Path, rec, caplog) -> None:  # type: ignore[no-untyped-def]
    path, data, cs = rec
    off, end, n = cs[2]

    def flip(b: bytearray) -> None:
        b[(off + end) // 2] ^= 0x10

    bad = _damage(tmp_path, data, flip)
    info = info_of(bad)
    assert info.damaged_chunks == 1 and info.chunks_checked == len(cs)
    text = format_info(info)
    assert "damaged: 1 of" in text and "complete" not in text.split("State:")[1].split("\n")[0]
    with caplog.at_level(logging.WARNING, logger="protocol.recording"):
        got = payloads(bad)
    assert any("skipping damaged chunk" in r.getMessage() for r in caplog.records)
    good = payloads(path)
    before = sum(c[2] for c in cs[:2])
    assert got == good[:before] + good[before + n :]


def test_a_zeroed_chunk_and_a_wrong_length_are_damage(tmp_path: Path, rec) -> None:  # type: ignore[no-untyped-def]
    path, data, cs = rec
    off, end, _ = cs[1]

    def zero(b: bytearray) -> None:
        b[off:end] = bytes(end - off)

    def shorten(b: bytearray) -> None:
        length = struct.unpack_from("<Q", b, off + 1)[0]
        struct.pack_into("<Q", b, off + 1, length - 16)

    for edit in (zero, shorten):
        bad = _damage(tmp_path, data, edit)
        assert info_of(bad).damaged_chunks == 1, edit.__name__
        assert len(payloads(bad)) == len(payloads(path)) - cs[1][2], edit.__name__


def test_puppet_info_exits_non_zero_on_damage(tmp_path: Path, rec, capsys) -> None:  # type: ignore[no-untyped-def]
    path, data, cs = rec
    assert puppet(["info", str(path)]) == 0
    assert "complete" in capsys.readouterr().out

    def flip(b: bytearray) -> None:
        b[cs[0][1] - 20] ^= 0xFF  # inside the first chunk's compressed data

    bad = _damage(tmp_path, data, flip)
    assert puppet(["info", str(bad)]) != 0
    out, err = capsys.readouterr()
    assert "damaged: 1" in out and "damaged: 1" in err


def _bomb_file(tmp_path: Path, declared: int, payload: bytes, indexed_from: Path) -> Path:
    """A recording whose only chunk is replaced (same file otherwise, summary dropped)."""
    data = indexed_from.read_bytes()
    off, end, _ = chunks(data)[0]
    c = Chunk.read(ReadDataStream(io.BytesIO(data[off + 9 : end])))
    body = (
        struct.pack("<QQQI", c.message_start_time, c.message_end_time, declared, 0)
        + struct.pack("<I", 4) + b"zstd" + struct.pack("<Q", len(payload)) + payload
    )
    out = tmp_path / "bomb.mcap"
    footer = struct.pack("<BQQQI", OP_FOOTER, 20, 0, 0, 0)
    out.write_bytes(data[:off] + struct.pack("<BQ", OP_CHUNK, len(body)) + body + footer + MAGIC)
    return out


def test_a_chunk_declaring_2_gib_is_refused_before_decompressing(tmp_path: Path) -> None:
    src = tmp_path / "one.mcap"
    write_frames(src, [("capture.skeleton", skeleton(0, 1))])
    bomb = _bomb_file(tmp_path, 2 << 30, zstandard.compress(b"\0" * 4096), src)
    t0 = time.monotonic()
    info = info_of(bomb)
    assert time.monotonic() - t0 < 2.0
    assert info.damaged_chunks == 1
    assert "MAX_CHUNK_UNCOMPRESSED_BYTES" in info.damage[0] and "2.0 GiB" in info.damage[0]
    assert payloads(bomb) == []


def test_a_chunk_that_lies_about_its_size_is_cut_at_what_it_declares(tmp_path: Path) -> None:
    src = tmp_path / "one.mcap"
    write_frames(src, [("capture.skeleton", skeleton(0, 1))])
    cctx = zstandard.ZstdCompressor()
    payload = cctx.compress(b"\0" * (recording.MAX_CHUNK_UNCOMPRESSED_BYTES + 4096))
    bomb = _bomb_file(tmp_path, 1000, payload, src)
    info = info_of(bomb)
    assert info.damaged_chunks == 1 and "declares" in info.damage[0]


def test_replay_service_skips_an_invalid_message_and_keeps_looping(tmp_path: Path) -> None:
    from services.replay.node import ReplayConfig, ReplayNode

    path = tmp_path / "nan.mcap"
    with RecordingWriter(path) as w:
        for i in range(5):
            fr = skeleton(i, t_ns=1_000_000_000 + i * PERIOD_NS)
            payload = encode(fr)
            if i == 2:
                d = msgspec.to_builtins(fr)
                d["pos"][0] = math.nan
                payload = msgspec.msgpack.encode(d)
            w.write("capture.skeleton", payload, fr.t_ns)
    node = ReplayNode("replay", ReplayConfig(file=str(path), loop=True))
    now = 10**12
    node.start(now)
    published = 0
    for step in range(40):  # 3 loops of 5 messages at 30 Hz
        published += len(node.on_tick(now + step * PERIOD_NS))
    assert node.loops >= 2
    assert node.invalid >= 2 and published >= 8
    node.close(now)
