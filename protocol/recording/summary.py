"""What a recording holds, summarised: :class:`RecordingInfo` (built by
:meth:`protocol.recording.reader.RecordingReader.info`) and :func:`format_info`, the
``puppet info`` text (in the manner of ``ros2 bag info``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from protocol.recording.layout import RESERVED_METADATA_KEYS


@dataclass
class TopicInfo:
    """Per-topic summary of a recording.

    ``rate_hz`` is ``(count - 1) / (last_ns - first_ns)`` in Hz (0.0 with fewer than two
    messages or when they share one timestamp).
    """

    topic: str
    frame_kind: str
    count: int
    first_ns: int
    last_ns: int
    rate_hz: float


@dataclass
class RecordingInfo:
    """Summary of a recording, as printed by :func:`format_info`.

    Times are log times in nanoseconds (the clock the recorder used, usually monotonic).
    ``start_ns``/``end_ns`` are 0 for a recording without messages.
    """

    path: Path
    size_bytes: int
    protocol_version: int
    metadata: dict[str, str]
    start_ns: int
    end_ns: int
    duration_s: float
    message_count: int
    topics: list[TopicInfo] = field(default_factory=list)
    truncated: bool = False
    #: Chunks that failed their CRC, decompression or a size limit (see ``verify``).
    damaged_chunks: int = 0
    #: Chunks checked (0: not verified; counts then come from the indexes only).
    chunks_checked: int = 0
    #: One line per damaged chunk (where and why), at most 10.
    damage: list[str] = field(default_factory=list)


def human_size(n: int) -> str:
    size = float(n)
    for unit in ("B", "KiB", "MiB", "GiB"):
        if size < 1024 or unit == "GiB":
            return f"{size:.0f} {unit}" if unit == "B" else f"{size:.1f} {unit}"
        size /= 1024
    return f"{n} B"  # unreachable


def _short(value: str, width: int = 60) -> str:
    if "\n" in value.strip():
        return f"<{len(value.splitlines())} lines>"
    value = value.strip()
    return value if len(value) <= width else value[: width - 3] + "..."


def format_info(info: RecordingInfo) -> str:
    """Human-readable summary of a recording, in the manner of ``ros2 bag info``."""
    if info.damaged_chunks:
        of = f" of {info.chunks_checked}" if info.chunks_checked else ""
        state = (
            f"damaged: {info.damaged_chunks}{of} chunks unreadable (CRC, decompression or size "
            "limit); replay skips them" + (", and truncated" if info.truncated else "")
        )
    elif info.truncated:
        state = "truncated (recovered up to the last complete chunk)"
    else:
        state = "complete" + (f" ({info.chunks_checked} chunks verified)" if info.chunks_checked else "")
    rows = [
        ("File", str(info.path)),
        ("Size", f"{human_size(info.size_bytes)} ({info.size_bytes} bytes)"),
        ("State", state),
        ("Protocol version", str(info.protocol_version)),
        ("Package version", info.metadata.get("package_version", "unknown")),
        ("Created", info.metadata.get("created", "unknown")),
        ("Duration", f"{info.duration_s:.3f} s"),
        ("Start", f"{info.start_ns / 1e9:.9f} s ({info.start_ns} ns)"),
        ("End", f"{info.end_ns / 1e9:.9f} s ({info.end_ns} ns)"),
        ("Messages", str(info.message_count)),
    ]
    for key in sorted(info.metadata):
        if key not in RESERVED_METADATA_KEYS:
            rows.append((key.capitalize() if key.islower() else key, _short(info.metadata[key])))
    width = max(len(k) for k, _ in rows) + 2
    lines = [f"{k + ':':<{width}}{v}" for k, v in rows]
    lines.append("Topics:")
    header = ("topic", "kind", "count", "rate Hz")
    table = [(t.topic, t.frame_kind, str(t.count), f"{t.rate_hz:.2f}") for t in info.topics]
    widths = [max(len(r[i]) for r in [header, *table]) for i in range(4)]

    def fmt(r: tuple[str, str, str, str]) -> str:
        return (
            f"  {r[0]:<{widths[0]}}  {r[1]:<{widths[1]}}  {r[2]:>{widths[2]}}  {r[3]:>{widths[3]}}"
        )

    lines.append(fmt(header))
    lines.extend(fmt(r) for r in table)
    if not table:
        lines.append("  (no messages)")
    if info.damage:
        lines.append("Damage:")
        lines.extend(f"  {d}" for d in info.damage)
        if info.damaged_chunks > len(info.damage):
            lines.append(f"  ... and {info.damaged_chunks - len(info.damage)} more")
    return "\n".join(lines)
