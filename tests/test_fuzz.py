"""Fuzzing, short CI version (the long one: ``python -m tests.fuzz --n 100000``).

A fixed-seed run of each target of :mod:`tests.fuzz.targets` (a few thousand mutated inputs),
hypothesis properties of the frame decoder, and regression tests for the crashes the long run
found (each named after the fix it guards).
"""

from __future__ import annotations

import io
import json
import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hw.dynamixel.puppet_file import PuppetFileError, load_puppet, parse_puppet
from protocol import frames as f
from protocol.codec import FrameDecoder, encode
from protocol.recording import RecordingError, RecordingReader
from protocol.topics import TOPICS
from puppetry.profile import ProfileError, load_profile
from tests.fuzz.targets import (
    PUPPET,
    FramesTarget,
    ProfileTarget,
    PuppetTarget,
    RecordingTarget,
    Stats,
    scratch_dir,
    small_profile,
    small_recording,
)


@pytest.fixture()
def workdir() -> Iterator[Path]:
    import shutil

    d = scratch_dir()
    try:
        yield d
    finally:
        shutil.rmtree(d, ignore_errors=True)


def _no_crash(st: Stats) -> None:
    assert st.inputs > 0
    detail = "\n".join(f"#{c.index} {c.strategy}: {c.error} at {c.where}" for c in st.crashes[:10])
    assert not st.crashes, f"{len(st.crashes)} crash(es) in {st.target}:\n{detail}"
    assert sum(st.outcomes.values()) == st.inputs  # every input has exactly one counted outcome


# -- fixed-seed runs of every target ----------------------------------------------------------------


def test_fuzz_frames_short() -> None:
    st = FramesTarget().run(3000, seed=11)
    _no_crash(st)
    # Both sides are exercised: frames reach the cores, and garbage is refused for several reasons.
    assert st.accepted > 500
    assert {"invalid", "malformed", "oversized", "unknown-topic"} <= set(st.rejected)
    assert st.extra["servo.accepted"] > 0 and st.extra["blend.joined"] > 0


def test_fuzz_profile_short(workdir: Path) -> None:
    st = ProfileTarget(workdir, usable_every=10).run(700, seed=12)
    _no_crash(st)
    assert st.accepted > 0
    assert {"checksum", "not-a-profile", "zip-damaged", "inconsistent"} <= set(st.rejected)


def test_fuzz_puppet_short(workdir: Path) -> None:
    st = PuppetTarget(workdir).run(3000, seed=13)
    _no_crash(st)
    assert st.accepted > 0
    assert {"toml-syntax", "encoding", "unknown-key", "missing-key", "not-a-number"} <= set(st.rejected)


def test_fuzz_recording_short(workdir: Path) -> None:
    st = RecordingTarget(workdir).run(2500, seed=14)
    _no_crash(st)
    assert st.outcomes["clean"] > 0 and st.outcomes["prefix"] > 0
    assert {"damaged", "not-mcap", "cut-before-metadata"} <= set(st.rejected)


# -- hypothesis: the decoder never raises ------------------------------------------------------------

TOPIC_NAMES = sorted(TOPICS) + ["p2/capture.skeleton", "unknown.topic", ""]


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(TOPIC_NAMES), st.binary(max_size=400))
def test_decoder_never_raises_on_random_bytes(topic: str, data: bytes) -> None:
    dec = FrameDecoder()
    frame = dec.decode(topic, data)
    assert dec.accepted + dec.rejected == 1
    if frame is not None:
        assert isinstance(frame, TOPICS[topic.rpartition("/")[2]].frame)


_json = st.recursive(
    st.none() | st.booleans() | st.integers(min_value=-(2**63), max_value=2**64 - 1)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=20),
    lambda children: st.lists(children, max_size=6) | st.dictionaries(st.text(max_size=8), children, max_size=6),
    max_leaves=30,
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(sorted(TOPICS)), st.dictionaries(st.sampled_from(
    ["kind", "seq", "t_ns", "src_t_ns", "pos", "conf", "values", "mask", "weight", "dof_set", "ids",
     "goal", "fill", "flags", "active", "engage", "unknown"]), _json, max_size=8))
def test_decoder_never_raises_on_wrong_types(topic: str, fields: dict[str, object]) -> None:
    import msgspec

    kind = TOPICS[topic].frame.__struct_config__.tag
    dec = FrameDecoder()
    frame = dec.decode(topic, msgspec.msgpack.encode({"kind": kind, **fields}))
    assert dec.accepted + dec.rejected == 1
    if frame is not None:  # whatever got through is a valid frame: finite vectors
        for name in ("pos", "conf", "values", "mask", "fill"):
            vals = getattr(frame, name, [])
            assert all(np.isfinite(vals))


# -- regressions: profile loader ----------------------------------------------------------------------


def _zip_entries(path: Path) -> list[tuple[str, bytes]]:
    with zipfile.ZipFile(path) as zf:
        return [(i.filename, zf.read(i)) for i in zf.infolist()]


def _write_zip(path: Path, entries: list[tuple[str, bytes]], compression: int = zipfile.ZIP_STORED) -> Path:
    with zipfile.ZipFile(path, "w", compression=compression) as zf:
        for name, data in entries:
            zf.writestr(name, data)
    return path


def _resigned(entries: list[tuple[str, bytes]], key: str, arr: np.ndarray) -> list[tuple[str, bytes]]:
    """Replace array ``key`` by ``arr`` and update the header (checksum, shape, dtype)."""
    import hashlib

    header = json.loads(dict(entries)["profile.json"])
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    blob = buf.getvalue()
    meta = header["arrays"][key]
    meta.update(sha256=hashlib.sha256(blob).hexdigest(), shape=list(arr.shape), dtype=str(arr.dtype))
    out = [(n, blob if n == meta["file"] else d) for n, d in entries]
    return [(n, json.dumps(header).encode() if n == "profile.json" else d) for n, d in out]


@pytest.fixture()
def profile_entries(workdir: Path) -> list[tuple[str, bytes]]:
    src = small_profile(Path("tests/data/puppetry/mammoth.puppet"), workdir / "small.puppet")
    return _zip_entries(src)


def test_profile_bad_member_crc_is_profile_error(workdir: Path, profile_entries: list[tuple[str, bytes]]) -> None:
    # Fixed: zipfile's BadZipFile ("Bad CRC-32") from reading an array escaped load_profile.
    path = _write_zip(workdir / "p.puppet", profile_entries)
    data = bytearray(path.read_bytes())
    at = data.index(b"\x93NUMPY") + 200  # inside the first array's data (stored, not deflated)
    data[at] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(ProfileError, match="unreadable"):
        load_profile(path)


def test_profile_arrays_not_a_table_is_profile_error(workdir: Path, profile_entries: list[tuple[str, bytes]]) -> None:
    # Fixed: an "arrays" list instead of a table raised AttributeError.
    header = json.loads(dict(profile_entries)["profile.json"])
    header["arrays"] = [1, 2]
    entries = [(n, json.dumps(header).encode() if n == "profile.json" else d) for n, d in profile_entries]
    with pytest.raises(ProfileError, match="malformed"):
        load_profile(_write_zip(workdir / "p.puppet", entries))


@pytest.mark.parametrize("key,arr", [
    ("a_indptr", np.asarray(3, dtype=np.int64)),  # 0-d: IndexError in validate's message
    ("cycle0.human_features", np.asarray(1.0)),  # 0-d: IndexError in validate
    ("a_data", np.asarray(0.5)),  # 0-d: IndexError
    ("b", np.zeros(20, dtype=np.complex128)),  # complex: accepted, then complex poses
])
def test_profile_resigned_bad_array_is_profile_error(workdir: Path, profile_entries: list[tuple[str, bytes]],
                                                     key: str, arr: np.ndarray) -> None:
    entries = _resigned(profile_entries, key, arr)
    with pytest.raises(ProfileError):
        load_profile(_write_zip(workdir / "p.puppet", entries))


def test_profile_feature_names_not_a_list_is_profile_error(workdir: Path, profile_entries: list[tuple[str, bytes]]) -> None:
    # Fixed: validate() called len() on it (TypeError).
    header = json.loads(dict(profile_entries)["profile.json"])
    header["feature_spec"]["names"] = 7
    entries = [(n, json.dumps(header).encode() if n == "profile.json" else d) for n, d in profile_entries]
    with pytest.raises(ProfileError, match="names must be a list"):
        load_profile(_write_zip(workdir / "p.puppet", entries))


def test_profile_damaged_zip_version_is_profile_error(workdir: Path) -> None:
    # Fixed (found by the 100k run): a central directory entry claiming an unknown zip version
    # made zipfile.ZipFile raise NotImplementedError.
    src = small_profile(Path("tests/data/puppetry/mammoth.puppet"), workdir / "small.puppet")
    data = bytearray(src.read_bytes())
    cd = data.index(b"PK\x01\x02")  # first central directory header
    data[cd + 6] = 202  # "version needed to extract" = 20.2
    path = workdir / "p.puppet"
    path.write_bytes(bytes(data))
    with pytest.raises(ProfileError, match="not a profile file"):
        load_profile(path)


# -- regressions: puppet file ---------------------------------------------------------------------------


def test_puppet_huge_rest_time_is_puppet_file_error() -> None:
    # Fixed (found by the 100k run): rest_after_s = 1.8e308 was accepted and then overflowed the
    # servo core's integer nanoseconds (OverflowError in ServoCore).
    import tomllib

    doc = tomllib.loads(PUPPET.read_text())
    doc["safety"]["rest_after_s"] = 1.7976931348623157e308
    with pytest.raises(PuppetFileError, match="rest_after_s must be <= 86400"):
        parse_puppet(doc)
    doc["safety"]["rest_after_s"] = 86400.0
    assert parse_puppet(doc).safety.rest_after_s == 86400.0



def test_puppet_not_utf8_is_puppet_file_error(workdir: Path) -> None:
    # Fixed: UnicodeDecodeError escaped load_puppet.
    path = workdir / "p.toml"
    path.write_bytes(PUPPET.read_bytes().replace(b"mammoth", b"mamm\xffth", 1))
    with pytest.raises(PuppetFileError, match="not UTF-8"):
        load_puppet(path)


@pytest.mark.parametrize("model", [[1, 2], {"a": 1}])
def test_puppet_unhashable_model_is_puppet_file_error(model: object) -> None:
    # Fixed: `model in MODELS` raised TypeError (unhashable) for a list or table.
    import tomllib

    doc = tomllib.loads(PUPPET.read_text())
    doc["servo"][0]["model"] = model
    with pytest.raises(PuppetFileError, match="unknown model"):
        parse_puppet(doc)


# -- regressions: recording reader ----------------------------------------------------------------------


def test_recording_damaged_metadata_is_recording_error(workdir: Path) -> None:
    # Fixed: a damaged Metadata record in a complete file (the data section has no summary CRC)
    # raised the reader's internal _Damaged.
    path = small_recording(workdir / "r.mcap")
    data = path.read_bytes()
    assert data.count(b"fuzz seed") == 1
    path.write_bytes(data.replace(b"fuzz seed", b"\xff\xfezz seed"))
    with pytest.raises(RecordingError, match="damaged"):
        RecordingReader(path)


def test_recording_zeroed_summary_keeps_channel_topics(workdir: Path) -> None:
    # Fixed: with the footer lost, the sequential scan read the summary's repeated Channel
    # records too, and a damaged one renamed a channel: every skeleton came back on a garbage
    # topic and frames() skipped them all as unknown.
    path = small_recording(workdir / "r.mcap")
    with RecordingReader(path) as r:
        original = [(m.topic, m.log_time_ns, m.payload) for m in r.messages()]
    data = path.read_bytes()
    # Zero everything after the first summary Channel record's topic starts.
    at = data.rindex(b"capture.skeleton") + 7
    path.write_bytes(data[:at] + bytes(len(data) - at))
    with RecordingReader(path) as r:
        msgs = [(m.topic, m.log_time_ns, m.payload) for m in r.messages()]
        assert r.truncated
        frames = list(r.frames())
    assert msgs and msgs == original[: len(msgs)]
    assert len(frames) == len(msgs)


def test_valid_frames_still_decode() -> None:
    # The fixes changed no accepted input: every kind of valid frame still decodes.
    ft = FramesTarget()
    rng = np.random.default_rng(0)
    dec = FrameDecoder()
    for spec in TOPICS.values():
        frame = ft.valid_frame(spec.frame, rng)
        assert dec.decode(spec.name, encode(frame)) == frame
    assert isinstance(dec.decode("sys.estop", encode(f.EStop())), f.EStop)
