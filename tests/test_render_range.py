"""``puppet render --start --duration --preview`` and the progress lines with an ETA (issue 16
item 8). The take is test_render's: 30 poses at 30 Hz (1 s) of the mammoth's walk."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from puppetry.creatures import load_creature
from puppetry.rig.dofs import dof_set_id
from puppetry.rig.model import Creature
from tests.test_render import N_POSES, T0_NS, H, W, _cli, _write_take
from tools.render.take import read_take
from tools.render.video import RenderOptions, render_times


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    mammoth: Creature = load_creature("mammoth")
    values = mammoth.clip("walk").values[:N_POSES].copy()
    path = tmp_path_factory.mktemp("range") / "walk-take.mcap"
    return _write_take(path, mammoth, values, dof_set_id("mammoth", mammoth.dof_names))


def test_render_times_from_start_for_duration(recording: Path) -> None:
    take = read_take(recording)
    full = render_times(take, RenderOptions(fps=10.0))
    assert len(full) == 10 and full[0] == T0_NS
    part = render_times(take, RenderOptions(fps=10.0, start_s=0.3, duration_s=0.4))
    assert len(part) == 4
    np.testing.assert_allclose(part, T0_NS + np.array([0.3, 0.4, 0.5, 0.6]) * 1e9)
    # a duration past the end stops at the last pose
    assert len(render_times(take, RenderOptions(fps=10.0, start_s=0.5, duration_s=60))) == 5
    with pytest.raises(ValueError, match=r"start 5 s is past the end of the take \(0.97 s"):
        render_times(take, RenderOptions(fps=10.0, start_s=5.0))


def test_cli_start_duration_preview_and_eta(recording: Path, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    png = tmp_path / "frames"
    rc = _cli(["render", str(recording), "--png", str(png), "--size", f"{W}x{H}", "--fps", "20",
               "--start", "0.25", "--duration", "0.5", "--preview", "--samples", "0"])
    assert rc == 0
    files = sorted(png.glob("frame_*.png"))
    assert len(files) == 5  # 0.5 s at half of 20 fps
    assert np.asarray(Image.open(files[0])).shape == (H // 2, W // 2, 3)  # half size
    cap = capsys.readouterr()
    assert "5 frames (0.50 s from 0.25 s of a 0.97 s take, 160x90 at 10 fps" in cap.out, cap.out
    # not a terminal: plain progress lines with an ETA
    assert "render: 5/5 frames (100 %)" in cap.err and "ETA 0m00s" in cap.err, cap.err


def test_cli_start_past_the_end_is_an_error(recording: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert _cli(["render", str(recording), "--png", "unused", "--start", "9", "--no-progress"]) == 2
    assert "puppet render: error: start 9 s is past the end of the take" in capsys.readouterr().err
