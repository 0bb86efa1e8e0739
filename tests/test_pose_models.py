"""The lite and heavy pose models (hw/sources/pose_models.py): checked against their pinned
SHA-256 and copied where MediaPipe looks, from the npm package `make setup` fetched."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from hw.sources import pose_models as PM
from hw.sources import webcam as W


def npm_package() -> Path:
    src = PM.DEFAULT_DIR
    assert all((src / n).is_file() for n in PM.MODELS), f"{src}: run `make setup` (npm ci --prefix hw/sources/pose-models)"
    return src


def fake_mediapipe(tmp_path: Path) -> Path:
    root = tmp_path / "mediapipe"
    (root / "modules" / "pose_landmark").mkdir(parents=True)
    return root


def test_the_npm_package_is_the_wheels_release() -> None:
    src = npm_package()
    assert PM.sha256(src / W.MODEL_FILES[1]) == PM.FULL_SHA256
    wheel = W.mediapipe_dir()
    assert wheel is not None
    assert PM.sha256(wheel / "modules" / "pose_landmark" / W.MODEL_FILES[1]) == PM.FULL_SHA256


def test_install_copies_the_pinned_files_once(tmp_path: Path) -> None:
    root = fake_mediapipe(tmp_path)
    lines = PM.install(npm_package(), root)
    assert all("installed into" in line for line in lines) and len(lines) == 2
    for name, digest in PM.MODELS.items():
        assert PM.sha256(root / "modules" / "pose_landmark" / name) == digest
    assert PM.status(root) == {0: True, 1: False, 2: True}
    assert all("already installed" in line for line in PM.install(npm_package(), root))
    assert not [p for p in (root / "modules" / "pose_landmark").iterdir() if p.name.startswith(".")]


def test_a_file_that_is_not_the_pinned_one_is_refused(tmp_path: Path) -> None:
    src = tmp_path / "pkg"
    shutil.copytree(npm_package(), src)
    lite = src / "pose_landmark_lite.tflite"
    data = bytearray(lite.read_bytes())
    data[1000] ^= 0xFF  # one flipped byte
    lite.write_bytes(bytes(data))
    root = fake_mediapipe(tmp_path)
    with pytest.raises(PM.ModelInstallError, match="not the pinned"):
        PM.install(src, root)
    assert not (root / "modules" / "pose_landmark" / "pose_landmark_lite.tflite").exists()


def test_missing_package_or_mediapipe_says_what_to_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = fake_mediapipe(tmp_path)
    with pytest.raises(PM.ModelInstallError, match="npm ci --prefix hw/sources/pose-models"):
        PM.install(tmp_path / "nothing", root)
    with pytest.raises(PM.ModelInstallError, match="does not exist"):
        PM.install(npm_package(), tmp_path / "not-mediapipe")
    # The venv's mediapipe already has them (make setup): nothing is needed from DIR.
    assert PM.main(["install", str(tmp_path / "nothing")]) == 0
    assert "already installed" in capsys.readouterr().out
    assert PM.main(["bogus"]) == 2 and "usage" in capsys.readouterr().err
