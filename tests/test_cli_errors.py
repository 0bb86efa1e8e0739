"""One line for an expected error, a traceback only with -v (issue 17 item 7)."""

from __future__ import annotations

import argparse
import socket
from pathlib import Path

import pytest

from protocol.recording import write_frames
from services.cli import main as cli
from tests.helpers import skeleton

REPO = Path(__file__).resolve().parents[1]
PROFILE = REPO / "tests" / "data" / "puppetry" / "mammoth.puppet"


def run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    code = cli.main(argv)
    err = capsys.readouterr().err
    return code, err


def one_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip() and " INFO " not in line]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def launch_file(tmp_path: Path, body: str) -> Path:
    p = tmp_path / "show.toml"
    p.write_text(f'[launch]\nname = "errtest"\n{body}')
    return p


def refused_at_load(tmp_path: Path, body: str, capsys: pytest.CaptureFixture[str]) -> str:
    """``puppet launch`` of a launch file with ``body`` exits 2 with one error line: that line."""
    code, err = run(["launch", str(launch_file(tmp_path, body))], capsys)
    assert code == 2
    return one_line(err)


#: A stage service's table, its config table open for more keys.
STAGE = '[services.stage]\ntype = "stage"\n[services.stage.config]\n'


def test_a_binary_launch_file_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "binary.toml"
    p.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe\x00\x00")
    code, err = run(["launch", str(p)], capsys)
    assert code == 2 and "not UTF-8" in one_line(err)


def test_stage_port_70000_is_refused_at_load(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert "port" in refused_at_load(tmp_path, STAGE + 'creature = "mammoth"\nport = 70000\n', capsys)


def test_stage_port_in_use_is_refused_at_load(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        line = refused_at_load(tmp_path, STAGE + f'creature = "mammoth"\nport = {port}\n', capsys)
    assert "in use" in line


def test_a_non_loopback_stage_needs_the_opt_in(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    body = STAGE + 'creature = "mammoth"\nhost = "0.0.0.0"\nport = 0\n'
    assert "allow_remote" in refused_at_load(tmp_path, body, capsys)


def test_unwritable_recorder_output_is_refused_at_load(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "afile").write_text("x")
    body = f'[services.rec]\ntype = "recorder"\n[services.rec.config]\noutput = "{tmp_path}/afile/r.mcap"\n'
    assert "not a directory" in refused_at_load(tmp_path, body, capsys)


def test_missing_serial_port_is_refused_at_load(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    body = (
        f'[services.servo]\ntype = "servo"\n[services.servo.config]\npuppet = "{REPO}/hw/dynamixel/puppets/mammoth.toml"\n'
        'port = "/dev/ttyNOSUCHPORT"\n'
    )
    assert "/dev/ttyNOSUCHPORT does not exist" in refused_at_load(tmp_path, body, capsys)


def test_a_corrupt_profile_is_refused_at_load(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.puppet"
    data = bytearray(PROFILE.read_bytes())
    data[len(data) // 2 : len(data) // 2 + 64] = bytes(64)
    bad.write_bytes(bytes(data))
    assert "bad.puppet" in refused_at_load(tmp_path, STAGE + f'profile = "{bad}"\nport = 0\n', capsys)


def test_replay_of_a_file_without_readable_messages_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    empty = tmp_path / "empty.mcap"
    write_frames(empty, [])
    code, err = run(["replay", str(empty), "--run", "nosuchstack-errtest"], capsys)
    assert code == 2 and "no" in one_line(err)
    zero = tmp_path / "zero.mcap"
    zero.write_bytes(b"")
    code, err = run(["replay", str(zero)], capsys)
    assert code == 2 and "empty" in one_line(err)
    assert write_frames(tmp_path / "one.mcap", [("capture.skeleton", skeleton(0, 1))]) == 1


def _parser_raising(exc: BaseException) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="puppet")
    parser.add_argument("-v", "--verbose", action="store_true")
    sub = parser.add_subparsers(dest="command")
    p = sub.add_parser("boom")

    def boom(args: argparse.Namespace) -> int:
        raise exc

    p.set_defaults(func=boom)
    return parser


@pytest.mark.parametrize(
    "exc",
    [ValueError("bad value\nover two lines"), FileNotFoundError(2, "No such file or directory", "x.bvh"), MemoryError()],
)
def test_the_top_level_rule(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], exc: BaseException) -> None:
    monkeypatch.setattr(cli, "build_parser", lambda: _parser_raising(exc))
    code, err = run(["boom"], capsys)
    line = one_line(err)
    assert code == 2 and line.startswith("puppet boom: error: ") and "-v" in line
    with pytest.raises(type(exc)):
        cli.main(["-v", "boom"])


def test_a_bug_keeps_its_traceback(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(cli, "build_parser", lambda: _parser_raising(ZeroDivisionError("bug")))
    with pytest.raises(ZeroDivisionError):
        cli.main(["boom"])
