"""The one error every importer raises for a bad input file."""

from __future__ import annotations

from pathlib import Path


class PerformanceImportError(ValueError):
    """A performance file that cannot be imported.

    The message reads ``FILE:LINE: what was wrong (what was expected)``; the parts are also
    available as attributes (``line`` is ``None`` when the problem is not tied to one line, e.g.
    a joint map missing joints).
    """

    def __init__(self, file: str | Path | None, line: int | None, message: str) -> None:
        self.file = str(file) if file is not None else "<input>"
        self.line = line
        self.detail = message
        where = self.file if line is None else f"{self.file}:{line}"
        super().__init__(f"{where}: {message}")
