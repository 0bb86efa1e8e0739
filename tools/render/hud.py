"""The heads-up display of the offline renderer, drawn with Pillow onto a finished frame.

Creature panel (top left): the active cycle class (or ``direct`` when none is active), the
blend weight w as a bar, and one queue-fill bar per class (the active class highlighted, this
frame's SVM decision marked). Bottom left: take time, frame number, pose sequence number and
pose flags. Performer panel (top left of the right half): the performer and the skeleton's
tracking flags. The HUD text is sized from the frame height so it reads the same at any size.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import NDArray
from PIL import Image, ImageDraw, ImageFont

from protocol import frames as f

_SKEL_FLAG_NAMES = (
    (f.SKEL_LOST, "LOST"),
    (f.SKEL_STALE, "STALE"),
    (f.SKEL_EXTRAPOLATED, "extrapolated"),
    (f.SKEL_SWAP_SUSPECT, "swap fixed"),
)
_POSE_FLAG_NAMES = ((f.POSE_HOLD, "HOLD"), (f.POSE_PARTIAL, "partial"))

TEXT = (235, 238, 242)
DIM = (160, 166, 176)
ACCENT = (255, 196, 64)
BAR_BG = (60, 64, 72)
BAR_FG = (120, 180, 255)


@dataclass
class HudInfo:
    """What one frame's HUD shows."""

    creature: str
    time_s: float
    frame: int
    num_frames: int
    pose_seq: int = -1
    pose_flags: int = 0
    classes: list[str] = field(default_factory=list)
    fill: list[float] = field(default_factory=list)
    active: int = -1
    decision: int = -1
    weight: float = 0.0
    has_state: bool = False
    performer: int = 0
    skeleton_flags: int | None = None  # None: no skeleton yet


@lru_cache(maxsize=8)
def _font(size: int) -> Any:
    # Pillow's built-in scalable font (no font files needed on the machine).
    return ImageFont.load_default(size=size)


def _flags(value: int, names: tuple[tuple[int, str], ...]) -> str:
    return " ".join(n for bit, n in names if value & bit)


def _shade(img: NDArray[np.uint8], box: tuple[int, int, int, int], k: float = 0.45) -> None:
    """Darken ``box`` (x0, y0, x1, y1) in place so text on it reads on any background."""
    x0, y0, x1, y1 = (max(v, 0) for v in box)
    region = img[y0:y1, x0:x1]
    region[...] = (region.astype(np.uint16) * int(k * 256) >> 8).astype(np.uint8)


def draw_hud(
    frame: NDArray[np.uint8], info: HudInfo, split_x: int | None = None
) -> NDArray[np.uint8]:
    """A copy of ``frame`` (H, W, 3) with the HUD drawn; ``split_x`` is the performer panel's
    left edge (default: the middle)."""
    img = np.array(frame, dtype=np.uint8, copy=True)
    h, w = img.shape[:2]
    split = w // 2 if split_x is None else split_x
    size = max(10, round(h / 34))
    pad = max(4, size // 2)
    line = round(size * 1.35)
    font, small = _font(size), _font(max(9, round(size * 0.8)))
    n_cls = len(info.classes) if info.has_state else 0
    bar_w = max(60, min(split // 3, 14 * size))

    # Boxes first (numpy), then all text and bars (one Pillow pass).
    top_lines = 2 + n_cls
    box_w = pad * 3 + bar_w + 9 * size
    _shade(img, (pad, pad, pad + box_w, pad + top_lines * line + pad))
    _shade(img, (pad, h - pad - line - pad, pad + min(split - 2 * pad, 30 * size), h - pad))
    _shade(
        img,
        (split + pad, pad, split + pad + min(w - split - 2 * pad, 16 * size), pad + 2 * line + pad),
    )
    if 0 < split < w:
        img[:, split - 1 : split + 1] = (25, 27, 31)

    pil = Image.fromarray(img)
    d = ImageDraw.Draw(pil)
    x, y = 2 * pad, 2 * pad
    active = (
        info.classes[info.active]
        if info.has_state and 0 <= info.active < len(info.classes)
        else "direct"
    )
    d.text(
        (x, y), f"{info.creature}: {active}", font=font, fill=ACCENT if active != "direct" else TEXT
    )
    y += line
    d.text((x, y), "w", font=font, fill=DIM)
    _bar(
        d,
        x + 2 * size,
        y + size // 5,
        bar_w,
        size * 3 // 4,
        info.weight if info.has_state else 0.0,
        ACCENT,
    )
    d.text(
        (x + 2 * size + bar_w + pad, y),
        f"{info.weight:.2f}" if info.has_state else "-",
        font=font,
        fill=TEXT,
    )
    for k in range(n_cls):
        y += line
        name = info.classes[k]
        fill = info.fill[k] if k < len(info.fill) else 0.0
        color = ACCENT if k == info.active else BAR_FG
        _bar(d, x + 2 * size, y + size // 5, bar_w, size * 3 // 4, fill, color)
        mark = " <" if k == info.decision else ""
        d.text(
            (x + 2 * size + bar_w + pad, y),
            f"{name}{mark}",
            font=small,
            fill=TEXT if k == info.active else DIM,
        )

    flags = _flags(info.pose_flags, _POSE_FLAG_NAMES)
    seq = f"seq {info.pose_seq}" if info.pose_seq >= 0 else ""
    status = f"t {info.time_s:7.2f} s   frame {info.frame + 1}/{info.num_frames}   {seq}  {flags}"
    d.text((x, h - pad - line), status.rstrip(), font=small, fill=TEXT)

    px = split + 2 * pad
    d.text((px, 2 * pad), f"performer {info.performer}", font=font, fill=TEXT)
    if info.skeleton_flags is None:
        status = "no skeleton yet"
    else:
        status = _flags(info.skeleton_flags, _SKEL_FLAG_NAMES) or "tracked"
    lost = info.skeleton_flags is not None and info.skeleton_flags & (f.SKEL_LOST | f.SKEL_STALE)
    d.text((px, 2 * pad + line), status, font=small, fill=(255, 110, 90) if lost else DIM)
    return np.asarray(pil)


def _bar(
    d: ImageDraw.ImageDraw,
    x: int,
    y: int,
    w: int,
    h: int,
    value: float,
    color: tuple[int, int, int],
) -> None:
    d.rectangle((x, y, x + w, y + h), fill=BAR_BG)
    v = min(max(float(value), 0.0), 1.0)
    if v > 0:
        d.rectangle((x, y, x + max(1, round(w * v)), y + h), fill=color)
