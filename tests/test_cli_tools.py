"""``puppet topic list|echo|hz`` and ``puppet info`` against a running stack and real files."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.helpers import wait_for

REPO = Path(__file__).resolve().parent.parent
DEMO_REC = REPO / "launch" / "data" / "cmu131-walk.mcap"


def puppet(*args: str, env: dict[str, str], timeout: float = 30) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "services.cli.main", *args],
        check=False, capture_output=True, text=True, timeout=timeout, env=env, cwd=REPO,
    )


@pytest.fixture
def stack() -> Iterator[dict[str, str]]:
    """A replay stack (looping the demo recording at 30 Hz) under a private run base."""
    d = Path(tempfile.mkdtemp(prefix="pp-", dir="/tmp"))
    env = {**os.environ, "PUPPET_RUN_BASE": str(d / "run")}
    launch = d / "tools.toml"
    launch.write_text(
        f'[launch]\nname = "tools"\n[services.replay]\ntype = "replay"\n'
        f'[services.replay.config]\nfile = "{DEMO_REC}"\nloop = true\n'
    )
    sup = subprocess.Popen(
        [sys.executable, "-m", "services.supervisor", str(launch), "--no-table"],
        cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    status = d / "run" / "tools" / "supervisor.json"

    def running() -> bool:
        try:
            data = json.loads(status.read_text())
        except (OSError, ValueError):
            return False
        return any(s.get("state") == "running" for s in data.get("services", {}).values())

    try:
        wait_for(running, timeout_s=20, what="replay running")
        yield env
    finally:
        sup.send_signal(signal.SIGINT)
        sup.wait(20)
        shutil.rmtree(d, ignore_errors=True)


def test_topic_list_echo_hz(stack: dict[str, str]) -> None:
    res = puppet("topic", "list", "--seconds", "1.5", env=stack)
    assert res.returncode == 0, res.stderr
    line = next(x for x in res.stdout.splitlines() if x.startswith("capture.skeleton"))
    measured = float(line.split()[3])
    assert 20 < measured < 40  # the recording plays at 30 Hz
    assert "replay" in res.stdout.splitlines()[0]

    res = puppet("topic", "echo", "capture.skeleton", "-n", "3", "--json", env=stack)
    assert res.returncode == 0, res.stderr
    frames = [json.loads(x) for x in res.stdout.splitlines()]
    assert len(frames) == 3 and all(f["kind"] == "skeleton" and len(f["pos"]) == 45 for f in frames)
    assert frames[1]["seq"] == frames[0]["seq"] + 1

    res = puppet("topic", "hz", "capture.skeleton", "--reports", "3", env=stack)
    assert res.returncode == 0, res.stderr
    rates = [float(x.split(":")[1]) for x in res.stdout.splitlines() if x.startswith("average rate")]
    assert rates and all(25 < r < 35 for r in rates[1:] or rates)


def test_topic_errors_are_clear(stack: dict[str, str]) -> None:
    res = puppet("topic", "echo", "capture.skel", "-n", "1", env=stack)
    assert res.returncode == 2 and "unknown topic 'capture.skel'" in res.stderr
    empty = {**stack, "PUPPET_RUN_BASE": "/nonexistent/pp"}
    res = puppet("topic", "list", env=empty)
    assert res.returncode == 2 and "no running stack" in res.stderr


def test_info_summarises_a_recording(tmp_path: Path) -> None:
    env = dict(os.environ)
    res = puppet("info", str(DEMO_REC), env=env)
    assert res.returncode == 0, res.stderr
    assert "capture.skeleton" in res.stdout and "249" in res.stdout
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not a recording at all")
    res = puppet("info", str(bad), env=env)
    assert res.returncode == 2 and "error" in res.stderr
