"""``puppet servo scan | ping | jog | calibrate`` through the CLI (a subprocess, as a user runs it)
against the fake bus on a pty (``puppet fakebus --servos 5``). ``estop`` needs a running stack and
is tested in test_security.py."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from hw.dynamixel.bus import ADDR_BUS_WATCHDOG, ADDR_PRESENT_POSITION, ADDR_TORQUE_ENABLE
from hw.dynamixel.puppet_file import load_puppet
from hw.dynamixel.sdk_bus import DynamixelBus
from hw.fakebus.launcher import FakeBusProcess, running_fakebus

REPO = Path(__file__).resolve().parents[1]
MAMMOTH = REPO / "hw" / "dynamixel" / "puppets" / "mammoth.toml"
N = 5


def puppet_cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, "-m", "services.cli.main", "servo", *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=timeout, check=False)


@pytest.fixture
def fb(tmp_path: Path) -> Iterator[FakeBusProcess]:
    # servo 3 is moved by hand between 1900 and 2200 ticks while its torque is off (calibrate)
    with running_fakebus(servos=N, hand=["3=1900:2200:0.6"]) as bus:
        yield bus


@pytest.fixture
def puppet_file(tmp_path: Path, fb: FakeBusProcess) -> Path:
    """The mammoth puppet file on the fake bus's port, with a latency term a loaded machine meets."""
    text = MAMMOTH.read_text().replace('port = "/dev/ttyUSB0"', f'port = "{fb.port}"')
    text = re.sub(r"(?m)^latency_timer_ms = \d+", "latency_timer_ms = 100", text)
    p = tmp_path / "mammoth.toml"
    p.write_text(text)
    return p


def _ok(res: subprocess.CompletedProcess[str]) -> str:
    assert res.returncode == 0, (res.returncode, res.stdout, res.stderr)
    assert "in use" not in res.stderr
    return res.stdout


def test_scan_lists_every_servo_by_port_and_by_puppet_file(fb: FakeBusProcess, puppet_file: Path) -> None:
    for args in (["--port", fb.port], ["--puppet", str(puppet_file)]):
        out = _ok(puppet_cli("scan", *args))
        ids = [int(m) for m in re.findall(r"(?m)^id\s+(\d+)\s+model", out)]
        assert ids == list(range(1, N + 1)), out
        assert "XL430-W250" in out


def test_ping_reports_model_position_and_state(fb: FakeBusProcess, puppet_file: Path) -> None:
    out = _ok(puppet_cli("ping", "2", "--puppet", str(puppet_file)))
    assert re.search(r"id 2: XL430-W250 \(\d+\), position -?\d+, \d+ C, [\d.]+ V, hardware error 0x00", out), out
    res = puppet_cli("ping", "9", "--puppet", str(puppet_file))
    assert res.returncode == 1 and "servo 9 does not answer" in res.stdout, (res.stdout, res.stderr)


def test_jog_moves_within_the_puppet_limits_and_releases(fb: FakeBusProcess, puppet_file: Path) -> None:
    spec = load_puppet(puppet_file).servo(1)
    # --to beyond the limit: clamped, moved there, torque stays on (a jog holds where it went)
    out = _ok(puppet_cli("jog", "1", "--to", str(spec.max_ticks + 500), "--speed", "2000",
                         "--puppet", str(puppet_file)))
    assert f"clamped to {spec.max_ticks}" in out, out
    m = re.search(r"servo 1: (-?\d+) -> (-?\d+) \(goal (\d+)\)", out)
    assert m and int(m.group(3)) == spec.max_ticks and abs(int(m.group(2)) - spec.max_ticks) <= 2, out
    with DynamixelBus(fb.port, latency_timer_ms=100) as bus:
        assert bus.read(1, ADDR_TORQUE_ENABLE) == 1
        assert bus.read(1, ADDR_BUS_WATCHDOG) == 0  # off, so the servo stays there
        here = bus.read(1, ADDR_PRESENT_POSITION)
    assert here is not None and abs(here - spec.max_ticks) <= 2
    # --by with --release: relative move, then torque off
    out = _ok(puppet_cli("jog", "1", "--by", "-100", "--speed", "2000", "--release",
                         "--puppet", str(puppet_file)))
    assert re.search(rf"goal {spec.max_ticks - 100}\)", out), out
    with DynamixelBus(fb.port, latency_timer_ms=100) as bus:
        assert bus.read(1, ADDR_TORQUE_ENABLE) == 0


def test_calibrate_records_the_hand_moved_range_into_the_puppet_file(fb: FakeBusProcess,
                                                                      puppet_file: Path) -> None:
    before = puppet_file.read_text()
    out = _ok(puppet_cli("calibrate", str(puppet_file), "--id", "3", "--seconds", "1.5"))
    assert "torque off" in out and "written to" in out, out
    spec = load_puppet(puppet_file).servo(3)
    # the hand sweeps 1900..2200 every 0.6 s; 1.5 s of 20 Hz samples come close to both ends
    assert 1900 + 10 <= spec.min_ticks <= 1900 + 10 + 40, spec
    assert 2200 - 10 - 40 <= spec.max_ticks <= 2200 - 10, spec
    after = puppet_file.read_text()
    assert after.count("#") == before.count("#")  # comments kept
    with DynamixelBus(fb.port, latency_timer_ms=100) as bus:
        assert bus.read(3, ADDR_TORQUE_ENABLE) == 0
