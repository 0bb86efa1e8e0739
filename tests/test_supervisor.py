"""The supervisor and launch files: validation, start/stop order, restarts, no orphans.

Stacks run as real processes: the supervisor in a subprocess (``python -m services.supervisor``)
so tests can signal it, its services as its children. Tests observe through
``<run_dir>/supervisor.json`` (rewritten on every state change), the test nodes' events and seq
files, and process liveness. Every wait is a bounded polling loop that fails with a message.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from services.runtime.config import ConfigError
from services.runtime.paths import pid_alive
from services.supervisor.launch import parse_launch
from services.supervisor.supervisor import (
    RestartTracker,
    build_spec,
    expected_subscriber_names,
    expected_subscribers,
)
from tests.helpers import private_run_base

REPO = Path(__file__).resolve().parent.parent


def wait_for(cond: Callable[[], Any], timeout: float, what: str, interval: float = 0.005) -> Any:
    """Poll ``cond`` until truthy (returned) or fail after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(interval)


def group_alive(pgid: int) -> bool:
    """True if a live (non-zombie) process is left in process group ``pgid``.

    Zombies do not count: once the supervisor is gone, its dead children are reaped by init,
    which may take a while, but a zombie runs no code.
    """
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat", "rb") as fh:
                fields = fh.read().rsplit(b")", 1)[1].split()
        except OSError:
            continue
        # After the command: state, ppid, pgrp, ...
        if int(fields[2]) == pgid and fields[0] != b"Z":
            return True
    return False


@pytest.fixture
def base(monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """A short private directory (ipc:// paths must stay under 100 chars) as PUPPET_RUN_BASE."""
    with private_run_base(monkeypatch, "pp-") as d:
        yield d


class Stack:
    """A supervisor subprocess running one launch file."""

    def __init__(self, base: Path, name: str, toml: str, *, cli: list[str] | None = None) -> None:
        self.base = base
        self.name = name
        self.path = base / f"{name}.toml"
        self.path.write_text(textwrap.dedent(toml))
        self.run_dir = base / "run" / name
        self.out_path = base / f"{name}.out"
        self.err_path = base / f"{name}.err"
        cmd = cli or [sys.executable, "-m", "services.supervisor", str(self.path), "--no-table"]
        with open(self.out_path, "wb") as out, open(self.err_path, "wb") as err:
            self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=out, stderr=err)
        self.seen_pids: set[int] = set()

    def status(self) -> dict[str, Any] | None:
        try:
            data = json.loads((self.run_dir / "supervisor.json").read_text())
        except (OSError, ValueError):
            return None
        if data.get("pid") != self.proc.pid:
            return None  # not written by this supervisor
        for svc in data["services"].values():
            if svc["pid"]:
                self.seen_pids.add(svc["pid"])
        if data.get("standby_pid"):  # the warm standby must be gone at the end as well
            self.seen_pids.add(data["standby_pid"])
        return data

    def svc(self, name: str) -> dict[str, Any]:
        st = self.status()
        return st["services"][name] if st else {}

    def wait_state(self, name: str, state: str, timeout: float = 10.0) -> dict[str, Any]:
        return wait_for(
            lambda: (s := self.svc(name)) and s["state"] == state and s,
            timeout,
            f"{name} to be {state} (last: {self.svc(name)}); stderr:\n{self.stderr()[-3000:]}",
        )

    def wait_exit(self, timeout: float = 15.0) -> int:
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(
                f"supervisor still running after {timeout} s; stderr:\n{self.stderr()[-3000:]}"
            ) from None

    def stderr(self) -> str:
        return self.err_path.read_text(errors="replace")

    def wait_standby(self, timeout: float = 10.0) -> int:
        """The pid of the supervisor's warm standby, once it is ready (imports done)."""
        return wait_for(
            lambda: (st := self.status()) and st["standby_ready"] and st["standby_pid"],
            timeout,
            f"a ready warm standby (last: {self.status()})",
        )

    def stdout(self) -> str:
        return self.out_path.read_text(errors="replace")

    def assert_all_gone(self, timeout: float = 5.0) -> None:
        """No service process and no process in any service's group remains."""
        self.status()
        assert self.seen_pids, "no service pid was ever seen"
        wait_for(
            lambda: not any(pid_alive(p) or group_alive(p) for p in self.seen_pids),
            timeout,
            f"every service process to be gone: {sorted(self.seen_pids)}",
        )

    def cleanup(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)
        self.status()
        for pid in self.seen_pids:  # safety net: a failed test must not leak processes
            try:
                os.killpg(pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass


@pytest.fixture
def stacks() -> Iterator[list[Stack]]:
    made: list[Stack] = []
    yield made
    for s in made:
        s.cleanup()


def events(path: Path) -> list[tuple[str, str, int]]:
    out = []
    for line in path.read_text().splitlines():
        what, name, t = line.split()
        out.append((what, name, int(t)))
    return out


# A stack that reacts quickly: fast heartbeats, short waits.
FAST = """
[launch]
heartbeat_s = 0.2
heartbeat_timeout_s = 1.0
start_timeout_s = 5.0
stop_timeout_s = 2.0
wait_subscribers_s = 2.0
"""
#: The same without the supervisor's warm standby: every restart starts a new interpreter.
COLD = FAST.replace("[launch]\n", "[launch]\nwarm_standby = false\n")


# -- launch file validation (no processes) ---------------------------------------------------


def _parse(text: str) -> Any:
    return parse_launch(textwrap.dedent(text), Path("/tmp/x/demo.toml"))


GOOD_SERVICE = """
[services.tick]
type = "test.ticker"
"""


@pytest.mark.parametrize(
    ("text", "needles"),
    [
        ("[launch]\nheartbeat_timeot_s = 2\n" + GOOD_SERVICE, ["heartbeat_timeot_s", "[launch]"]),
        ("[bus]\ntransprt = 'tcp'\n" + GOOD_SERVICE, ["transprt", "[bus]"]),
        ("[extra]\na = 1\n" + GOOD_SERVICE, ["extra", "top level"]),
        (GOOD_SERVICE + "restrat = 'never'\n", ["restrat", "[services.tick]"]),
        (GOOD_SERVICE + "after = ['nobody']\n", ["nobody", "[services.tick]"]),
        (GOOD_SERVICE + "after = ['tick']\n", ["cycle", "tick -> tick"]),
        (
            GOOD_SERVICE + "after = ['b']\n[services.a]\ntype='test.ticker'\nafter=['tick']\n"
            "[services.b]\ntype='test.ticker'\nafter=['a']\n",
            ["cycle", "tick", "a", "b"],
        ),
        ("[services.x]\ntype = 'no.such.type'\n", ["no.such.type", "[services.x]"]),
        (GOOD_SERVICE + "[services.tick.config]\nrate_hzz = 5\n", ["rate_hzz", "tick"]),
        (GOOD_SERVICE + "[services.tick.config]\nrate_hz = 'fast'\n", ["tick", "rate_hz"]),
        (GOOD_SERVICE + "[services.tick.config]\nrate_hz = -1\n", ["tick", "rate_hz"]),
        (GOOD_SERVICE + "restart = 'sometimes'\n", ["[services.tick]", "restart"]),
        ("[services.x]\nafter = []\n", ["[services.x]", "type"]),
        ("[launch]\nstart_timeout_s = 1\n" + GOOD_SERVICE, ["start_timeout_s"]),
        ("[launch]\n", ["no [services"]),
        ("[services.'bad name']\ntype = 'test.ticker'\n", ["bad name"]),
    ],
)
def test_launch_validation_errors(text: str, needles: list[str]) -> None:
    with pytest.raises(ConfigError) as info:
        _parse(text)
    for needle in needles:
        assert needle in str(info.value), str(info.value)


def test_launch_defaults_and_order() -> None:
    lf = _parse(
        """
        [services.c]
        type = "test.ticker"
        after = ["b"]
        [services.b]
        type = "test.ticker"
        after = ["a", "off"]
        [services.a]
        type = "test.ticker"
        [services.off]
        type = "test.sink"
        enabled = false
        """
    )
    assert lf.name == "demo"  # the file stem
    assert lf.order == ("a", "b", "c")  # dependencies first, disabled left out
    assert lf.services["b"].after == ("a",)  # a disabled dependency is dropped
    a = lf.services["a"]
    assert (a.restart, a.max_restarts, a.restart_window_s) == ("on-failure", 5, 60.0)
    assert (a.backoff_initial_s, a.backoff_max_s, a.on_exit, a.critical) == (
        0.1,
        5.0,
        "ignore",
        False,
    )
    assert (lf.heartbeat_timeout_s, lf.start_timeout_s, lf.stop_timeout_s) == (3.0, 10.0, 3.0)
    assert lf.transport == "ipc"


def test_standby_state_for_the_live_table() -> None:
    from services.supervisor.foreground import _table
    from services.supervisor.standby import Standby
    from services.supervisor.supervisor import Supervisor

    off = Supervisor(_parse("[launch]\nwarm_standby = false\n" + GOOD_SERVICE))
    assert off.standby_state == "off"
    sup = Supervisor(_parse(GOOD_SERVICE))
    assert sup.standby_state == "none"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    sb = Standby.start(["services.runtime.node"], env, to_devnull=True)
    try:
        sup._standby = sb  # what _keep_standby does once the stack is up
        assert sup.standby_state in (f"importing (pid {sb.pid})", f"ready (pid {sb.pid})")
        wait_for(sb.ready, 20.0, "the standby's imports")
        assert sup.standby_state == f"ready (pid {sb.pid})"
        assert str(_table(sup).caption) == f"warm standby: ready (pid {sb.pid})"
    finally:
        sb.close()
    assert sb.proc.returncode == 0  # end of file on its stdin: it leaves quietly


def test_expected_subscribers() -> None:
    sink_first = _parse(
        """
        [services.sink]
        type = "test.sink"
        [services.tick]
        type = "test.ticker"
        after = ["sink"]
        [services.other]
        type = "test.sink"
        enabled = false
        """
    )
    # The disabled sink is not counted; the supervisor waits on sys.heartbeat.
    assert expected_subscribers(sink_first, "tick") == {"capture.skeleton": 1, "sys.heartbeat": 1}
    assert expected_subscribers(sink_first, "sink") == {"sys.heartbeat": 1}
    spec = build_spec(sink_first, "tick", Path("/tmp/r"), 1234)
    assert spec.supervisor_pid == 1234 and spec.run_dir == "/tmp/r"
    assert spec.expect_subscribers == {"capture.skeleton": 1, "sys.heartbeat": 1}
    # ... and by name: the enabled sink, not the disabled one.
    assert spec.expect_subscriber_names == ["sink"]
    # A restart waits by count only (its subscribers are running and reconnect themselves).
    again = build_spec(sink_first, "tick", Path("/tmp/r"), 1234, restart=True)
    assert again.expect_subscriber_names == [] and again.expect_subscribers == spec.expect_subscribers
    # A subscriber that has ended (or cannot start yet) is not waited for.
    assert expected_subscribers(sink_first, "tick", {"sink"}) == {"sys.heartbeat": 1}
    assert expected_subscriber_names(sink_first, "tick", {"sink"}) == []


def test_restart_tracker_backoff_and_window() -> None:
    t = RestartTracker(max_restarts=3, window_s=10.0, backoff_initial_s=0.1, backoff_max_s=0.3)
    assert t.on_failure(0.0) == pytest.approx(0.1)
    assert t.on_failure(1.0) == pytest.approx(0.2)
    assert t.on_failure(2.0) == pytest.approx(0.3)  # capped
    assert t.on_failure(3.0) is None  # a fourth restart within 10 s: give up
    # Once the first restart has left the window, one more is allowed.
    t2 = RestartTracker(max_restarts=2, window_s=10.0, backoff_initial_s=0.1, backoff_max_s=5.0)
    assert t2.on_failure(0.0) is not None and t2.on_failure(5.0) is not None
    assert t2.on_failure(9.0) is None
    assert t2.on_failure(10.5) == pytest.approx(0.4)
    t2.mark_stable()  # ran stably: the backoff starts over
    assert t2.on_failure(16.0) == pytest.approx(0.1)
    assert t2.total == 4


# -- running stacks ----------------------------------------------------------------------------


def test_start_order_follows_after_and_stop_is_reversed(base: Path, stacks: list[Stack]) -> None:
    ev = base / "events.txt"
    # File order is the opposite of the dependency order, so order cannot come from the file.
    s = Stack(
        base,
        "order",
        FAST
        + f"""
        [services.c]
        type = "test.ticker"
        after = ["b"]
        config = {{ events = "{ev}", rate_hz = 20 }}
        [services.b]
        type = "test.ticker"
        after = ["a"]
        config = {{ events = "{ev}", rate_hz = 20 }}
        [services.a]
        type = "test.ticker"
        config = {{ events = "{ev}", rate_hz = 20 }}
        """,
    )
    stacks.append(s)
    s.wait_state("c", "running")
    st = s.status()
    assert st is not None
    svc = st["services"]
    assert st["spawn_order"] == ["a", "b", "c"]
    # Each dependent was spawned only after its dependency's first heartbeat arrived, so its
    # own first heartbeat (and its start() call) came later too.
    assert svc["a"]["started_t_ns"] <= svc["b"]["spawned_t_ns"] < svc["b"]["started_t_ns"]
    assert svc["b"]["started_t_ns"] <= svc["c"]["spawned_t_ns"] < svc["c"]["started_t_ns"]
    starts = [n for what, n, _ in events(ev) if what == "start"]
    assert starts == ["a", "b", "c"]

    s.proc.send_signal(signal.SIGINT)
    assert s.wait_exit() == 0, s.stderr()
    closes = [n for what, n, _ in events(ev) if what == "close"]
    assert closes == ["c", "b", "a"]  # reverse start order
    final = s.status()
    assert final is not None and final["state"] == "stopped" and final["exit_code"] == 0
    assert {v["state"] for v in final["services"].values()} == {"stopped"}
    s.assert_all_gone(timeout=1.0)


def test_sigkilled_child_restarts_within_one_second(base: Path, stacks: list[Stack]) -> None:
    # Cold: a new interpreter and its imports (the warm standby is tested on its own below).
    s = Stack(
        base,
        "crash",
        COLD + GOOD_SERVICE,
    )
    stacks.append(s)
    old = s.wait_state("tick", "running")["pid"]
    t0 = time.monotonic()
    os.kill(old, signal.SIGKILL)
    new = wait_for(
        lambda: (v := s.svc("tick")) and v["pid"] not in (0, old) and v,
        2.0,
        "a new tick process",
        interval=0.002,
    )
    spawned_after = time.monotonic() - t0
    wait_for(
        lambda: (v := s.svc("tick")) and v["pid"] == new["pid"] and v["state"] == "running",
        2.0,
        "the new tick process's first heartbeat",
        interval=0.002,
    )
    running_after = time.monotonic() - t0
    assert spawned_after < 1.0, f"new process only after {spawned_after:.3f} s"
    assert running_after < 1.0, f"first heartbeat of the new process after {running_after:.3f} s"
    assert s.svc("tick")["restarts"] == 1
    assert not pid_alive(old)
    s.proc.send_signal(signal.SIGTERM)
    assert s.wait_exit() == 0, s.stderr()
    s.assert_all_gone(timeout=1.0)


def test_a_restart_adopts_the_warm_standby_and_a_new_one_follows(base: Path, stacks: list[Stack]) -> None:
    s = Stack(
        base,
        "standby",
        FAST + GOOD_SERVICE,
    )
    stacks.append(s)
    old = s.wait_state("tick", "running")["pid"]
    standby = s.wait_standby()
    assert standby != old and pid_alive(standby)
    os.kill(old, signal.SIGKILL)
    # The restarted service *is* the standby process: its imports were done before the kill.
    wait_for(
        lambda: (v := s.svc("tick")) and v["pid"] == standby and v["state"] == "running",
        5.0,
        f"tick running as the standby {standby} (last: {s.svc('tick')})",
    )
    assert f"spawned pid {standby} (warm standby)" in s.stderr()
    # Once everything runs again, the next restart has its own standby.
    nxt = wait_for(
        lambda: (st := s.status()) and st["standby_pid"] not in (0, standby) and st["standby_pid"],
        10.0,
        "a second warm standby",
    )
    assert pid_alive(nxt)
    s.proc.send_signal(signal.SIGTERM)
    assert s.wait_exit() == 0, s.stderr()
    s.assert_all_gone(timeout=3.0)  # services and the unused standby


def test_standby_run_service_writes_to_its_log_file(base: Path, stacks: list[Stack]) -> None:
    # Every process of a crashing service leaves its traceback in <log_dir>/tick.log, the ones
    # run by a standby too (its stdout and stderr are moved onto the file when it is assigned).
    logs = base / "logs"
    s = Stack(
        base,
        "standbylog",
        FAST
        + """
        [services.tick]
        type = "test.ticker"
        max_restarts = 50
        backoff_initial_s = 0.3
        backoff_max_s = 0.3
        [services.tick.config]
        crash_after = 20
        """,
        cli=[sys.executable, "-m", "services.supervisor", str(base / "standbylog.toml"), "--no-table", "--log-dir", str(logs)],
    )
    stacks.append(s)
    wait_for(lambda: s.stderr().count("(warm standby)") >= 2, 30.0, "two restarts by a standby")
    s.proc.send_signal(signal.SIGTERM)
    assert s.wait_exit() in (0, 1), s.stderr()
    text = (logs / "tick.log").read_text()
    spawns = text.count("starting tick")
    crashes = text.count("RuntimeError: test crash after 20 frames")
    assert spawns >= 3 and crashes >= spawns - 1, (spawns, crashes, text[-2000:])


def test_warm_standby_can_be_switched_off(base: Path, stacks: list[Stack]) -> None:
    s = Stack(
        base,
        "nostandby",
        COLD + GOOD_SERVICE,
    )
    stacks.append(s)
    seen: set[int] = set()

    def standby_pids() -> dict[str, Any] | None:
        st = s.status()
        if st:
            seen.add(st["standby_pid"])
        return st

    old = wait_for(lambda: (st := standby_pids()) and st["services"]["tick"]["state"] == "running" and st, 10.0, "tick")
    os.kill(old["services"]["tick"]["pid"], signal.SIGKILL)
    wait_for(
        lambda: (st := standby_pids()) and st["services"]["tick"]["restarts"] == 1
        and st["services"]["tick"]["state"] == "running",
        5.0,
        "tick restarted",
    )
    assert seen == {0}
    assert "warm standby" not in s.stderr()
    s.proc.send_signal(signal.SIGTERM)
    assert s.wait_exit() == 0, s.stderr()


@pytest.mark.parametrize("how", ["hang", "sigstop"])
def test_silent_child_is_killed_and_restarted(base: Path, stacks: list[Stack], how: str) -> None:
    hang = 10 if how == "hang" else -1  # 10 ticks at 20 Hz: hangs after about 0.5 s
    s = Stack(
        base,
        how,
        FAST
        + f"""
        [services.tick]
        type = "test.ticker"
        config = {{ rate_hz = 20, hang_after_ticks = {hang} }}
        """,
    )
    stacks.append(s)
    first = s.wait_state("tick", "running")["pid"]
    t0 = time.monotonic()
    if how == "sigstop":
        os.kill(first, signal.SIGSTOP)
    wait_for(
        lambda: (v := s.svc("tick")) and v["pid"] != first and v["state"] == "running",
        5.0,
        "tick restarted after missing heartbeats",
    )
    elapsed = time.monotonic() - t0
    v = s.svc("tick")
    assert v["restarts"] >= 1
    assert "no heartbeat" in v["reason"]
    # Killed only after heartbeat_timeout_s (1 s) of silence, not before.
    assert elapsed > 0.9, elapsed
    wait_for(lambda: not pid_alive(first), 2.0, "the silent process to be dead")
    s.proc.send_signal(signal.SIGINT)
    # A hanging ticker ignores SIGINT: the stop escalates to SIGKILL after stop_timeout_s.
    assert s.wait_exit() == 0, s.stderr()
    s.assert_all_gone(timeout=1.0)


def _watched_relay(name: str, config: str, restart: str = "on-failure") -> str:
    """A ``test.relay`` service of the launch file, ``stalled`` after 1 s without output while
    its inputs flow; ``config`` is its inline config table's content."""
    return (
        f'[services.{name}]\ntype = "test.relay"\nrestart = "{restart}"\n'
        f"stall_timeout_s = 1.0\nconfig = {{ {config} }}\n"
    )


def test_stalled_service_is_shown_and_restarted_by_its_policy(base: Path, stacks: list[Stack]) -> None:
    """Issue 17 item 1: alive and heartbeating, inputs flowing, no output: *stalled*. Shown as
    such; restarted under ``on-failure``, only shown under ``never``."""
    s = Stack(
        base,
        "stall",
        COLD
        + GOOD_SERVICE
        + "config = { rate_hz = 50 }\n"
        + _watched_relay("keep", 'out = "k/capture.skeleton", stall_after = 10', restart="never")
        + _watched_relay("fix", 'out = "f/capture.skeleton", stall_after = 10')
        + _watched_relay("fine", 'out = "g/capture.skeleton"')
        # reads the stalled keep's output and the ticker's: one input still flows
        + _watched_relay(
            "half", 'topic = "k/capture.skeleton", also = "capture.skeleton", out = "h/capture.skeleton"'
        ),
    )
    stacks.append(s)
    keep = s.wait_state("keep", "stalled", timeout=15.0)
    assert "stalled: no output for" in keep["reason"], keep
    first_fix = s.wait_state("fix", "running")["pid"]
    v = wait_for(lambda: (v := s.svc("fix")) and v["restarts"] >= 1 and v, 15.0, "fix restarted for its stall")
    assert "stalled" in v["reason"], v
    wait_for(lambda: not pid_alive(first_fix), 5.0, "the stalled process to be dead")
    assert s.svc("keep")["pid"] == keep["pid"] and s.svc("keep")["state"] == "stalled"  # never: left alone
    assert s.svc("fine")["state"] == "running" and s.svc("fine")["restarts"] == 0  # a working relay is not stalled
    # one input flowing (tick), the other's producer stalled (keep): waiting, not stalled
    assert s.svc("half")["state"] == "running" and s.svc("half")["restarts"] == 0, s.svc("half")
    s.proc.send_signal(signal.SIGINT)
    assert s.wait_exit() == 0, s.stderr()


def test_max_restarts_then_failed_and_critical_stops_stack(base: Path, stacks: list[Stack]) -> None:
    ev = base / "events.txt"
    s = Stack(
        base,
        "critical",
        FAST
        + f"""
        [services.bystander]
        type = "test.ticker"
        config = {{ rate_hz = 20, events = "{ev}" }}
        [services.servo]
        type = "test.ticker"
        after = ["bystander"]
        critical = true
        max_restarts = 2
        restart_window_s = 30.0
        backoff_initial_s = 0.05
        config = {{ rate_hz = 100, crash_after = 5 }}
        """,
    )
    stacks.append(s)
    code = s.wait_exit(20.0)
    assert code == 1, s.stderr()
    st = s.status()
    assert st is not None
    servo = st["services"]["servo"]
    assert servo["state"] == "failed"
    assert servo["restarts"] == 2 and servo["spawns"] == 3
    assert "gave up after 2 restarts" in servo["reason"]
    assert "critical service servo failed" in st["stop_reason"]
    assert st["services"]["bystander"]["state"] == "stopped"
    assert [w for w, n, _ in events(ev)] == ["start", "close"]  # stopped in order, cleanly
    s.assert_all_gone(timeout=1.0)


def test_non_critical_failure_keeps_stack_running(base: Path, stacks: list[Stack]) -> None:
    s = Stack(
        base,
        "noncrit",
        FAST
        + """
        [services.ok]
        type = "test.ticker"
        config = { rate_hz = 20 }
        [services.flaky]
        type = "test.ticker"
        restart = "never"
        config = { rate_hz = 100, crash_after = 3 }
        """,
    )
    stacks.append(s)
    s.wait_state("flaky", "failed")
    ok = s.wait_state("ok", "running")
    assert s.proc.poll() is None  # the stack keeps going
    assert pid_alive(ok["pid"])
    s.proc.send_signal(signal.SIGTERM)
    assert s.wait_exit() == 1  # but the exit code reports the failure
    s.assert_all_gone(timeout=1.0)


def test_on_exit_shutdown_stops_stack_when_service_finishes(
    base: Path, stacks: list[Stack]
) -> None:
    s = Stack(
        base,
        "finish",
        FAST
        + """
        [services.idle]
        type = "test.ticker"
        config = { rate_hz = 20 }
        [services.job]
        type = "test.ticker"
        on_exit = "shutdown"
        config = { rate_hz = 100, count = 20, finish = true }
        """,
    )
    stacks.append(s)
    assert s.wait_exit() == 0, s.stderr()
    st = s.status()
    assert st is not None
    assert st["services"]["job"]["state"] == "finished"
    assert st["services"]["idle"]["state"] == "stopped"
    assert "job finished" in st["stop_reason"]
    s.assert_all_gone(timeout=1.0)


def test_supervisor_sigkill_leaves_no_orphans(base: Path, stacks: list[Stack]) -> None:
    s = Stack(
        base,
        "orphans",
        FAST
        + """
        [services.sink]
        type = "test.sink"
        [services.t1]
        type = "test.ticker"
        after = ["sink"]
        [services.t2]
        type = "test.ticker"
        after = ["sink"]
        """,
    )
    stacks.append(s)
    for name in ("sink", "t1", "t2"):
        s.wait_state(name, "running")
    # The warm standby, waiting on its stdin, must die with the supervisor too.
    standby = s.wait_standby()
    pids = [s.svc(n)["pid"] for n in ("sink", "t1", "t2")] + [standby]
    assert all(pid_alive(p) for p in pids)
    s.proc.send_signal(signal.SIGKILL)
    s.proc.wait(5)
    wait_for(
        lambda: not any(pid_alive(p) for p in pids),
        5.0,
        f"services {pids} to die with their supervisor",
        interval=0.02,
    )
    s.assert_all_gone(timeout=1.0)


def test_no_frames_lost_from_first_frame(base: Path, stacks: list[Stack]) -> None:
    seqs = base / "seqs.txt"
    n = 300
    s = Stack(
        base,
        "noloss",
        FAST
        + f"""
        [services.sink]
        type = "test.sink"
        on_exit = "shutdown"
        config = {{ file = "{seqs}", count = {n} }}
        [services.ticker]
        type = "test.ticker"
        after = ["sink"]
        config = {{ rate_hz = 500, count = {n} }}
        """,
    )
    stacks.append(s)
    assert s.wait_exit(20.0) == 0, s.stderr()
    got = [int(x) for x in seqs.read_text().split()]
    assert got == list(range(n)), f"received {len(got)} frames, first {got[:5]}"
    s.assert_all_gone(timeout=1.0)


def test_cli_runs_launch_file_to_completion(base: Path, stacks: list[Stack]) -> None:
    # Through the real ``puppet`` entry point, with launch_cmd registered as main.py will.
    code = (
        "import sys, services.cli.main as m; "
        "m.COMMAND_MODULES = ('services.cli.launch_cmd',); sys.exit(m.main(sys.argv[1:]))"
    )
    toml = (
        FAST
        + """
        [services.alpha]
        type = "test.ticker"
        config = { rate_hz = 20 }
        [services.beta]
        type = "test.ticker"
        after = ["alpha"]
        on_exit = "shutdown"
        config = { rate_hz = 50, count = 10, finish = true }
        """
    )
    path = base / "cli.toml"
    s = Stack(
        base,
        "cli",
        toml,
        cli=[sys.executable, "-c", code, "launch", str(path), "--no-table"],
    )
    stacks.append(s)
    assert s.wait_exit() == 0, s.stderr()
    out = s.stdout()
    assert "alpha: stopped" in out and "beta: finished" in out, out
    s.assert_all_gone(timeout=1.0)


def test_cli_reports_launch_errors(base: Path) -> None:
    path = base / "bad.toml"
    path.write_text(GOOD_SERVICE + "[services.tick.config]\nrat_hz = 5\n")
    proc = subprocess.run(
        [sys.executable, "-m", "services.supervisor", str(path), "--no-table"],
        cwd=REPO,
        check=False,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert proc.returncode == 2
    assert proc.stderr.startswith("puppet launch: error:") and "rat_hz" in proc.stderr
    assert not (base / "run" / "bad").exists()  # nothing started


def test_second_signal_skips_the_stop_grace_period(base: Path, stacks: list[Stack]) -> None:
    s = Stack(
        base,
        "hurry",
        """
        [launch]
        heartbeat_s = 0.2
        heartbeat_timeout_s = 30.0
        start_timeout_s = 5.0
        stop_timeout_s = 20.0
        wait_subscribers_s = 2.0
        [services.tick]
        type = "test.ticker"
        config = { rate_hz = 20 }
        """,
    )
    stacks.append(s)
    pid = s.wait_state("tick", "running")["pid"]
    os.kill(pid, signal.SIGSTOP)  # a stopped process cannot act on SIGINT: the stop must wait
    t0 = time.monotonic()
    s.proc.send_signal(signal.SIGINT)
    s.wait_state("tick", "stopping", timeout=5.0)
    s.proc.send_signal(signal.SIGINT)
    assert s.wait_exit(10.0) == 0, s.stderr()
    assert time.monotonic() - t0 < 5.0  # far below stop_timeout_s
    s.assert_all_gone(timeout=1.0)


def test_device_unavailable_exit_is_not_restarted(base: Path, stacks: list[Stack]) -> None:
    s = Stack(
        base,
        "nodevice",
        FAST
        + """
        [services.sensor]
        type = "test.ticker"
        on_exit = "shutdown"
        backoff_initial_s = 0.05
        config = { rate_hz = 100, crash_after = 2, exit_with = 4 }
        """,
    )
    stacks.append(s)
    assert s.wait_exit(20.0) == 1
    st = s.status()
    assert st is not None
    sensor = st["services"]["sensor"]
    assert sensor["state"] == "failed" and sensor["spawns"] == 1
    assert "device or library unavailable" in sensor["reason"]
    s.assert_all_gone(timeout=2.0)


def test_a_service_runs_as_nice_as_its_launch_file_says_after_restarts_too(base: Path, stacks: list[Stack]) -> None:
    """``nice = 7`` makes that service's process 7 nicer than the supervisor (cold start and a
    restart that adopts the warm standby alike); the others keep the supervisor's niceness."""
    mine = os.getpriority(os.PRIO_PROCESS, 0)  # the supervisor inherits it
    s = Stack(base, "nice", GOOD_SERVICE + "nice = 7\n[services.other]\ntype = \"test.ticker\"\n")
    stacks.append(s)
    tick = s.wait_state("tick", "running")
    other = s.wait_state("other", "running")
    assert os.getpriority(os.PRIO_PROCESS, tick["pid"]) == min(19, mine + 7)
    assert os.getpriority(os.PRIO_PROCESS, other["pid"]) == mine
    s.wait_standby()
    os.kill(tick["pid"], signal.SIGKILL)
    again = wait_for(lambda: (t := s.svc("tick")) and t["restarts"] == 1 and t["state"] == "running" and t,
                     10.0, "tick restarted")
    assert again["pid"] != tick["pid"]
    assert os.getpriority(os.PRIO_PROCESS, again["pid"]) == min(19, mine + 7)


def test_nice_out_of_range_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="nice"):
        _parse(GOOD_SERVICE + "nice = 25\n")


def _environ(pid: int) -> dict[str, str]:
    raw = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
    return dict(kv.decode().split("=", 1) for kv in raw if b"=" in kv)


def test_services_get_one_blas_thread_unless_the_environment_says_otherwise(
    base: Path, stacks: list[Stack], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A BLAS pool per service oversubscribes the machine (it starved the demo's start); the
    user's own setting wins. Cold start and a restart from the warm standby alike."""
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    monkeypatch.delenv("MKL_NUM_THREADS", raising=False)
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    s = Stack(base, "blas", GOOD_SERVICE)
    stacks.append(s)
    tick = s.wait_state("tick", "running")
    env = _environ(tick["pid"])
    assert (env["OPENBLAS_NUM_THREADS"], env["MKL_NUM_THREADS"], env["OMP_NUM_THREADS"]) == ("1", "1", "2")
    s.wait_standby()
    os.kill(tick["pid"], signal.SIGKILL)
    again = wait_for(lambda: (t := s.svc("tick")) and t["restarts"] == 1 and t["state"] == "running" and t,
                     10.0, "tick restarted")
    env = _environ(again["pid"])
    assert (env["OPENBLAS_NUM_THREADS"], env["MKL_NUM_THREADS"], env["OMP_NUM_THREADS"]) == ("1", "1", "2")
