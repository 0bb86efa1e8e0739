"""The servo's real-time loop (``realtime_priority``, issue 17 item 10): off by default in code, on in the show launch file."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.faultstack import PUPPET

REPO = Path(__file__).resolve().parents[1]

CHILD = """
import os, sys, threading, time
from services.servo.node import ServoNode, ServoServiceConfig
node = ServoNode("servo", ServoServiceConfig(puppet=sys.argv[1], realtime_priority=7))
t = threading.Thread(target=time.sleep, args=(5,), daemon=True)  # another thread, as the orphan guard
t.start()
node._realtime(node.config.realtime_priority)
for tid in sorted(os.listdir("/proc/self/task")):
    print(os.sched_getscheduler(int(tid)) == os.SCHED_FIFO, os.sched_getparam(int(tid)).sched_priority)
"""


def _may_realtime() -> bool:
    try:
        import resource

        return os.geteuid() == 0 or resource.getrlimit(resource.RLIMIT_RTPRIO)[0] >= 7
    except (ImportError, OSError):
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux") or not _may_realtime(),
                    reason="needs SCHED_FIFO (root, CAP_SYS_NICE or an rtprio limit)")
def test_realtime_priority_puts_every_thread_of_the_process_under_sched_fifo() -> None:
    # In a child process: the test run itself must not turn real-time.
    out = subprocess.run([sys.executable, "-c", CHILD, str(PUPPET)], cwd=REPO, capture_output=True, text=True,
                         timeout=60, check=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    rows = [line.split() for line in out.stdout.splitlines()]
    assert len(rows) >= 2  # the loop's thread and the other one
    assert all(r == ["True", "7"] for r in rows), out.stdout


def test_realtime_priority_not_permitted_warns_and_changes_nothing(monkeypatch: pytest.MonkeyPatch,
                                                                   caplog: pytest.LogCaptureFixture) -> None:
    from services.servo.node import ServoNode, ServoServiceConfig

    node = ServoNode("servo", ServoServiceConfig(puppet=str(PUPPET), realtime_priority=20))
    calls: list[int] = []

    def refuse(pid: int, policy: int, param: object) -> None:
        calls.append(pid)
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    caplog.set_level(logging.WARNING, logger="services.servo")
    node._realtime(20)
    assert calls == [0]  # the loop's thread was tried, then nothing else
    msg = " ".join(r.getMessage() for r in caplog.records)
    assert "realtime_priority = 20: not permitted" in msg and "rtprio 20" in msg


def test_realtime_priority_is_bounded() -> None:
    import msgspec

    from services.servo.node import ServoServiceConfig

    with pytest.raises(msgspec.ValidationError):
        msgspec.convert({"realtime_priority": 100}, ServoServiceConfig)
    assert msgspec.convert({"realtime_priority": 99}, ServoServiceConfig).realtime_priority == 99


def test_the_show_launch_file_runs_the_servo_loop_real_time() -> None:
    """launch/demo.toml asks for SCHED_FIFO for the servo's loop (as ros2_control's controller
    manager does for its own): under a garbage flood the normal scheduler let the 10 ms loop
    sleep past the servos' 100 ms bus watchdog (bench/bench_flood.py)."""
    import msgspec

    from services.servo.node import ServoServiceConfig
    from services.supervisor.launch import parse_launch

    path = REPO / "launch" / "demo.toml"
    launch = parse_launch(path.read_text(), path)
    servos = [s for s in launch.services.values() if s.type == "servo"]
    assert servos, "the show launch file has a servo service"
    for s in servos:
        assert msgspec.convert(s.config, ServoServiceConfig).realtime_priority == 50, s.name
