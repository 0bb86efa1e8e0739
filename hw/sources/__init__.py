"""Skeleton sources for the capture service: OpenNI2/NiTE2, OSC, motion files, recordings.

Every source implements :class:`~hw.sources.base.SkeletonSource` and yields
:class:`~hw.sources.base.RawSkeleton` records in the stack convention; modules import their
optional dependencies (``openni``, ``python-osc``) only when used.
"""

from hw.sources.base import (
    EXIT_SOURCE_UNAVAILABLE,
    DeviceClock,
    RawSkeleton,
    SkeletonSource,
    SourceUnavailable,
)

__all__ = ["EXIT_SOURCE_UNAVAILABLE", "DeviceClock", "RawSkeleton", "SkeletonSource", "SourceUnavailable"]
