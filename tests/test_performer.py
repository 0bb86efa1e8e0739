"""Performer files and rest capture."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from puppetry.performer import PerformerError, load_rest_pose, rest_pose_from_frames, save_performer
from puppetry.synth.body import preset


def test_rest_pose_is_the_robust_median(tmp_path: Path) -> None:
    rest = preset("tall").rest_positions(2.5)
    rng = np.random.default_rng(0)
    frames = rest + rng.normal(0, 0.01, (20, 15, 3))
    frames[3, 6] += 0.5  # one frame of a swapped/glitched hand
    conf = np.ones((20, 15))
    conf[5:8, 7] = 0.0  # a short dropout
    est = rest_pose_from_frames(frames, conf)
    assert np.abs(est - rest).max() < 0.01
    path = save_performer(tmp_path / "p.json", "tall", est)
    assert np.allclose(load_rest_pose(str(path)), est, atol=1e-6)


def test_rest_capture_refuses_bad_input(tmp_path: Path) -> None:
    rest = preset("designer").rest_positions(2.5)
    frames = np.repeat(rest[None], 10, axis=0)
    conf = np.ones((10, 15))
    conf[:, 0] = 0.0
    with pytest.raises(PerformerError, match="joint head was tracked in only 0"):
        rest_pose_from_frames(frames, conf)
    walking = frames.copy()
    walking[:, :, 2] += np.linspace(0, 1, 10)[:, None]
    with pytest.raises(PerformerError, match="stand still"):
        rest_pose_from_frames(walking, np.ones((10, 15)))
    with pytest.raises(PerformerError, match="no performer file"):
        load_rest_pose(str(tmp_path / "nobody.json"))
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "creature-puppetry-performer", "version": 1, "rest_pose": [[0, 0]]}))
    with pytest.raises(PerformerError, match="15 finite"):
        load_rest_pose(str(bad))


def test_rest_capture_cli_from_a_recording(tmp_path: Path) -> None:
    from protocol.recording import write_frames
    from puppetry.performance import Performance
    from services.cli.main import main

    rest = preset("child").rest_positions(3.0)
    t = np.arange(30) / 30.0
    perf = Performance(t, np.repeat(rest[None], 30, axis=0), np.ones((30, 15)), "test", 30.0)
    rec = tmp_path / "rest.mcap"
    write_frames(rec, [("capture.skeleton", fr) for fr in perf.to_frames()])
    out = tmp_path / "kid.json"
    assert main(["rest", "capture", "--performer", "kid", "--recording", str(rec), "-o", str(out)]) == 0
    assert np.allclose(load_rest_pose(str(out)), rest, atol=1e-6)
    assert main(["rest", "capture", "--performer", "kid", "--recording", str(rec), "--start", "5", "-o", str(out)]) == 2
