"""Shared test helpers: short run dirs, bounded waiting, sample frames."""

from __future__ import annotations

import shutil
import struct
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from protocol import frames as f


@contextmanager
def short_run_dir() -> Iterator[Path]:
    """A run directory short enough for ipc:// socket paths."""
    d = Path(tempfile.mkdtemp(prefix="pp-", dir="/tmp"))
    try:
        yield d
    finally:
        shutil.rmtree(d, ignore_errors=True)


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
