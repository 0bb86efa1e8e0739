"""Importers against bombs and nonsense (issue 17 items 5, 7 and 8): one clear error each."""

from __future__ import annotations

from pathlib import Path

import pytest

from puppetry.importers import PerformanceImportError, load_performance
from puppetry.importers import bvh as bvh_mod
from puppetry.importers import skeleton_csv as csv_mod
from puppetry.importers.limits import MAX_FPS, MAX_POSITION_M, MAX_TIME_S
from services.cli.main import main as puppet
from tests.test_importers import tpose_bvh

JOINTS = ("head", "neck", "torso")


def csv_text(rows: list[tuple[str, ...]], joints: tuple[str, ...] = JOINTS) -> str:
    header = ["t"] + [f"{j}_{a}" for j in joints for a in "xyz"]
    return "\n".join([",".join(header)] + [",".join(r) for r in rows]) + "\n"


def good_rows(n: int = 10, t: float = 0.0, dt: float = 1 / 30) -> list[tuple[str, ...]]:
    return [(repr(t + i * dt),) + ("0.1", "1.5", "2.5") * len(JOINTS) for i in range(n)]


def refused(tmp_path: Path, text: str, match: str, name: str = "bad.csv") -> str:
    f = tmp_path / name
    f.write_text(text, encoding="utf-8")
    with pytest.raises(PerformanceImportError, match=match) as e:
        load_performance(f)
    return str(e.value)


def test_a_good_csv_still_imports(tmp_path: Path) -> None:
    f = tmp_path / "ok.csv"
    f.write_text(csv_text(good_rows()))
    assert len(load_performance(f)) == 10


def test_csv_time_1e30_is_one_error_and_leaves_no_recording(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rows = good_rows(5)
    rows[0] = ("1e30",) + rows[0][1:]
    rows = [rows[0]] + [(repr(1e30 * (1 + i)),) + r[1:] for i, r in enumerate(rows[1:], 1)]
    refused(tmp_path, csv_text(rows), "MAX_TIME_S")
    out = tmp_path / "out.mcap"
    assert puppet(["import", str(tmp_path / "bad.csv"), "-o", str(out)]) == 2
    assert not out.exists() and not list(tmp_path.glob(".out.mcap*"))
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_csv_times_too_close_together(tmp_path: Path) -> None:
    rows = [(repr(i * 1e-300),) + r[1:] for i, r in enumerate(good_rows(5))]
    refused(tmp_path, csv_text(rows), "MAX_FPS")
    assert MAX_FPS >= 1000
    rows = [("1.0",) + r[1:] for r in good_rows(5)]
    refused(tmp_path, csv_text(rows), "does not increase")


def test_csv_without_any_joint_value(tmp_path: Path) -> None:
    rows = [(repr(i / 30),) + ("",) * 9 for i in range(5)]
    refused(tmp_path, csv_text(rows), "no joint has a position")


def test_csv_coordinates_of_1e30(tmp_path: Path) -> None:
    rows = good_rows(5)
    rows[2] = (rows[2][0], "1e30") + rows[2][2:]
    refused(tmp_path, csv_text(rows), "MAX_POSITION_M")
    assert MAX_POSITION_M < 1e30 and MAX_TIME_S < 1e30


@pytest.mark.parametrize("cell", ["1_0", "0x10", "1e3_0", "nan", "inf", "１"])
def test_csv_numbers_python_accepts_but_a_csv_does_not(tmp_path: Path, cell: str) -> None:
    rows = good_rows(5)
    rows[1] = (rows[1][0], cell) + rows[1][2:]
    msg = refused(tmp_path, csv_text(rows), "expected a number")
    assert repr(cell) in msg


def test_csv_cell_over_128_kib_and_a_long_line(tmp_path: Path) -> None:
    rows = good_rows(5)
    rows[1] = (rows[1][0], "1" * (200 * 1024)) + rows[1][2:]
    refused(tmp_path, csv_text(rows), "MAX_LINE_CHARS")
    refused(tmp_path, csv_text(good_rows(3)) + "x" * (csv_mod.MAX_LINE_CHARS * 3), "MAX_LINE_CHARS")


def test_csv_row_limit(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(csv_mod, "MAX_ROWS", 100)
    refused(tmp_path, csv_text(good_rows(150)), "MAX_ROWS")
    f = tmp_path / "ok.csv"
    f.write_text(csv_text(good_rows(100)))
    assert len(load_performance(f)) == 100


def test_bvh_with_a_utf8_bom_is_read(tmp_path: Path) -> None:
    f = tmp_path / "bom.bvh"
    f.write_bytes(b"\xef\xbb\xbf" + tpose_bvh().encode())
    assert len(load_performance(f)) == 3
    f.write_bytes(b"\xef\xbb\xbf" + tpose_bvh().replace("\n", "\r\n").encode())
    assert len(load_performance(f)) == 3


@pytest.mark.parametrize("ft", ["5e-324", "1e300", "1e-9", "3600"])
def test_bvh_absurd_frame_times(tmp_path: Path, ft: str) -> None:
    text = tpose_bvh().replace("Frame Time: 0.0333333", f"Frame Time: {ft}")
    refused(tmp_path, text, "MIN_FRAME_TIME_S", name="bad.bvh")


def test_bvh_5000_nested_joints(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    n = 5000
    text = "HIERARCHY\nROOT J0\n{\nOFFSET 0 0 0\nCHANNELS 0\n"
    for i in range(1, n):
        text += f"JOINT J{i} {{ OFFSET 0 1 0 CHANNELS 0\n"
    text += "}\n" * n + "MOTION\nFrames: 1\nFrame Time: 0.0333333\n\n"
    refused(tmp_path, text, "MAX_DEPTH", name="deep.bvh")
    assert puppet(["import", str(tmp_path / "deep.bvh"), "-o", str(tmp_path / "o.mcap")]) == 2
    assert "Traceback" not in capsys.readouterr().err


def test_bvh_frame_count_and_line_limits(tmp_path: Path) -> None:
    text = tpose_bvh().replace("Frames: 3", f"Frames: {bvh_mod.MAX_FRAMES + 1}")
    refused(tmp_path, text, "MAX_FRAMES", name="many.bvh")
    text = tpose_bvh() + "0 " * bvh_mod.MAX_LINE_CHARS
    refused(tmp_path, text, "MAX_LINE_CHARS", name="long.bvh")
