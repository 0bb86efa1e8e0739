"""The topic table: the single source of truth for what flows on the bus.

Name -> frame type, nominal rate, recorded or not. Health checks (``puppet topic hz``, the
supervisor's status table), the recorder and replay all read this table.

A topic may be namespaced for several performers/pipelines: ``p2/capture.skeleton`` is the topic
``capture.skeleton`` in namespace ``p2``; it has the same spec. Names are matched exactly after
receive (ZeroMQ subscriptions match prefixes).
"""

from __future__ import annotations

from dataclasses import dataclass

from protocol import frames as f


@dataclass(frozen=True)
class TopicSpec:
    """One row of the topic table."""

    name: str
    frame: type[f.Frame]
    rate_hz: float  # nominal; 0 = event-driven (no rate expectation)
    recorded: bool
    doc: str


_TABLE: tuple[TopicSpec, ...] = (
    TopicSpec("capture.skeleton", f.Skeleton, 30.0, True, "performer skeletons from capture/replay"),
    TopicSpec("mapping.direct", f.DirectPose, 30.0, True, "direct feature mapping y_D = A x + b"),
    TopicSpec("classify.coupled", f.CoupledPose, 30.0, True, "motion coupling y_M with weight"),
    TopicSpec("classify.state", f.ClassifierState, 30.0, True, "classifier queues and decision"),
    TopicSpec("creature.pose", f.CreaturePose, 30.0, True, "blended creature pose (Eq. 7)"),
    TopicSpec("servo.command", f.ServoCommand, 50.0, True, "goal ticks written to the bus"),
    TopicSpec("servo.state", f.ServoState, 10.0, True, "servo telemetry"),
    TopicSpec("sys.estop", f.EStop, 0.0, True, "emergency stop requests"),
    TopicSpec("sys.heartbeat", f.Heartbeat, 1.0, True, "1 Hz health of every service"),
    TopicSpec("sys.log", f.Log, 0.0, True, "status and log lines"),
)

TOPICS: dict[str, TopicSpec] = {t.name: t for t in _TABLE}


class UnknownTopic(KeyError):
    """A topic name not in the table."""


def split_namespace(topic: str) -> tuple[str, str]:
    """``"p2/capture.skeleton"`` -> ``("p2", "capture.skeleton")``; no namespace -> ``""``."""
    ns, sep, base = topic.rpartition("/")
    return (ns, base) if sep else ("", topic)


def with_namespace(namespace: str, base: str) -> str:
    """Inverse of :func:`split_namespace`."""
    return f"{namespace}/{base}" if namespace else base


def spec(topic: str) -> TopicSpec:
    """The table row for ``topic`` (namespaces stripped); raises :class:`UnknownTopic`."""
    base = split_namespace(topic)[1]
    try:
        return TOPICS[base]
    except KeyError:
        known = ", ".join(sorted(TOPICS))
        raise UnknownTopic(f"unknown topic {topic!r}; known topics: {known}") from None


def is_known(topic: str) -> bool:
    """True if ``topic`` (namespaces stripped) is in the table."""
    return split_namespace(topic)[1] in TOPICS
