"""``puppet launch FILE --set KEY=VALUE`` (services/supervisor/overrides.py)."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from services.runtime.config import ConfigError
from services.supervisor.launch import load_launch
from services.supervisor.overrides import parse_set, parse_value

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "launch" / "demo.toml"


@pytest.mark.parametrize(
    ("text", "value"),
    [
        ("2", 2), ("1.5", 1.5), ("false", False), ("true", True), ('"quoted text"', "quoted text"),
        ("[1, 2]", [1, 2]), ("{ a = 1 }", {"a": 1}), ("build/demo/take.mcap", "build/demo/take.mcap"),
        ("/dev/ttyUSB0", "/dev/ttyUSB0"), ("", ""), ("two words", "two words"), ("1.2.3", "1.2.3"),
    ],
)
def test_values_are_toml_else_strings(text: str, value: object) -> None:
    assert parse_value(text) == value
    assert parse_set(f"services.capture.config.replay.path={text}") == ("services.capture.config.replay.path", value)


def test_set_changes_the_launch_and_is_recorded_in_its_text() -> None:
    launch = load_launch(DEMO, [
        parse_set("services.capture.config.replay.path=launch/data/cmu131-walk.mcap"),
        parse_set("services.capture.config.replay.loop=false"),
        parse_set("services.capture.config.replay.speed=2"),
        parse_set("services.servo.enabled=false"),
        parse_set("launch.stop_timeout_s=9"),
        parse_set("services.*.config.profile=build/demo/spider/profile.puppet"),
        parse_set("services.servo.config.port=/dev/ttyUSB0"),  # a key the file does not set yet
    ])
    replay = launch.services["capture"].config["replay"]
    assert replay["path"] == "launch/data/cmu131-walk.mcap" and replay["loop"] is False and replay["speed"] == 2
    assert launch.stop_timeout_s == 9
    assert "servo" not in launch.order and not launch.services["servo"].enabled
    profiles = {n: s.config.get("profile") for n, s in launch.services.items()}
    assert profiles == {"recorder": None, "mapping": "build/demo/spider/profile.puppet",
                        "classify": "build/demo/spider/profile.puppet", "blend": "build/demo/spider/profile.puppet",
                        "servo": "build/demo/spider/profile.puppet", "stage": "build/demo/spider/profile.puppet",
                        "capture": None}
    assert launch.services["servo"].config["port"] == "/dev/ttyUSB0"
    assert "# --set services.capture.config.replay.path=launch/data/cmu131-walk.mcap" in launch.text
    assert "# --set services.capture.config.replay.loop=false" in launch.text
    # the file itself is untouched
    replay_table = tomllib.loads(DEMO.read_text())["services"]["capture"]["config"]["replay"]
    assert replay_table["path"] == "build/demo/mammoth/test-user.mcap"


@pytest.mark.parametrize(
    ("arg", "message"),
    [
        ("services.capture.config.replay.path", "expected KEY=VALUE"),
        ("=3", "expected KEY=VALUE"),
        ("services..file=x", "empty part"),
        ("servics.capture.config.source=x", "unknown table 'servics' (known: launch, bus, services)"),
        ("services.replai.config.file=x", "no service 'replai' in the launch file (services: recorder,"),
        ("services.capture.config.fil=x", "a capture service has no config key 'fil' (known: source,"),
        ("services.capture.restrat=never", "[services.capture] has no key 'restrat' (known: type,"),
        ("services.capture=x", "expected services.NAME.KEY"),
        ("services.capture.config=x", "name a config key"),
        ("launch.stop_timeout=1", "[launch] has no key 'stop_timeout' (known: name,"),
        ("bus.transprt=tcp", "[bus] has no key 'transprt'"),
        ("bus.curve.secret=x", "[bus.curve] has no key 'secret'"),
        ("services.*.config.nothing=1", "no service's config has a key 'nothing'"),
        ("services.*.enabled=false", "'*' is only for config keys"),
        ("services.capture.config.source.x=1", "services.capture.config.source is a value, not a table"),
        # values are checked with the rest of the file
        ("services.capture.config.replay.loop=maybe", "loop"),
        ("launch.stop_timeout_s=-1", "stop_timeout_s"),
    ],
)
def test_bad_overrides_are_one_line_errors(arg: str, message: str) -> None:
    with pytest.raises(ConfigError) as exc:
        load_launch(DEMO, [parse_set(arg)])
    assert message in str(exc.value), str(exc.value)
    assert "\n" not in str(exc.value)


def test_cli_reports_an_unknown_path_in_one_line() -> None:
    res = subprocess.run([sys.executable, "-m", "services.cli.main", "launch", str(DEMO), "--no-table",
                          "--set", "services.replai.config.file=x.mcap"],
                         cwd=REPO, capture_output=True, text=True, timeout=60, check=False)
    assert res.returncode == 2, res
    assert res.stderr.count("\n") == 1, res.stderr
    assert res.stderr.startswith("puppet launch: error: --set services.replai.config.file: no service 'replai'"), res.stderr
