"""Bench-only building blocks shared by the bus and chain benchmarks.

- :class:`RelayNode`: a real :class:`services.runtime.node.Node` that republishes every frame it
  receives on another topic, optionally recording the hop latency seen at ``on_frame``.
- :func:`run_relay`: a child-process entry point running a :class:`Runner` around it.
- :func:`make_skeleton`: a realistic Skeleton frame (45 positions + 15 confidences).

Not a ``bench_*.py`` file, so ``run_all.py`` does not run it.
"""

from __future__ import annotations

import random
import signal
import time
from typing import Any

import common  # noqa: F401  (puts the repository on sys.path)
import msgspec

from protocol import frames as f
from services.runtime.config import NodeSpec
from services.runtime.node import Declaration, Node, Outputs
from services.runtime.runner import Runner

#: ``Skeleton.source`` of frames sent only to warm the path up; never measured.
WARMUP = "warmup"
#: ``Skeleton.source`` of measured frames.
MEASURED = "bench"


def make_skeleton(seed: int = 1) -> f.Skeleton:
    """A validated Skeleton with realistic values: 15 joints x 3 floats and 15 confidences."""
    rnd = random.Random(seed)
    pos = [round(rnd.uniform(-1.0, 2.0), 6) for _ in range(3 * f.NUM_JOINTS)]
    conf = [round(rnd.uniform(0.5, 1.0), 3) for _ in range(f.NUM_JOINTS)]
    return f.Skeleton(performer=0, source=MEASURED, pos=pos, conf=conf, flags=f.SKEL_TRACKED)


class RelayConfig(msgspec.Struct, forbid_unknown_fields=True):
    """Which topic to relay to which, with which input policy."""

    in_topic: str = "capture.skeleton"
    out_topic: str = "h1/capture.skeleton"
    policy: str = "all"  # "all" or "latest" (Declaration input policy)
    record: bool = False  # record now - t_ns at on_frame (microseconds)
    nodrop: bool = False  # publisher back-pressure instead of dropping


class RelayNode(Node):
    """Republishes each input frame unchanged (``t_ns``/``src_t_ns`` kept) on ``out_topic``."""

    Config = RelayConfig

    def __init__(self, name: str, config: RelayConfig, launch_text: str = "") -> None:
        super().__init__(name, config, launch_text)
        self.lat_us: list[float] = []
        self.received = 0

    @classmethod
    def declare(cls, config: RelayConfig) -> Declaration:
        """One input, one output; ``nodrop`` as configured."""
        return Declaration(
            inputs={config.in_topic: config.policy},  # type: ignore[dict-item]
            outputs=[config.out_topic],
            nodrop=config.nodrop,
        )

    def on_frame(self, topic: str, frame: f.Frame, now_ns: int) -> Outputs:
        """Record the hop latency (after decode, as a step would see it) and pass it on."""
        if self.config.record and isinstance(frame, f.Skeleton) and frame.source == MEASURED:
            self.lat_us.append((time.monotonic_ns() - frame.t_ns) / 1000.0)
        self.received += 1
        return [(self.config.out_topic, frame)]


def run_relay(name: str, run_dir: str, config: dict[str, Any], expect: dict[str, int], q: Any) -> None:
    """Child entry point: run a RelayNode under the real Runner until SIGTERM/SIGINT.

    Puts ``(name, {"lat_us": [...], "received", "frames_in", "frames_out", "dropped"})`` on ``q``.
    """
    spec = NodeSpec(
        name=name,
        type="bench-relay",
        run_dir=run_dir,
        config=config,
        expect_subscribers=expect,
        wait_subscribers_s=10.0,
    )
    node = RelayNode(name, msgspec.convert(config, RelayConfig))
    runner = Runner(node, spec)
    signal.signal(signal.SIGTERM, runner.request_stop)
    signal.signal(signal.SIGINT, runner.request_stop)
    runner.run()
    q.put(
        (
            name,
            {
                "lat_us": node.lat_us,
                "received": node.received,
                "frames_in": runner.stats.frames_in,
                "frames_out": runner.stats.frames_out,
                "dropped": runner.stats.dropped,
                "send_dropped": runner.bus.send_dropped,
                "cpu_s": time.process_time(),
            },
        )
    )
