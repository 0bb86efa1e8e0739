"""DESIGN.toml takes that are surely mistakes (issue 17 item 8): refused, not fitted."""

from __future__ import annotations

from pathlib import Path

import msgspec
import pytest

from protocol.frames import Skeleton
from protocol.recording import RecordingReader, write_frames
from puppetry.design.example import write_example
from puppetry.design.fit import MAX_TAKE_POSITION_M, DesignError, fit_profile
from puppetry.design.spec import load_design


@pytest.fixture(scope="module")
def example(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return write_example("dinosaur", tmp_path_factory.mktemp("example"), seed=0, cycle_s=4.0, rest_s=2.0)


def skeletons(path: Path) -> list[Skeleton]:
    with RecordingReader(path) as r:
        return [fr for _, _, fr in r.frames(["capture.skeleton"]) if isinstance(fr, Skeleton)]


def design_with(tmp_path: Path, example: dict[str, Path], role: str, frames: list[Skeleton]) -> Path:
    """The example's DESIGN.toml with the ``role`` take replaced by ``frames``."""
    take = tmp_path / f"{role.replace(':', '-')}-edited.mcap"
    write_frames(take, [("capture.skeleton", fr) for fr in frames])
    text = example["design"].read_text()
    src = example[role]
    assert f'"{src.name}"' in text
    out = tmp_path / "DESIGN.toml"
    d = example["design"].parent
    out.write_text(text.replace(f'"{src.name}"', f'"{take}"').replace('file = "', f'file = "{d}/').replace(f'file = "{d}//', 'file = "/'))
    return out


def frozen(example: dict[str, Path], n: int = 300) -> list[Skeleton]:
    first = skeletons(example["rest"])[0]
    return [msgspec.structs.replace(first, seq=i, t_ns=first.t_ns + i * 33_333_333, src_t_ns=first.t_ns + i * 33_333_333) for i in range(n)]


def test_a_motionless_rom_take_is_refused(tmp_path: Path, example: dict[str, Path]) -> None:
    with pytest.raises(DesignError, match="does not move.*MIN_TAKE_MOTION_M"):
        fit_profile(load_design(design_with(tmp_path, example, "rom", frozen(example))), cv=False)


def test_a_motionless_cycle_take_is_refused(tmp_path: Path, example: dict[str, Path]) -> None:
    role = next(k for k in example if k.startswith("cycle:"))
    with pytest.raises(DesignError, match="does not move"):
        fit_profile(load_design(design_with(tmp_path, example, role, frozen(example))), cv=False)


def test_a_take_scaled_by_1e30_is_refused(tmp_path: Path, example: dict[str, Path]) -> None:
    role = next(k for k in example if k.startswith("cycle:"))
    big = [msgspec.structs.replace(fr, pos=[v * 1e30 for v in fr.pos]) for fr in skeletons(example[role])]
    with pytest.raises(DesignError, match="MAX_TAKE_POSITION_M"):
        fit_profile(load_design(design_with(tmp_path, example, role, big)), cv=False)
    assert MAX_TAKE_POSITION_M < 1e30
