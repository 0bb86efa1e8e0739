"""The node contract: what a service is, as the runner and the supervisor see it.

A service subclasses :class:`Node`. It declares its ``Config`` struct and its topics
(:class:`Declaration`), and implements any of ``start``, ``on_frame``, ``on_raw``, ``on_tick``
and ``close``, each returning the frames to publish as ``(topic, frame)`` pairs (:data:`Output`,
or ``(topic, bytes)`` for pre-encoded payloads). The node itself never touches sockets or clocks:
the runner passes ``now_ns`` in, so tests drive a node directly with made-up times and recorded
frames.

The rest of the runtime builds on this module and this module on none of it:
:mod:`services.runtime.runner` is the loop around a node (bus, latest-value input draining
within a budget, the rate keeper, the 1 Hz heartbeat, log forwarding, signals, a ``close()``
that always runs) and :mod:`services.runtime.entry` the process entry point
(``python -m services.node SPEC``: the node built from its spec, the warm standby).
"""

from __future__ import annotations

import collections
import logging
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import msgspec

from protocol import frames as f

InputPolicy = Literal["latest", "all"]
#: Exit codes of a service process (``python -m services.node``): 0 finished, 1 crashed while
#: running, 3 could not start (bad config or input file: the message says which), 4 its device
#: or vendor library is unavailable (capture sensor, servo port). The supervisor does not restart
#: 3 and 4: they do not fix themselves.
EXIT_CRASHED = 1
EXIT_CANNOT_START = 3
EXIT_UNAVAILABLE = 4
PERMANENT_EXIT_CODES: dict[int, str] = {
    EXIT_CANNOT_START: "could not start (bad configuration or input)",
    EXIT_UNAVAILABLE: "device or library unavailable",
}
Output = tuple[str, f.Frame | bytes]
Outputs = Iterable[Output] | None

#: Default input budget per loop turn (see :class:`Declaration`): messages off the socket, and
#: milliseconds of handling.
DRAIN_MAX = 1000
DRAIN_MS = 5.0


class EmptyConfig(msgspec.Struct, forbid_unknown_fields=True):
    """For services without options."""


@dataclass
class Declaration:
    """What a node subscribes to and publishes (the supervisor reads it before starting)."""

    inputs: dict[str, InputPolicy] = field(default_factory=dict)
    outputs: list[str] = field(default_factory=list)
    raw_inputs: bool = False  # deliver validated payload bytes to on_raw() instead of on_frame()
    tick_hz: float = 0.0  # call on_tick() at this rate (0 = never)
    recv_hwm: int = 1000
    nodrop: bool = False  # publisher back-pressure instead of dropping (replay --max)
    #: The input budget of one loop turn (issue 17 item 10): at most ``drain_max`` messages are
    #: taken off the socket, and their handling stops after ``drain_ms`` or when a tick or the
    #: heartbeat falls due, whichever comes first (the rest waits for the next turn). A flood
    #: of input, valid or not, then never delays the node's own schedule by more than about
    #: ``drain_ms`` plus one frame's handling.
    drain_max: int = DRAIN_MAX
    drain_ms: float = DRAIN_MS
    #: > 0: read input ahead into a queue of at most this many messages and ``queue_max_bytes``
    #: payload bytes (a sink that must not lose a burst: the recorder). A message that does not
    #: fit is dropped and counted (``dropped`` in the heartbeat; a warning at most every 5 s).
    #: 0: input waits in the socket (bounded by ``recv_hwm``) until the node takes it.
    queue_max: int = 0
    queue_max_bytes: int = 0
    #: Read input on the node's own schedule only: the loop sleeps until a tick (or the
    #: heartbeat) falls due, handles one budget of input, then ticks. For a control loop whose
    #: input only matters at its tick (the servo): a flood costs at most one budget per tick,
    #: and the process stays a sleeper that the scheduler wakes on time instead of a busy
    #: reader it makes wait its turn. Input then waits up to one tick period.
    pace_input: bool = False
    #: > 0: the loop's thread asks the scheduler for CPU slices this short, in microseconds
    #: (Linux 6.12+, no privilege needed; :func:`services.runtime.entry.request_cpu_slice`): it
    #: then runs sooner when it wakes on a busy machine, at the same CPU share. For a control
    #: loop that wakes often for a little work (the servo).
    cpu_slice_us: float = 0.0


class Node:
    """Base class of every service. Subclasses set ``Config`` and override the hooks."""

    Config: ClassVar[type[msgspec.Struct]] = EmptyConfig
    #: The stack (launch) this node runs in and its run directory; set by :func:`services.runtime.entry.build_node`.
    run_name: str = ""
    run_dir: str = ""
    #: Set when the stop is hurried (a second stop signal, or SIGUSR1 from the supervisor after a
    #: second Ctrl-C): ``close()`` skips what only makes the stop graceful (the servo's ease to
    #: rest) but still does what makes it safe (torque to its safe state, files closed).
    hurry: bool = False

    def __init__(self, name: str, config: Any, launch_text: str = "") -> None:
        self.name = name
        self.config = config
        self.launch_text = launch_text
        self.exit_code: int | None = None  # set to finish the service by itself
        #: Valid frames refused by their meaning, per reason (:meth:`refuse`; in the heartbeat).
        self.refusals: collections.Counter[str] = collections.Counter()
        self._refusal_log: dict[str, float] = {}

    def refuse(self, reason: str, topic: str, detail: str = "") -> None:
        """Count a valid frame refused for what it says (``late``, ``stale``,
        ``implausible-time``, ...): the heartbeat's ``refused`` total, and a warning per reason
        at most every 5 s. Decoding failures are counted by the runner's decoder instead."""
        self.refusals[reason] += 1
        now = time.monotonic()
        last = self._refusal_log.get(reason)
        if last is None or now - last >= 5.0:
            self._refusal_log[reason] = now
            logging.getLogger(f"services.{type(self).__name__}").warning(
                "refused frame on %s: %s%s [%d %s so far]", topic, reason, f": {detail[:200]}" if detail else "",
                self.refusals[reason], reason,
            )

    @classmethod
    def declare(cls, config: Any) -> Declaration:
        """Topics and loop settings for ``config`` (called before the process starts too)."""
        return Declaration()

    def start(self, now_ns: int) -> Outputs:
        """Called once, after the subscribers the launch file expects have joined."""
        return None

    def screen(self, topic: str, payload: bytes) -> str | None:
        """A cheap look at an input's bytes before anything decodes it: a refusal reason (the
        frame is dropped and counted as :meth:`refuse` does) or None (decode it).

        The runner calls it on every message it takes off the socket, after the decoder's own
        byte checks and before latest-value selection, so a flood of frames this node would
        refuse anyway is neither decoded nor able to displace the newest good frame of a
        latest-value topic. It must only refuse what decoding would refuse too: overriding it
        is optional (the servo refuses poses that cannot be for its rig)."""
        return None

    def on_frame(self, topic: str, frame: f.Frame, now_ns: int) -> Outputs:
        """A validated input frame."""
        return None

    def on_raw(self, topic: str, payload: bytes, frame: f.Frame, now_ns: int) -> Outputs:
        """An input payload as received, already validated as ``frame`` (only when
        ``Declaration.raw_inputs``; recorders keep the exact bytes)."""
        return None

    def due_ns(self) -> int | None:
        """Absolute monotonic time at which ``on_tick`` should run next, or None.

        For nodes with their own schedule (replay at recorded times); combines with
        ``tick_hz``.
        """
        return None

    def wake_fd(self) -> int | None:
        """A file descriptor that turns readable when the node has work, or None (asked once,
        after ``start``).

        The loop waits on it with its inputs and runs ``on_tick`` as soon as it is readable, so
        a node fed by a worker (the webcam's pose model) hands a result on the moment it is
        done instead of at the next tick. ``on_tick`` must drain it: it is level-triggered.
        """
        return None

    def on_tick(self, now_ns: int) -> Outputs:
        """Periodic work at ``Declaration.tick_hz``, and whenever ``wake_fd`` is readable."""
        return None

    def close(self, now_ns: int) -> Outputs:
        """Always called when the service stops (signal, error or finish)."""
        return None

    def status(self) -> str:
        """A one-word state for the heartbeat."""
        return "running"


def iter_outputs(outs: Outputs) -> Iterator[Output]:
    """Normalise a hook's return value."""
    if outs:
        yield from outs
