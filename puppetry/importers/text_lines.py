"""Reading a text file line by line with a bound on each line's length (size bombs)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import TextIO

from puppetry.importers.errors import PerformanceImportError


def bounded_lines(
    fh: TextIO, path: str | Path, max_chars: int, too_long: str
) -> Iterator[tuple[int, str]]:
    """``(line number, text)`` of every line of ``fh`` (newline kept), each at most ``max_chars``.

    A longer line raises :class:`PerformanceImportError` with the message ``too_long`` without
    reading more than ``max_chars + 1`` characters of it; a read error raises one naming the line.
    """
    no = 0
    while True:
        try:
            text = fh.readline(max_chars + 1)
        except OSError as e:
            raise PerformanceImportError(path, no + 1, f"cannot read: {e.strerror or e}") from None
        if not text:
            return
        no += 1
        if len(text) > max_chars and not text.endswith("\n"):
            raise PerformanceImportError(path, no, too_long)
        yield no, text
