"""The stage's camera view: the webcam's thumbnail and 2-D landmarks, only while a page asks.

A stage page that shows the camera (``?camera=1``, key ``v``) polls ``POST /api/camera``. Each
poll renews a request (:meth:`CameraView.request`: the capture's ``camera[-<namespace>].want``
file in the run directory, its mtime touched at most every 0.5 s) and returns the newest preview
record the webcam worker wrote beside it (:func:`hw.sources.webcam.preview_record`), validated and
size-bounded here (:meth:`CameraView.latest`). Without a request for
:data:`~hw.sources.webcam.PREVIEW_LEASE_S` the worker stops making thumbnails: no page showing
the camera costs the pose path nothing. The request file and the record live in the stack's
private run directory (mode 0700, files 0600; docs/security.md).
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Annotated, Any

import msgspec
from msgspec import Meta

from hw.sources.webcam import (
    NUM_LANDMARKS,
    PREVIEW_LEASE_S,
    PREVIEW_MAX_BYTES,
    PREVIEW_MAX_SIZE,
    preview_paths,
)

#: A record whose frame was grabbed longer ago than this is reported stale (the camera stopped).
STALE_S = 2.0
#: The request file's mtime is renewed at most this often.
TOUCH_S = 0.5

Landmark = Annotated[list[float], Meta(min_length=3, max_length=3)]


class PreviewRecord(msgspec.Struct, forbid_unknown_fields=True):
    """The preview record as the worker writes it (bounds: a damaged or foreign file is refused)."""

    v: int
    index: Annotated[int, Meta(ge=0)]
    grab_ns: Annotated[int, Meta(ge=0)]
    width: Annotated[int, Meta(ge=1, le=16384)]
    height: Annotated[int, Meta(ge=1, le=16384)]
    thumb_width: Annotated[int, Meta(ge=1, le=PREVIEW_MAX_SIZE)]
    thumb_height: Annotated[int, Meta(ge=1, le=PREVIEW_MAX_SIZE)]
    found: bool
    landmarks: Annotated[list[Landmark], Meta(max_length=NUM_LANDMARKS)]
    jpeg: Annotated[str, Meta(max_length=PREVIEW_MAX_BYTES)]


_decoder = msgspec.json.Decoder(PreviewRecord)


class CameraView:
    """The stage's side of the camera view for the capture in ``namespace`` of the stack in ``run_dir``
    (the capture without a namespace too, when the stage has one: a capture with one stream per
    performer writes its camera unprefixed)."""

    def __init__(self, run_dir: Path, namespace: str = "", clock_ns: Any = time.monotonic_ns) -> None:
        self.candidates = [preview_paths(Path(run_dir), namespace)]
        if namespace:
            self.candidates.append(preview_paths(Path(run_dir), ""))
        self.clock_ns = clock_ns
        self._touched = -1e9
        self.requests = 0
        self.served = 0
        self.refused = 0  # records that failed validation or were too big

    def request(self) -> None:
        """Ask the webcam worker for thumbnails (for the next PREVIEW_LEASE_S)."""
        self.requests += 1
        now = time.monotonic()
        if now - self._touched < TOUCH_S:
            return
        self._touched = now
        for _, want in self.candidates:
            try:
                fd = os.open(want, os.O_WRONLY | os.O_CREAT, 0o600)
                os.close(fd)
                os.utime(want)
            except OSError:
                pass

    def latest(self) -> dict[str, Any]:
        """The newest preview (``ok``, the record's fields, ``age_ms``), or ``ok: false`` and ``why``."""
        best: tuple[float, Path] | None = None
        for record, _ in self.candidates:
            try:
                mtime = record.stat().st_mtime
            except OSError:
                continue
            if best is None or mtime > best[0]:
                best = (mtime, record)
        if best is None:
            return {"ok": False, "why": "no camera image yet: the capture is not a webcam, or it is starting "
                                        f"(thumbnails follow within {PREVIEW_LEASE_S:g} s of asking)"}
        try:
            with open(best[1], "rb") as fh:
                data = fh.read(PREVIEW_MAX_BYTES + 1)
            if len(data) > PREVIEW_MAX_BYTES:
                raise ValueError(f"record larger than {PREVIEW_MAX_BYTES} bytes")
            rec = _decoder.decode(data)
            if not rec.jpeg.startswith("/9j/"):  # base64 of the JPEG start of image FF D8 FF
                raise ValueError("not a JPEG")
        except (OSError, ValueError, msgspec.DecodeError) as exc:
            self.refused += 1
            return {"ok": False, "why": f"camera image unreadable: {str(exc)[:200]}"}
        age_ms = (self.clock_ns() - rec.grab_ns) / 1e6
        if age_ms > STALE_S * 1e3:
            return {"ok": False, "why": f"camera image is {age_ms / 1e3:.1f} s old: the camera stopped?",
                    "age_ms": round(age_ms, 1)}
        self.served += 1
        return {"ok": True, **msgspec.structs.asdict(rec), "age_ms": round(age_ms, 1)}

    def stats(self) -> dict[str, int]:
        return {"requests": self.requests, "served": self.served, "refused": self.refused}
