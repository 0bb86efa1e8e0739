"""Issue 16 item 9: the small things a new user trips over."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from protocol import frames as f
from puppetry.creatures import list_creatures
from services.cli.hints import puppet_command
from services.cli.topic_cmd import format_frame
from services.servo.node import _RearmLog

REPO = Path(__file__).resolve().parents[1]
README = (REPO / "README.md").read_text()


def test_topic_echo_names_the_classes_of_a_classifier_state() -> None:
    st = f.ClassifierState(classes=["walk", "trunk_swing", "ear_flap"], fill=[0.1, 0.8, 0.0],
                           decision=1, active=-1, weight=0.5, frame_index=3)
    lines = format_frame(st)
    assert "active: -1 (none)" in lines
    assert "decision: 1 (trunk_swing)" in lines
    assert "fill: walk 0.10, trunk_swing 0.80, ear_flap 0.00" in lines
    assert "weight: 0.5" in lines
    # other frames are printed as before, long lists cut
    lines = format_frame(f.ServoCommand(ids=list(range(20)), goal=list(range(20))))
    assert any(line.startswith("ids: [0, 1, 2") and "(20 values)" in line for line in lines)


def test_watchdog_rearm_warning_is_rate_limited_summarised_and_says_what_to_do() -> None:
    log = _RearmLog(period_s=30.0)
    lines = []
    # 63 re-arms in 2 minutes (what a loaded machine showed), gaps 100-170 ms
    for k in range(63):
        now = int(k * 120e9 / 63)
        line = log.note(now, 100.0 + k % 70, 100)
        if line:
            lines.append(line)
    end = log.summary(int(120e9), 100)
    if end:
        lines.append(end)
    assert 3 <= len(lines) <= 6, lines
    assert lines[0].startswith("no goal written for 100 ms (bus watchdog 100 ms): re-arming the watchdog")
    assert "bus_watchdog_ms" in lines[0] and "summarised every 30 s" in lines[0]
    assert all("re-armed" in line and "bus_watchdog_ms" in line for line in lines[1:])
    counted = sum(int(m.group(1)) for line in lines[1:] if (m := re.search(r"re-armed (\d+) more times", line)))
    assert counted == 62  # every re-arm after the first is in a summary
    assert "63 in all" in lines[-1]
    assert log.summary(int(121e9), 100) is None  # nothing new: no line


def test_hints_name_the_command_as_it_can_be_typed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    bindir = tmp_path / "venv" / "bin"
    bindir.mkdir(parents=True)
    exe = bindir / "puppet"
    exe.write_text("#!/bin/sh\n")
    exe.chmod(0o755)
    monkeypatch.setenv("PATH", "/usr/bin:/bin")
    monkeypatch.chdir(tmp_path)
    assert puppet_command(str(exe)) == "venv/bin/puppet"  # below the working directory: relative
    assert puppet_command("-m", str(bindir / "python")) == "venv/bin/puppet"  # python -m services.cli.main
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    assert puppet_command(str(exe)) == str(exe)  # not below it: absolute
    monkeypatch.chdir("/")
    assert puppet_command(str(exe)) == str(exe)
    monkeypatch.setenv("PATH", f"{bindir}:/usr/bin:/bin")  # the venv is activated
    assert puppet_command(str(exe)) == "puppet"
    assert puppet_command("/nonexistent/puppet") == "puppet"


def test_readme_examples_write_under_build_and_name_every_creature() -> None:
    outputs = re.findall(r"puppet [a-z]+(?: [a-z]+)? [^`\n]*?-o ([^\s`]+)", README)
    assert len(outputs) >= 6, outputs
    assert [o for o in outputs if not o.startswith("build/")] == []
    intro = README.split("## Quick start")[0]
    assert all(name in intro for name in list_creatures()), intro
    listed = re.search(r"Five creatures are built in \(([^)]*)\)", README).group(1)  # type: ignore[union-attr]
    assert sorted(x.strip() for x in listed.split(",")) == sorted(list_creatures())
    ignored = (REPO / ".gitignore").read_text().splitlines()
    assert "build/" in ignored


def test_export_help_has_a_description() -> None:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    res = subprocess.run([sys.executable, "-m", "services.cli.main", "export", "--help"], cwd=REPO, env=env,
                         capture_output=True, text=True, timeout=60, check=True)
    body = res.stdout.split("positional arguments")[0]
    assert "glTF" in body and "Blender" in body, res.stdout


def test_pyproject_license_is_an_spdx_string() -> None:
    doc = tomllib.loads((REPO / "pyproject.toml").read_text())
    assert doc["project"]["license"] == "MIT"
    # setuptools reads the SPDX string form (PEP 639) from 77 on
    req = [r for r in doc["build-system"]["requires"] if r.startswith("setuptools")]
    assert req and re.fullmatch(r"setuptools>=(\d+).*", req[0]) and int(req[0].split(">=")[1].split(".")[0]) >= 77
