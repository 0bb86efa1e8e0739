"""``puppet launch FILE --graph`` (issue 15 item 6): the dataflow from the code that runs it."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from services.supervisor.graph import dataflow, render
from services.supervisor.launch import load_launch, parse_launch
from services.supervisor.overrides import parse_set
from services.supervisor.supervisor import expected_subscribers

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "launch" / "demo.toml"
TAKE = f"services.capture.config.replay.path={REPO / 'launch/data/cmu131-walk.mcap'}"


@pytest.fixture(scope="module")
def demo():  # type: ignore[no-untyped-def]
    return load_launch(DEMO, [parse_set(TAKE)])


def test_text_graph_of_the_demo(demo) -> None:  # type: ignore[no-untyped-def]
    text = render(demo)
    lines = [" ".join(line.split()) for line in text.splitlines()]
    assert lines[0].startswith(f"demo ({DEMO}): 7 services, started in this order: recorder, mapping,")
    topics = lines[lines.index("topics (publisher topic -> subscribers):") + 1:]
    # Dataflow order: the capture first, the servo's telemetry last.
    assert topics[:7] == [
        "capture capture.skeleton -> recorder, mapping, classify, stage",
        "mapping mapping.direct -> recorder, blend",
        "classify classify.coupled -> recorder, blend",
        "classify classify.state -> recorder, stage",
        "blend creature.pose -> recorder, servo, stage",
        "servo servo.command -> recorder",
        "servo servo.state -> recorder",
    ]
    assert "every service sys.heartbeat -> supervisor, recorder" in lines
    assert "(outside) sys.estop -> recorder, servo" in lines
    assert "capture capture publishes on ipc://<run dir>/capture.sock" in lines
    assert "no other machine (no static_peers or connect endpoints)" in lines


def test_the_graph_is_what_the_supervisor_waits_for(demo) -> None:  # type: ignore[no-untyped-def]
    df = dataflow(demo)
    for name, _ in df.services:
        want = expected_subscribers(demo, name)
        got = {t: len(subs) for pub, t, subs in df.topics if pub == name and subs}
        got["sys.heartbeat"] = len(df.runner["sys.heartbeat"]) - (name in df.runner["sys.heartbeat"])
        assert got == want, name


def test_mermaid_graph_of_the_demo(demo) -> None:  # type: ignore[no-untyped-def]
    text = render(demo, "mermaid")
    lines = text.splitlines()
    assert lines[0] == "flowchart LR"
    ids = {line.split("[", 1)[1].split("<br>")[0].strip('"'): line.split("[")[0].strip()
           for line in lines if "<br>(" in line}
    assert set(ids) == {"recorder", "mapping", "classify", "blend", "servo", "stage", "capture"}
    edges = {(a, t, b) for line in lines if " --> " in line
             for a, t, b in [(line.split(" -- ")[0].strip(), line.split('"')[1], line.split(" --> ")[1].strip())]}
    inv = {v: k for k, v in ids.items()}
    named = {(inv[a], t, inv[b]) for a, t, b in edges}
    assert ("capture", "capture.skeleton", "mapping") in named
    assert ("blend", "creature.pose", "servo") in named
    assert len(named) == 15
    assert any('outside: sys.estop' in line for line in lines)


def test_dot_graph_and_another_machine(tmp_path: Path) -> None:
    text = textwrap.dedent("""
        [launch]
        name = "two"
        [bus]
        static_peers = ["tcp://127.0.0.1:5999"]
        [services.blend]
        type = "blend"
        port = 5601
        [services.blend.config]
        profile = "p.puppet"
        [services.rec]
        type = "recorder"
        [services.rec.config]
        output = "x.mcap"
    """)
    launch = parse_launch(text, tmp_path / "two.toml")
    out = render(launch)
    assert "blend blend publishes on tcp://127.0.0.1:5601" in " ".join(out.split())
    assert "another machine's publisher tcp://127.0.0.1:5999 -> blend, rec" in " ".join(out.split())
    # blend's inputs come from nowhere in this file: from the other machine, say.
    assert "(outside) mapping.direct -> blend" in " ".join(out.split())
    dot = render(launch, "dot")
    assert dot.startswith('digraph "two" {') and dot.rstrip().endswith("}")
    assert '"blend" -> "rec" [label="creature.pose"];' in dot
    assert 'remote_0 [label="another machine: tcp://127.0.0.1:5999", shape=box3d];' in dot
    with pytest.raises(ValueError):
        render(launch, "svg")


def test_cli_prints_the_graph_and_starts_nothing() -> None:
    res = subprocess.run([sys.executable, "-m", "services.cli.main", "launch", str(DEMO), "--set", TAKE,
                          "--graph", "mermaid"], cwd=REPO, capture_output=True, text=True, timeout=60, check=False)
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith("flowchart LR\n") and "stopped" not in res.stdout
    res = subprocess.run([sys.executable, "-m", "services.cli.main", "launch", str(DEMO), "--set", TAKE, "--graph"],
                         cwd=REPO, capture_output=True, text=True, timeout=60, check=False)
    assert res.returncode == 0 and "topics (publisher  topic  -> subscribers):" in res.stdout, res.stderr


def test_graph_needs_no_take_but_launching_without_one_is_a_one_line_error(tmp_path: Path) -> None:
    """A fresh clone has no demo take yet (``make demo`` builds it): the graph still draws, and
    launching says which take is missing, in one line, before anything starts."""
    missing = f"services.capture.config.replay.path={tmp_path / 'no-such-take.mcap'}"
    res = subprocess.run([sys.executable, "-m", "services.cli.main", "launch", str(DEMO), "--set", missing,
                          "--graph"], cwd=REPO, capture_output=True, text=True, timeout=60, check=False)
    assert res.returncode == 0, res.stderr
    assert "capture        capture.skeleton  -> recorder, mapping, classify, stage" in res.stdout
    res = subprocess.run([sys.executable, "-m", "services.cli.main", "launch", str(DEMO), "--set", missing],
                         cwd=REPO, capture_output=True, text=True, timeout=60, check=False)
    assert res.returncode == 2, res.stdout + res.stderr
    err = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert any("no-such-take.mcap" in ln for ln in err) and "Traceback" not in res.stderr, res.stderr
