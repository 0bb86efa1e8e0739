"""Shared test helpers: short run dirs, bounded waiting, sample frames, recording and import
checks."""

from __future__ import annotations

import math
import shutil
import struct
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

from protocol import frames as f

if TYPE_CHECKING:
    import numpy as np
    import pytest

    from puppetry.performance import Performance


@contextmanager
def short_run_dir(prefix: str = "pp-") -> Iterator[Path]:
    """A run directory short enough for ipc:// socket paths (``/tmp/<prefix>...``), removed after."""
    d = Path(tempfile.mkdtemp(prefix=prefix, dir="/tmp"))
    try:
        yield d
    finally:
        shutil.rmtree(d, ignore_errors=True)


@contextmanager
def private_run_base(monkeypatch: pytest.MonkeyPatch, prefix: str = "pp-") -> Iterator[Path]:
    """A :func:`short_run_dir` whose ``run`` subdirectory is this test's ``PUPPET_RUN_BASE``, so
    the stacks a test starts cannot meet another test's (or a developer's) run directories.

    For the ``base`` fixtures of the tests that start a supervisor: ``with`` it, ``yield`` the
    directory.
    """
    with short_run_dir(prefix) as d:
        monkeypatch.setenv("PUPPET_RUN_BASE", str(d / "run"))
        yield d


def wait_for(cond: Callable[[], object], timeout_s: float = 5.0, what: str = "condition") -> object:
    """Poll ``cond`` until truthy; fail the test with ``what`` on timeout."""
    deadline = time.monotonic() + timeout_s
    while True:
        v = cond()
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.01)


def skeleton(seq: int, t_ns: int = 0) -> f.Skeleton:
    """A valid skeleton frame."""
    return f.Skeleton(seq=seq, t_ns=t_ns, src_t_ns=t_ns, pos=[0.01 * i for i in range(45)], conf=[1.0] * 15)


#: MCAP file magic and the record opcodes the tests' independent parser needs.
MCAP_MAGIC = b"\x89MCAP0\r\n"
OP_FOOTER = 0x02


def top_level_records(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, end offset) of the complete top-level MCAP records: an independent
    parser (not the project's reader), for tests that damage or inspect recording files."""
    assert data[:8] == MCAP_MAGIC
    out = []
    pos = 8
    while pos + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, pos)
        end = pos + 9 + length
        if end > len(data):
            break
        out.append((pos, opcode, end))
        if opcode == OP_FOOTER:
            break
        pos = end
    return out


def import_cli(argv: list[str]) -> int:
    """``puppet import ARGV`` through the import command's own parser; its exit code."""
    import argparse

    from services.cli import import_cmd

    parser = argparse.ArgumentParser(prog="puppet")
    import_cmd.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    return int(args.func(args))


def assert_adult_limbs(perf: Performance, rigid: tuple[str, ...]) -> dict[str, float]:
    """Assert an imported figure's limbs have an adult's bone lengths (upper arm, forearm, thigh,
    shin, both sides), and that the bones ending at the ``rigid`` joints (``elbow``, ``knee``...,
    both sides) keep their length over the take: FK must not stretch them. Returns the median
    bone lengths (:meth:`Performance.bone_lengths`)."""
    import numpy as np

    bones = perf.bone_lengths()
    for side in ("left", "right"):
        assert 0.2 <= bones[f"{side}_elbow"] <= 0.4, f"upper arm {bones[f'{side}_elbow']}"
        assert 0.15 <= bones[f"{side}_hand"] <= 0.35, f"forearm {bones[f'{side}_hand']}"
        assert 0.3 <= bones[f"{side}_knee"] <= 0.55, f"thigh {bones[f'{side}_knee']}"
        assert 0.25 <= bones[f"{side}_foot"] <= 0.5, f"shin {bones[f'{side}_foot']}"
    series = perf.bone_lengths(reduce=None)
    for side in ("left", "right"):
        for j in rigid:
            assert float(np.std(series[f"{side}_{j}"])) < 1e-4, f"{side}_{j}"
    return bones


def axis_rot(axis: str, deg: float) -> np.ndarray:
    """Rotation by ``deg`` degrees about the world ``axis`` (``X``, ``Y`` or ``Z``), written out
    by hand: an independent reference for the importers' forward kinematics."""
    import numpy as np

    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return {
        "X": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "Y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        "Z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis]


class StubBus:
    """A runner's bus with no sockets: no input unless a subclass gives some, publishes kept in
    ``published`` as (topic, frame or payload, stamp), peer upkeep a no-op."""

    inputs: frozenset[str] = frozenset()

    def __init__(self) -> None:
        self.published: list[tuple[str, object, int]] = []

    def stamp(self) -> int:
        return time.monotonic_ns()

    def recv_all(self, max_messages: int = 10000) -> list[tuple[str, bytes]]:
        return []

    def publish(self, topic: str, frame: object, *, block_ms: int = 0) -> bool:
        self.published.append((topic, frame, self.stamp()))
        return True

    def publish_raw(self, topic: str, payload: bytes, *, block_ms: int = 0) -> bool:
        self.published.append((topic, payload, self.stamp()))
        return True

    def refresh_peers(self) -> int:
        return 0

    def poll_subscriptions(self) -> None:
        pass

    def close(self) -> None:
        pass
