"""A second Ctrl-C (issue 16 item 3): the stop is hurried, not a SIGKILL of everything.

A real ``puppet launch`` stack (recorder + servo service) on the fake bus, whose servos start
away from rest and ease back very slowly, so the first SIGINT leaves the servo easing; the second
SIGINT cuts that short. Torque must still reach the puppet file's safe state (read back from the
fake bus's torque-enable registers after the stack is gone), the recording must be complete
(``puppet info``), and the log must say what happened.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from hw.dynamixel.bus import ADDR_TORQUE_ENABLE
from hw.dynamixel.fake import fakebus_toml
from hw.dynamixel.puppet_file import load_puppet
from hw.dynamixel.sdk_bus import DynamixelBus
from hw.fakebus.launcher import running_fakebus
from tests.helpers import short_run_dir, wait_for

REPO = Path(__file__).resolve().parents[1]
MAMMOTH = REPO / "hw" / "dynamixel" / "puppets" / "mammoth.toml"
START = 2200  # every servo starts here; rest is 2048


def _puppet(d: Path, estop: str) -> Path:
    text = MAMMOTH.read_text()
    for key, value in (("rest_after_s", "600"), ("rest_speed_tps", "15"), ("close_timeout_s", "30"),
                       ("estop", f'"{estop}"')):
        text, n = re.subn(rf"(?m)^{key} = [^#\n]*", f"{key} = {value}", text)
        assert n == 1, key
    p = d / "puppet.toml"
    p.write_text(text)
    return p


def _launch(d: Path, puppet: Path, port: str) -> Path:
    p = d / "ctrlc.toml"
    p.write_text(f"""
[launch]
name = "ctrlc"
heartbeat_timeout_s = 20.0
stop_timeout_s = 30.0
warm_standby = false
[services.recorder]
type = "recorder"
[services.recorder.config]
output = "{d / 'take.mcap'}"
[services.servo]
type = "servo"
after = ["recorder"]
[services.servo.config]
puppet = "{puppet}"
port = "{port}"
latency_timer_ms = 50
""")
    return p


def _env(d: Path) -> dict[str, str]:
    return dict(os.environ, PUPPET_RUN_BASE=str(d / "run"), PYTHONPATH=str(REPO))


@contextmanager
def _supervisor(d: Path, module_argv: list[str]) -> Iterator[subprocess.Popen[bytes]]:
    """``python -m MODULE_ARGV`` (a stack's supervisor) with its run base under ``d`` and its
    output in ``d/launch.log``; killed on leaving the block if it is still running."""
    with (d / "launch.log").open("wb") as out:
        proc = subprocess.Popen([sys.executable, "-m", *module_argv], cwd=REPO, env=_env(d),
                                stdout=out, stderr=subprocess.STDOUT)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


def _status(run: Path) -> dict:  # type: ignore[type-arg]
    try:
        return json.loads((run / "ctrlc" / "supervisor.json").read_text())  # type: ignore[no-any-return]
    except (OSError, ValueError):
        return {}


def _state(run: Path, name: str) -> str:
    return str(_status(run).get("services", {}).get(name, {}).get("state", ""))


@pytest.mark.parametrize("estop", ["torque_off", "hold"])
def test_second_sigint_cuts_the_ease_short_but_torque_reaches_its_safe_state(estop: str) -> None:
    with short_run_dir() as d:
        puppet = _puppet(d, estop)
        ids = load_puppet(puppet).ids
        cfg = d / "fb.toml"
        cfg.write_text(fakebus_toml(load_puppet(puppet)).replace("start_position = 2048", f"start_position = {START}"))
        with running_fakebus(servos=len(ids), config=str(cfg)) as fb:
            launch = _launch(d, puppet, fb.port)
            with _supervisor(d, ["services.cli.main", "launch", str(launch), "--no-table"]) as proc:
                wait_for(lambda: _state(d / "run", "servo") == "running", 30.0, "the servo running")
                time.sleep(1.5)  # a few chunks of servo.state in the recording
                proc.send_signal(signal.SIGINT)
                # the recorder is stopped last: the servo is easing to rest (at 15 ticks/s)
                wait_for(lambda: _state(d / "run", "servo") == "stopping", 10.0, "the servo stopping")
                time.sleep(0.5)
                t0 = time.monotonic()
                proc.send_signal(signal.SIGINT)
                code = proc.wait(15)
                took = time.monotonic() - t0
            text = (d / "launch.log").read_text()
            assert code == 0, text
            assert took < 5.0, (took, text)  # far below stop_timeout_s (30 s) and close_timeout_s
            with DynamixelBus(fb.port, latency_timer_ms=50) as bus:
                torque = [bus.read(i, ADDR_TORQUE_ENABLE) for i in ids]
                pos = bus.read_positions(ids)
        assert len(pos) == len(ids)
        assert all(p > 2048 + 50 for p in pos.values()), pos  # the ease was cut short, far from rest
        if estop == "torque_off":
            assert torque == [0] * len(ids), (torque, text)
            assert f"torque off on {len(ids)} servos" in text, text
        else:
            assert torque == [1] * len(ids), (torque, text)
            assert f"holding {len(ids)} servos where they are" in text, text
        assert "second SIGINT: hurried stop: skipping the ease to rest" in text, text
        assert "ease to rest cut short" in text, text
        assert "still running" not in text and "SIGKILL" not in text.replace("one more kills", ""), text
        status = _status(d / "run")
        assert all(s["state"] == "stopped" and "hurried stop" in s["reason"]
                   for s in status["services"].values()), status
        info = subprocess.run([sys.executable, "-m", "services.cli.main", "info", str(d / "take.mcap")],
                              cwd=REPO, env=_env(d), capture_output=True, text=True, timeout=60, check=False)
        assert info.returncode == 0, info.stderr
        assert re.search(r"(?m)^State:?\s+complete", info.stdout), info.stdout
        assert "servo.state" in info.stdout, info.stdout


def test_third_sigint_kills_at_once() -> None:
    """A service that cannot act on signals (SIGSTOPped): the second SIGINT waits its short grace,
    a third one SIGKILLs at once, and the log says so (not "still running N s after SIGINT")."""
    with short_run_dir() as d:
        launch = d / "ctrlc.toml"
        launch.write_text('[launch]\nname = "ctrlc"\nstop_timeout_s = 30.0\nheartbeat_timeout_s = 30.0\n'
                          'warm_standby = false\n[services.tick]\ntype = "test.ticker"\n'
                          "config = { rate_hz = 20 }\n")
        log = d / "launch.log"
        with _supervisor(d, ["services.supervisor", str(launch), "--no-table"]) as proc:
            wait_for(lambda: _state(d / "run", "tick") == "running", 30.0, "the ticker running")
            pid = _status(d / "run")["services"]["tick"]["pid"]
            os.kill(pid, signal.SIGSTOP)
            proc.send_signal(signal.SIGINT)
            wait_for(lambda: _state(d / "run", "tick") == "stopping", 10.0, "the ticker stopping")
            proc.send_signal(signal.SIGINT)
            wait_for(lambda: "hurried stop" in log.read_text(), 5.0, "the hurried stop logged")
            t0 = time.monotonic()
            proc.send_signal(signal.SIGINT)
            assert proc.wait(10) == 0
            took = time.monotonic() - t0
        text = log.read_text()
        assert took < 1.0, (took, text)  # not the hurried stop's 2 s grace
        assert "third SIGINT: killing every service left (SIGKILL)" in text, text
        assert "tick: killed (third SIGINT)" in text, text
        assert "still running" not in text, text
        assert _status(d / "run")["services"]["tick"]["reason"] == "killed (third SIGINT)"
