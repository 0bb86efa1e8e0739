"""Run directories are private to their user (issue 17, item 2).

Another local user who pre-creates the run base (a guessable name under /tmp) must not be able
to replace sockets or delete peer files: the stack refuses to run in a run base or run
directory it does not own or that others can write to, in one line with the fix, and the files
it writes there are 0600. Tests run as root, who owns everything: ownership by another user is
made with ``chown`` to uid 65534 (nobody).
"""

from __future__ import annotations

import os
import stat
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from services.cli.stack import UnsafeStack, find_stack
from services.runtime.bus import announce
from services.runtime.paths import UnsafeRunDir, prepare_run_dir, run_base, write_private
from tests.helpers import private_run_base

REPO = Path(__file__).resolve().parent.parent
NOBODY = 65534

LAUNCH = """
[launch]
name = "rd"
heartbeat_s = 0.2
heartbeat_timeout_s = 1.0
start_timeout_s = 5.0
stop_timeout_s = 2.0
wait_subscribers_s = 2.0
warm_standby = false

[services.tick]
type = "test.ticker"
"""


@pytest.fixture
def tmp(monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    monkeypatch.delenv("XDG_RUNTIME_DIR", raising=False)
    with private_run_base(monkeypatch, "pp-") as d:
        yield d


def _mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


def _launch(tmp: Path, timeout: float = 20.0) -> subprocess.CompletedProcess[str]:
    path = tmp / "rd.toml"
    path.write_text(textwrap.dedent(LAUNCH))
    env = dict(os.environ, PUPPET_RUN_BASE=str(tmp / "run"))
    return subprocess.run(
        [sys.executable, "-m", "services.supervisor", str(path), "--no-table"],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout, check=False,
    )


def test_default_run_base_prefers_xdg_runtime_dir(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.delenv("PUPPET_RUN_BASE", raising=False)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    assert run_base() == tmp_path / "creature-puppetry"
    monkeypatch.delenv("XDG_RUNTIME_DIR")
    assert run_base() == Path(f"/tmp/creature-puppetry-{os.getuid()}")
    monkeypatch.setenv("PUPPET_RUN_BASE", "/x/y")
    assert run_base() == Path("/x/y")


def test_created_with_mode_0700_and_files_0600(tmp: Path) -> None:
    d = prepare_run_dir(tmp / "run" / "s")
    assert _mode(tmp / "run") == 0o700 and _mode(d) == 0o700
    old = os.umask(0)  # even with a permissive umask
    try:
        announce(d, "svc", "ipc:///nowhere")
        write_private(d / "supervisor.json", b"{}")
    finally:
        os.umask(old)
    assert _mode(d / "peers") == 0o700
    assert _mode(d / "peers" / "svc.json") == 0o600
    assert _mode(d / "supervisor.json") == 0o600


@pytest.mark.parametrize("which", ["base", "run"])
@pytest.mark.parametrize("attack", ["mode", "owner"])
def test_run_dir_made_by_another_user_is_refused(tmp: Path, which: str, attack: str) -> None:
    base = tmp / "run"
    base.mkdir(mode=0o700)
    target = base if which == "base" else base / "s"
    target.mkdir(mode=0o700, exist_ok=True)
    if attack == "mode":
        os.chmod(target, 0o777)
    else:
        os.chown(target, NOBODY, NOBODY)
    with pytest.raises(UnsafeRunDir) as err:
        prepare_run_dir(base / "s")
    msg = str(err.value)
    assert "\n" not in msg and str(target) in msg and f"uid {os.getuid()}" in msg
    assert ("mode 0777" if attack == "mode" else f"owned by uid {NOBODY}") in msg
    assert "PUPPET_RUN_BASE" in msg
    with pytest.raises(UnsafeRunDir):  # a service process's bus refuses to announce there
        announce(base / "s", "svc", "ipc:///nowhere")
    if which == "run":
        with pytest.raises(UnsafeStack):  # tools do not trust peer files there either
            find_stack("s")


def test_launch_refuses_a_world_writable_run_base_in_one_line(tmp: Path) -> None:
    base = tmp / "run"
    base.mkdir()
    os.chmod(base, 0o777)
    res = _launch(tmp)
    assert res.returncode != 0
    lines = [ln for ln in res.stderr.splitlines() if "error" in ln]
    assert lines, res.stderr
    assert f"run base {base} is mode 0777 (must be 0700 and owned by uid {os.getuid()})" in lines[-1], res.stderr
    assert "Traceback" not in res.stderr
    assert not (base / "rd").exists()  # nothing was created in it


def test_launch_refuses_a_run_dir_owned_by_another_user(tmp: Path) -> None:
    base = tmp / "run"
    (base / "rd").mkdir(parents=True, mode=0o700)
    os.chmod(base, 0o700)
    os.chown(base / "rd", NOBODY, NOBODY)
    res = _launch(tmp)
    assert res.returncode != 0
    assert f"run dir {base / 'rd'} is owned by uid {NOBODY}" in res.stderr, res.stderr
    assert "Traceback" not in res.stderr


def test_a_running_stack_writes_its_files_0600(tmp: Path) -> None:
    path = tmp / "rd.toml"
    path.write_text(textwrap.dedent(LAUNCH))
    env = dict(os.environ, PUPPET_RUN_BASE=str(tmp / "run"))
    proc = subprocess.Popen([sys.executable, "-m", "services.supervisor", str(path), "--no-table"],
                            cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    d = tmp / "run" / "rd"
    try:
        deadline = time.monotonic() + 20
        while not ((d / "peers" / "tick.json").exists() and list((d / "specs").glob("*.json"))):
            assert time.monotonic() < deadline, "stack did not start"
            assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
            time.sleep(0.05)
        assert _mode(tmp / "run") == 0o700 and _mode(d) == 0o700 and _mode(d / "specs") == 0o700
        files = [d / "supervisor.json", d / "peers" / "tick.json", *(d / "specs").glob("*.json")]
        assert {str(p): oct(_mode(p)) for p in files} == {str(p): oct(0o600) for p in files}
    finally:
        proc.terminate()
        proc.wait(15)
