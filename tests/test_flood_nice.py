"""A service's launch-file ``nice`` under Linux autogroup (issue 17 item 10).

With autogroup on (``/proc/sys/kernel/sched_autogroup_enabled``), the CPU is shared between
sessions first, and the supervisor starts every service in a session of its own, so a process's
niceness alone changed nothing against the other services. :func:`apply_nice` gives the session
the same niceness. Checked in a child process that leads its own session, as a service does.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from services.runtime import entry

REPO = Path(__file__).resolve().parents[1]

CHILD = """
import os, sys
from services.runtime.entry import apply_nice
def group():
    # the autogroup's niceness, or -99 where the scheduler shares by no autogroup here
    try:
        parts = open("/proc/self/autogroup").read().split()
    except OSError:
        return "-99"
    return parts[-1] if parts else "-99"
before = group()
now = apply_nice("svc", int(sys.argv[1]))
print(before, now, os.getpriority(os.PRIO_PROCESS, 0), group())
"""


def _autogroup() -> bool:
    try:
        return entry.AUTOGROUP_ENABLED.read_text().strip() == "1" and entry.AUTOGROUP_SELF.exists()
    except OSError:
        return False


def _group_nice() -> int:
    # as CHILD's group(): -99 in the default autogroup (a session init started, as under a
    # container's or a CI runner's init), which the kernel shows as an empty file
    parts = Path("/proc/self/autogroup").read_text().split()
    return int(parts[-1]) if parts else -99


def _child(increment: int, new_session: bool) -> list[int]:
    out = subprocess.run([sys.executable, "-c", CHILD, str(increment)], cwd=REPO, capture_output=True, text=True,
                         start_new_session=new_session, timeout=60, check=True,
                         env={**os.environ, "PYTHONPATH": str(REPO)})
    return [int(x) for x in out.stdout.split()]


@pytest.mark.skipif(not _autogroup(), reason="this kernel has no autogroup: a process's niceness is all there is")
def test_a_nice_service_in_its_own_session_gives_its_session_that_niceness() -> None:
    mine = os.getpriority(os.PRIO_PROCESS, 0)
    before, now, proc, group = _child(7, new_session=True)
    assert before == 0  # a new session starts at 0 whatever the process's niceness
    assert now == proc == min(19, mine + 7)
    assert group == proc


@pytest.mark.skipif(not _autogroup(), reason="this kernel has no autogroup")
def test_a_process_in_someone_elses_session_leaves_that_session_alone() -> None:
    group0 = _group_nice()
    before, now, proc, group = _child(5, new_session=False)
    assert now == proc == min(19, os.getpriority(os.PRIO_PROCESS, 0) + 5)
    assert before == group == group0  # the test run's own session: unchanged
    assert _group_nice() == group0


def test_no_increment_changes_nothing() -> None:
    mine = os.getpriority(os.PRIO_PROCESS, 0)
    before, now, proc, group = _child(0, new_session=True)
    assert now == proc == mine
    assert group == before


def test_the_default_autogroup_counts_as_none(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # the kernel shows an empty /proc/self/autogroup for a process in the default autogroup
    # (init's session, as a CI runner's tests are): no id, and nothing is written to it
    enabled, own = tmp_path / "enabled", tmp_path / "autogroup"
    enabled.write_text("1\n")
    own.write_text("")
    monkeypatch.setattr(entry, "AUTOGROUP_ENABLED", enabled)
    monkeypatch.setattr(entry, "AUTOGROUP_SELF", own)
    assert entry.autogroup_id() is None
    assert entry.set_autogroup_nice("svc", 5) is False
    assert own.read_text() == ""
    own.write_text("/autogroup-3375 nice 0\n")
    assert entry.autogroup_id() == 3375
