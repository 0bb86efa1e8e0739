"""Tests of puppetry.performance and puppetry.importers on real BVH files and synthetic CSVs.

The real files live outside the repository, in ``../shared/data`` next to the repo root
(CMU subject 131 and ReActIdle; see their SOURCE.md). Tests needing them fail with a clear
message when they are missing.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from protocol.frames import SKEL_LOST, SKEL_TRACKED
from puppetry.human import INDEX, JOINTS, NUM_JOINTS
from puppetry.importers import (
    PerformanceImportError,
    Placement,
    detect_format,
    load_performance,
    write_skeleton_csv,
)
from puppetry.importers.bvh import detect_scale, parse_bvh, read_bvh
from puppetry.importers.skeleton_csv import KINECT_JOINTS
from puppetry.performance import Performance
from tests.helpers import assert_adult_limbs, axis_rot, import_cli

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"

#: (directory, file, frames, fps) from the SOURCE.md files.
CMU = [
    ("cmu-131", f, n, 120.0)
    for f, n in (("131_01.bvh", 994), ("131_02.bvh", 1247), ("131_03.bvh", 1102))
]
REACTIDLE = [
    ("reactidle", f, n, 24.0)
    for f, n in (
        ("000_genuine.bvh", 2202),
        ("002_genuine.bvh", 1519),
        ("003_genuine.bvh", 918),
        ("002_acted.bvh", 3223),
        ("003_acted.bvh", 3883),
        ("007_acted.bvh", 3110),
        ("008_acted.bvh", 3072),
    )
]
REAL = CMU + REACTIDLE


def data_file(directory: str, name: str) -> Path:
    """A shared data file, failing the test clearly when the data set is not there."""
    p = DATA / directory / name
    if not p.is_file():
        pytest.fail(
            f"missing test data {p}: the real BVH files are expected in ../shared/data relative "
            f"to the repo root ({REPO}); see shared/data/{directory}/SOURCE.md for their origin"
        )
    return p


_cache: dict[str, Performance] = {}


def real(directory: str, name: str) -> Performance:
    key = f"{directory}/{name}"
    if key not in _cache:
        _cache[key] = load_performance(data_file(directory, name))
    return _cache[key]


def col(perf: Performance, joint: str, axis: int) -> np.ndarray:
    return perf.positions[:, INDEX[joint], axis]


# -- real BVH files ------------------------------------------------------------------------------


@pytest.mark.parametrize(("directory", "name", "frames", "fps"), REAL, ids=[r[1] for r in REAL])
def test_real_bvh_frames_fps_and_map(directory: str, name: str, frames: int, fps: float) -> None:
    perf = real(directory, name)
    assert len(perf) == frames
    assert perf.fps == fps
    assert perf.times_s[0] == 0.0
    assert perf.times_s[-1] == pytest.approx((frames - 1) / fps)
    assert perf.positions.shape == (frames, NUM_JOINTS, 3)
    assert np.all(np.isfinite(perf.positions)) and np.all(perf.conf == 1.0)
    expected = ("cmu", "cmu") if directory == "cmu-131" else ("rigify", "m")
    assert (perf.info["joint_map"], perf.info["unit"]) == expected


@pytest.mark.parametrize(("directory", "name", "frames", "fps"), REAL, ids=[r[1] for r in REAL])
def test_real_bvh_bone_lengths_and_height(
    directory: str, name: str, frames: int, fps: float
) -> None:
    perf = real(directory, name)
    # Limb bones are rigid: FK must not stretch them (spine-derived bones do bend: torso is
    # a mean of spine joints in the CMU map).
    assert_adult_limbs(perf, rigid=("elbow", "hand", "knee", "foot"))
    # The head joint (mid-head, ~10 cm below the crown) of an adult-sized figure; the ReActIdle
    # performers' head joints stand 1.22-1.69 m above the floor, CMU 131's 1.3 m.
    head_height = float(np.median(col(perf, "head", 1))) - (-1.0)
    assert 1.2 <= head_height <= 2.0


@pytest.mark.parametrize(("directory", "name", "frames", "fps"), REAL, ids=[r[1] for r in REAL])
def test_real_bvh_stands_upright_on_the_floor(
    directory: str, name: str, frames: int, fps: float
) -> None:
    perf = real(directory, name)
    head, torso = col(perf, "head", 1), col(perf, "torso", 1)
    feet = np.maximum(col(perf, "left_foot", 1), col(perf, "right_foot", 1))
    upright = (head > torso + 0.15) & (torso > feet + 0.4)
    assert upright.mean() > 0.95
    # Spine within 30 degrees of vertical (hip centre -> neck) in most frames.
    hips = (perf.joint("left_hip") + perf.joint("right_hip")) / 2
    spine = perf.joint("neck") - hips
    tilt = np.degrees(np.arccos(spine[:, 1] / np.linalg.norm(spine, axis=1)))
    assert np.mean(tilt < 30) > 0.95
    # Feet (ankles) a few centimetres above the floor at y = -1 when lowest.
    lowest = np.minimum(col(perf, "left_foot", 1), col(perf, "right_foot", 1))
    assert -1.0 < float(np.median(lowest)) < -0.85


@pytest.mark.parametrize(("directory", "name", "frames", "fps"), REAL, ids=[r[1] for r in REAL])
def test_real_bvh_faces_the_sensor(directory: str, name: str, frames: int, fps: float) -> None:
    perf = real(directory, name)
    # The performer's right is +x: shoulders and hips in (nearly) every frame.
    for joint in ("shoulder", "hip"):
        dx = col(perf, f"right_{joint}", 0) - col(perf, f"left_{joint}", 0)
        assert dx.mean() > 0.08 and np.mean(dx > 0) > 0.85, joint
    # Hands at rest (the first second, arms down or by the sides) likewise.
    first = slice(0, int(fps))
    dx = col(perf, "right_hand", 0)[first] - col(perf, "left_hand", 0)[first]
    assert dx.mean() > 0.1
    # Facing -z: the nose direction (left x up) points towards the sensor.
    left = perf.joint("left_shoulder") - perf.joint("right_shoulder")
    facing = np.cross(left, [0.0, 1.0, 0.0])
    assert np.mean(facing[:, 2] < 0) > 0.85
    # Around the distance: the clip's mean torso is placed at (0, 2.5).
    torso = perf.joint("torso")
    assert torso[:, 2].mean() == pytest.approx(2.5) and torso[:, 0].mean() == pytest.approx(0.0)


@pytest.mark.parametrize(
    ("directory", "name", "frames", "fps"), REACTIDLE, ids=[r[1] for r in REACTIDLE]
)
def test_idle_performer_stays_near_the_distance(
    directory: str, name: str, frames: int, fps: float
) -> None:
    perf = real(directory, name)
    # Idle: shuffling and stepping, but no walking (000_genuine steps back 0.3 m once).
    assert np.all(np.abs(perf.positions[..., 2] - 2.5) < 0.8)
    assert np.all(np.abs(perf.positions[..., 0]) < 1.0)


def test_cmu_walk_moves_towards_the_sensor() -> None:
    # Facing is estimated from the body, so a forward walk must approach the sensor.
    perf = real("cmu-131", "131_02.bvh")
    z = col(perf, "torso", 2)
    assert z[:120].mean() - z[-120:].mean() > 1.0


def test_distance_and_anchor_options() -> None:
    p = load_performance(
        data_file("reactidle", "003_genuine.bvh"), placement=Placement(distance=3.25)
    )
    assert col(p, "torso", 2).mean() == pytest.approx(3.25)
    from puppetry.importers.bvh import bvh_to_performance

    q = bvh_to_performance(
        read_bvh(data_file("cmu-131", "131_02.bvh")),
        placement=Placement(anchor="first", floor_y=-0.8),
    )
    assert q.joint("torso")[0, [0, 2]] == pytest.approx([0.0, 2.5])
    assert float(np.median(np.minimum(col(q, "left_foot", 1), col(q, "right_foot", 1)))) > -0.8


def test_resample_real_file_to_30hz() -> None:
    perf = real("cmu-131", "131_01.bvh")
    r = perf.resample(30.0)
    assert r.fps == 30.0
    assert len(r) == math.floor(perf.duration_s * 30 + 1e-6) + 1 == 249
    assert np.allclose(np.diff(r.times_s), 1 / 30)
    # 120 Hz -> 30 Hz: every new instant is an original sample (every 4th).
    assert np.allclose(r.positions, perf.positions[::4][: len(r)])
    idle = real("reactidle", "002_genuine.bvh").resample(30.0)
    assert len(idle) == math.floor((1519 - 1) / 24 * 30 + 1e-6) + 1
    # Bone lengths survive (interpolated joints shorten bones only slightly).
    for k, v in real("reactidle", "002_genuine.bvh").bone_lengths().items():
        assert idle.bone_lengths()[k] == pytest.approx(v, abs=0.005)


def test_frames_from_real_file() -> None:
    perf = real("reactidle", "003_genuine.bvh")
    frames = perf.to_frames(t0_ns=1_000_000)
    assert len(frames) == len(perf)
    assert [fr.seq for fr in frames[:3]] == [0, 1, 2]
    assert frames[24].t_ns == frames[24].src_t_ns == 1_000_000 + 1_000_000_000
    assert all(fr.flags == SKEL_TRACKED and fr.source == "bvh:003_genuine.bvh" for fr in frames)
    back = Performance.from_frames(frames, t0_ns=1_000_000)
    assert back.fps == 24.0
    assert np.allclose(back.times_s, perf.times_s, atol=1e-9)
    assert np.array_equal(back.positions, perf.positions)


# -- Performance on synthetic data ---------------------------------------------------------------


def synthetic(n: int = 5, fps: float = 10.0) -> Performance:
    t = np.arange(n) / fps
    pos = np.zeros((n, NUM_JOINTS, 3))
    pos[:, :, 0] = np.arange(NUM_JOINTS)[None, :] * 0.1
    pos[:, :, 1] = t[:, None]
    pos[:, :, 2] = 2.5
    return Performance(t, pos, np.ones((n, NUM_JOINTS)), "synthetic", fps)


def test_resample_interpolates_and_handles_missing() -> None:
    p = synthetic(5, 10.0)  # t = 0, 0.1, ... 0.4; y = t
    h = INDEX["left_hand"]
    p.positions[2, h] = np.nan
    p.conf[2, h] = 0.0
    r = p.resample(20.0)  # t = 0, 0.05, ..., 0.4
    assert len(r) == 9
    assert np.allclose(r.positions[:, INDEX["head"], 1], r.times_s)  # linear in y
    # Around the missing sample: conf 0 on both sides, no NaN, the valid neighbour held.
    assert list(r.conf[2:7, h]) == [1.0, 0.0, 0.0, 0.0, 1.0]
    assert np.all(np.isfinite(r.positions[:, h]))
    assert r.positions[3, h, 1] == pytest.approx(0.1)  # held from t = 0.1
    assert r.positions[5, h, 1] == pytest.approx(0.3)  # held from t = 0.3
    # conf is the minimum of the neighbours between samples.
    p2 = synthetic(3, 10.0)
    p2.conf[1, 0] = 0.4
    r2 = p2.resample(20.0)
    assert list(r2.conf[:, 0]) == [1.0, 0.4, 0.4, 0.4, 1.0]


def test_to_frames_fills_missing_without_nan() -> None:
    p = synthetic(4)
    h, e = INDEX["right_hand"], INDEX["right_elbow"]
    p.positions[0, h] = np.nan  # before the first observation: take the first valid one
    p.conf[0, h] = 0.0
    p.positions[2:, h] = np.nan  # after: hold the last one
    p.conf[2:, h] = 0.0
    p.positions[:, e] = np.nan  # never observed: sits on its parent (the shoulder)
    p.conf[:, e] = 0.0
    frames = p.to_frames()
    pos = np.array([fr.pos for fr in frames]).reshape(4, NUM_JOINTS, 3)
    assert np.all(np.isfinite(pos))
    assert np.allclose(pos[:, h], p.positions[1, h])
    assert np.allclose(pos[:, e], p.positions[:, INDEX["right_shoulder"]])
    assert [fr.conf[h] for fr in frames] == [0.0, 1.0, 0.0, 0.0]
    assert all(fr.conf[e] == 0.0 for fr in frames)
    # A frame with nothing observed is flagged lost, and still carries finite positions.
    p.conf[3, :] = 0.0
    frames = p.to_frames()
    assert frames[3].flags == SKEL_LOST and frames[2].flags == SKEL_TRACKED
    assert np.allclose(frames[3].pos, frames[2].pos)


def test_performance_validates_shapes() -> None:
    with pytest.raises(ValueError, match="positions must have shape"):
        Performance(np.zeros(2), np.zeros((2, 14, 3)), np.ones((2, 15)), "x", 30.0)
    with pytest.raises(ValueError, match="strictly increasing"):
        Performance(np.zeros(2), np.zeros((2, 15, 3)), np.ones((2, 15)), "x", 30.0)
    with pytest.raises(ValueError, match="conf"):
        Performance(np.arange(2.0), np.zeros((2, 15, 3)), np.full((2, 15), 2.0), "x", 30.0)


# -- synthetic BVH: FK, channel order, units, facing -------------------------------------------

ARM_BVH = """HIERARCHY
ROOT Base
{{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition {order}
  JOINT Upper
  {{
    OFFSET 0 {L} 0
    CHANNELS 3 Zrotation Yrotation Xrotation
    End Site
    {{
      OFFSET 0 {L} 0
    }}
  }}
}}
MOTION
Frames: 2
Frame Time: 0.5
0 0 0 0 0 0 0 0 0
1 2 3 {a} {b} 0 0 0 90
"""


def test_fk_follows_channel_order() -> None:
    # Root rotations 90 about the first-listed axis then 90 about the second (intrinsic):
    # R = R1 @ R2; Upper's 90 degrees about X bends the end site from +y to +z locally.
    zx = parse_bvh(ARM_BVH.format(order="Zrotation Xrotation Yrotation", L=1, a=90, b=90))
    xz = parse_bvh(ARM_BVH.format(order="Xrotation Zrotation Yrotation", L=1, a=90, b=90))
    assert zx.names == ["Base", "Upper", "Upper_end"]
    p0 = zx.global_positions()[0]
    assert np.allclose(p0, [[0, 0, 0], [0, 1, 0], [0, 2, 0]])

    zx_root = axis_rot("Z", 90) @ axis_rot("X", 90)
    xz_root = axis_rot("X", 90) @ axis_rot("Z", 90)
    for bvh, r_root in ((zx, zx_root), (xz, xz_root)):
        p1 = bvh.global_positions()[1]
        t = np.array([1.0, 2.0, 3.0])
        upper = t + r_root @ [0, 1, 0]
        end = upper + r_root @ axis_rot("X", 90) @ [0, 1, 0]
        assert np.allclose(p1, [t, upper, end])
    assert not np.allclose(zx.global_positions()[1], xz.global_positions()[1])


def test_position_channels_replace_or_add() -> None:
    # A child whose position channels repeat its OFFSET (Blender style) replaces it; the root's
    # small displacement from its OFFSET adds to it.
    text = """HIERARCHY
ROOT R
{
OFFSET 0 1 0
CHANNELS 3 Xposition Yposition Zposition
JOINT C
{
OFFSET 0 0.5 0
CHANNELS 3 Xposition Yposition Zposition
End Site
{
OFFSET 0 0.1 0
}
}
}
MOTION
Frames: 2
Frame Time: 0.1
0.1 0 0 0 0.5 0
0.2 0 0 0 0.6 0
"""
    bvh = parse_bvh(text)
    assert bvh.position_modes() == ["add", "replace", "add"]
    pos = bvh.global_positions()
    assert np.allclose(pos[1], [[0.2, 1, 0], [0.2, 1.6, 0], [0.2, 1.7, 0]])
    assert np.allclose(bvh.global_positions(position_channels="add")[1, 1], [0.2, 2.1, 0])


def tpose_bvh(unit: float = 1.0, facing: str = "+z", frames: int = 3) -> str:
    """A CMU-named standing T-pose figure 1.7 m tall in ``unit`` metres per file unit."""
    s = 1.0 / unit
    # Side sign: a figure facing +z has its left at +x (facing = left x up).
    lx = {"+z": (1, 0), "-z": (-1, 0), "+x": (0, -1), "-x": (0, 1)}[facing]

    def side(v: float) -> str:
        return f"{v * lx[0] * s:.6f} 0 {v * lx[1] * s:.6f}"

    def up(v: float) -> str:
        return f"0 {v * s:.6f} 0"

    def node(kind: str, name: str, off: str, children: str, end: str | None = None) -> str:
        inner = children if end is None else f"End Site {{ OFFSET {end} }}"
        channels = "CHANNELS 3 Zrotation Yrotation Xrotation"
        return f"{kind} {name}\n{{\nOFFSET {off}\n{channels}\n{inner}\n}}\n"

    def arm(sd: str, k: int) -> str:
        return node(
            "JOINT",
            f"{sd}Shoulder",
            side(k * 0.18) + "",
            node(
                "JOINT",
                f"{sd}Elbow",
                side(k * 0.28),
                node("JOINT", f"{sd}Wrist", side(k * 0.25), "", end=side(k * 0.08)),
            ),
        )

    def leg(sd: str, k: int) -> str:
        return node(
            "JOINT",
            f"{sd}Hip",
            side(k * 0.1),
            node(
                "JOINT",
                f"{sd}Knee",
                up(-0.45),
                node("JOINT", f"{sd}Ankle", up(-0.42), "", end=up(-0.08)),
            ),
        )

    spine = node(
        "JOINT",
        "Chest",
        up(0.12),
        node(
            "JOINT",
            "Chest2",
            up(0.2),
            node("JOINT", "Neck", up(0.2), node("JOINT", "Head", up(0.15), "", end=up(0.08)))
            + arm("Left", 1)
            + arm("Right", -1),
        ),
    )
    root = (
        f"ROOT Hips\n{{\nOFFSET 0 0 0\nCHANNELS 6 Xposition Yposition Zposition Zrotation "
        f"Yrotation Xrotation\n{spine}{leg('Left', 1)}{leg('Right', -1)}}}\n"
    )
    nchan = 6 + 3 * 16  # the root and 16 joints of 3 rotation channels
    line = f"0 {0.95 * s:.6f} 0 " + " ".join(["0"] * (nchan - 3))
    return (
        "HIERARCHY\n"
        + root
        + f"MOTION\nFrames: {frames}\nFrame Time: 0.0333333\n"
        + "\n".join([line] * frames)
        + "\n"
    )


@pytest.mark.parametrize(
    ("unit", "name"),
    [(1.0, "m"), (0.01, "cm"), (0.001, "mm"), (0.0254, "in"), (0.0254 / 0.45, "cmu")],
)
def test_scale_detection(tmp_path: Path, unit: float, name: str) -> None:
    bvh = parse_bvh(tpose_bvh(unit))
    scale, got = detect_scale(bvh)
    assert got == name and scale == pytest.approx(unit)
    f = tmp_path / "fig.bvh"
    f.write_text(tpose_bvh(unit))
    perf = load_performance(f)
    assert perf.fps == 30.0
    assert perf.bone_lengths()["left_elbow"] == pytest.approx(0.28, abs=1e-5)
    # Soles (ankle end sites) at the floor y = -1; the head joint 1.62 m above them.
    assert col(perf, "head", 1)[0] == pytest.approx(-1.0 + 1.62, abs=1e-5)


@pytest.mark.parametrize("facing", ["+z", "-z", "+x", "-x"])
def test_facing_auto_turns_figure_to_the_sensor(tmp_path: Path, facing: str) -> None:
    f = tmp_path / "fig.bvh"
    f.write_text(tpose_bvh(1.0, facing))
    for how in ("auto", facing):
        perf = load_performance(f, placement=Placement(facing=how))
        pos = perf.positions[0]
        # Right hand at +x, shoulders level in z (no residual turn), torso at the distance.
        assert pos[INDEX["right_hand"], 0] == pytest.approx(0.18 + 0.28 + 0.25, abs=1e-6)
        assert pos[INDEX["left_hand"], 0] == pytest.approx(-(0.18 + 0.28 + 0.25), abs=1e-6)
        assert pos[:, 2] == pytest.approx(np.full(NUM_JOINTS, 2.5), abs=1e-6)
        # Soles (ankle end sites) on the floor at y = -1.
        assert pos[INDEX["left_foot"], 1] == pytest.approx(-1.0 + 0.08, abs=1e-6)


def test_user_map_from_toml(tmp_path: Path) -> None:
    f = tmp_path / "fig.bvh"
    f.write_text(tpose_bvh())
    m = tmp_path / "map.toml"
    m.write_text('base = "cmu"\n[map]\ntorso = ["Hips", "Neck"]\nleft_hand = "LeftWrist_end"\n')
    perf = load_performance(f, joint_map=m)
    pos = perf.positions[0]
    # torso = mean(Hips, Neck): hips 0.95 m and neck 1.47 m above the soles.
    assert pos[INDEX["neck"], 1] == pytest.approx(-1.0 + 1.47)
    assert pos[INDEX["torso"], 1] == pytest.approx(-1.0 + (0.95 + 1.47) / 2)
    assert pos[INDEX["left_hand"], 0] == pytest.approx(-(0.18 + 0.28 + 0.25 + 0.08))
    assert perf.info["joint_map"] == "map"
    # A full map without base, given as a mapping.
    full = {
        j: n
        for j, n in zip(
            JOINTS,
            [
                "Head",
                "Neck",
                "LeftShoulder",
                "RightShoulder",
                "LeftElbow",
                "RightElbow",
                "LeftWrist",
                "RightWrist",
                "Chest2",
                "LeftHip",
                "RightHip",
                "LeftKnee",
                "RightKnee",
                "LeftAnkle",
                "RightAnkle",
            ],
        )
    }
    perf2 = load_performance(f, joint_map=full)
    assert perf2.positions[0, INDEX["torso"], 1] == pytest.approx(
        perf2.positions[0, INDEX["neck"], 1] - 0.2
    )


# -- bad BVH files -------------------------------------------------------------------------------


def bad(tmp_path: Path, text: str, name: str = "bad.bvh", **kw: object) -> str:
    f = tmp_path / name
    f.write_text(text)
    with pytest.raises(PerformanceImportError) as info:
        load_performance(f, **kw)  # type: ignore[arg-type]
    assert isinstance(info.value, ValueError)
    return str(info.value)


def lines_of(text: str) -> list[str]:
    return text.splitlines()


def test_truncated_bvh_fewer_frames_than_declared(tmp_path: Path) -> None:
    text = tpose_bvh(frames=3)
    lines = lines_of(text)
    msg = bad(tmp_path, "\n".join(lines[:-1]) + "\n")
    frames_line = next(i for i, s in enumerate(lines, 1) if s.startswith("Frames:"))
    assert f"bad.bvh:{len(lines) - 1}:" in msg
    assert f"3 frames declared at line {frames_line}" in msg and "ends after 2" in msg


def test_bvh_short_and_long_motion_lines(tmp_path: Path) -> None:
    lines = lines_of(tpose_bvh(frames=3))
    last = len(lines)
    short = lines[:-1] + [lines[-1].rsplit(" ", 5)[0]]  # cut mid-line, as a truncated write
    msg = bad(tmp_path, "\n".join(short))
    assert f"bad.bvh:{last}:" in msg and "motion line is short" in msg and "expected 54" in msg
    long_ = lines[:-2] + [lines[-2] + " 0 0", lines[-1]]
    msg = bad(tmp_path, "\n".join(long_))
    assert f"bad.bvh:{last - 1}:" in msg and "expected 54 values" in msg and "found 56" in msg


def test_bvh_non_numeric_and_extra_frames(tmp_path: Path) -> None:
    lines = lines_of(tpose_bvh(frames=3))
    broken = lines[:-1] + [lines[-1].replace(" 0 ", " zero ", 1)]
    msg = bad(tmp_path, "\n".join(broken))
    assert f"bad.bvh:{len(lines)}:" in msg and "'zero'" in msg and "not a finite number" in msg
    msg = bad(tmp_path, "\n".join(lines + [lines[-1]]))
    assert f"bad.bvh:{len(lines) + 1}:" in msg and "more motion lines than the 3 frames" in msg


def test_bvh_bad_hierarchy(tmp_path: Path) -> None:
    text = tpose_bvh().replace(
        "CHANNELS 3 Zrotation Yrotation Xrotation", "CHANNELS 3 Zrotation Yrotation Wrotation", 1
    )
    lines = lines_of(text)
    at = next(i for i, s in enumerate(lines, 1) if "Wrotation" in s)
    msg = bad(tmp_path, text)
    assert f"bad.bvh:{at}:" in msg and "unknown channel 'Wrotation'" in msg
    msg = bad(tmp_path, "ROOT Hips\n{\n}\n")
    assert "bad.bvh:1:" in msg and "expected HIERARCHY" in msg


def test_user_map_unknown_joints_and_missing_entries(tmp_path: Path) -> None:
    f = tmp_path / "fig.bvh"
    f.write_text(tpose_bvh())
    m = tmp_path / "map.toml"
    m.write_text('base = "cmu"\n[map]\n# hands\nleft_hand = "LeftPalm"\n')
    with pytest.raises(
        PerformanceImportError, match=r"map\.toml:4: .*left_hand = LeftPalm names no joint"
    ):
        load_performance(f, joint_map=m)
    m.write_text('[map]\nhead = "Head"\nneck = "Neck"\n')
    with pytest.raises(
        PerformanceImportError,
        match=r"map\.toml:1: the map lacks required joints: "
        r"left_shoulder, right_shoulder",
    ):
        load_performance(f, joint_map=m)
    m.write_text('base = "cmu"\n[map]\n\nlefthand = "LeftWrist"\n')
    with pytest.raises(PerformanceImportError, match=r"map\.toml:4: unknown joint 'lefthand'"):
        load_performance(f, joint_map=m)
    other = tmp_path / "other.bvh"
    other.write_text(tpose_bvh().replace("Chest", "Thorax"))
    with pytest.raises(PerformanceImportError, match="no built-in joint map .* fits"):
        load_performance(other)
    with pytest.raises(PerformanceImportError, match="unknown joint map 'nosuchmap'"):
        load_performance(f, joint_map="nosuchmap")


def test_map_collapsing_a_bone_is_rejected(tmp_path: Path) -> None:
    f = tmp_path / "fig.bvh"
    f.write_text(tpose_bvh())
    with pytest.raises(
        PerformanceImportError, match="puts left_elbow and left_shoulder at the same"
    ):
        load_performance(
            f,
            joint_map={
                **{
                    j: n
                    for j, n in zip(
                        JOINTS,
                        [
                            "Head",
                            "Neck",
                            "LeftShoulder",
                            "RightShoulder",
                            "LeftShoulder",
                            "RightElbow",
                            "LeftWrist",
                            "RightWrist",
                            "Chest2",
                            "LeftHip",
                            "RightHip",
                            "LeftKnee",
                            "RightKnee",
                            "LeftAnkle",
                            "RightAnkle",
                        ],
                    )
                }
            },
        )


# -- skeleton CSV --------------------------------------------------------------------------------


def test_csv_round_trip_of_real_performance(tmp_path: Path) -> None:
    perf = real("reactidle", "002_acted.bvh").resample(30.0)
    f = tmp_path / "take.csv"
    write_skeleton_csv(perf, f)
    assert detect_format(f) == "csv"
    # The file is in OpenNI convention: x negated.
    with f.open() as fh:
        row = next(iter(csv.DictReader(fh)))
    assert float(row["right_hand_x"]) == -perf.positions[0, INDEX["right_hand"], 0]
    assert float(row["right_hand_x"]) < float(row["left_hand_x"])
    back = load_performance(f)
    assert np.array_equal(back.positions, perf.positions)
    assert np.array_equal(back.conf, perf.conf)
    assert np.array_equal(back.times_s, perf.times_s)
    assert back.fps == pytest.approx(30.0) and back.source == "csv:take.csv"
    # mirror_x: written and read mirrored gives the same performance too.
    write_skeleton_csv(perf, f, mirror_x=True)
    assert np.array_equal(load_performance(f, mirror_x=True).positions, perf.positions)
    assert np.array_equal(load_performance(f).positions[..., 0], -perf.positions[..., 0])


def write_rows(path: Path, header: list[str], rows: list[list[object]]) -> Path:
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)
    return path


def simple_header(joints: tuple[str, ...] = JOINTS) -> list[str]:
    h = ["t", "frame_id"]  # an extra column, ignored
    for j in joints:
        h += [f"{j}_x", f"{j}_y", f"{j}_z"]
    return h


def test_csv_missing_cells_extra_columns_and_conf(tmp_path: Path) -> None:
    header = simple_header() + ["head_conf"]
    rows = []
    for i in range(3):
        row: list[object] = [i / 30, i]
        for j in range(NUM_JOINTS):
            row += [0.1 * j, 0.5, 2.0 + i]
        row.append(0.25)
        rows.append(row)
    li = 2 + 3 * INDEX["left_hand"]
    rows[1][li : li + 3] = ["", "", ""]  # left hand missing in row 1
    rows[2][li] = ""  # a partial joint counts as missing too
    f = write_rows(tmp_path / "s.csv", header, rows)
    perf = load_performance(f)
    h = INDEX["left_hand"]
    assert list(perf.conf[:, h]) == [1.0, 0.0, 0.0]
    assert np.all(np.isnan(perf.positions[1:, h]))
    assert list(perf.conf[:, INDEX["head"]]) == [0.25] * 3
    assert perf.positions[0, INDEX["torso"]] == pytest.approx([-0.8, 0.5, 2.0])  # x negated
    frames = perf.to_frames()
    assert frames[1].conf[h] == 0.0 and frames[1].pos[3 * h : 3 * h + 3] == pytest.approx(
        [-0.6, 0.5, 2.0]
    )  # held from row 0


def test_csv_in_millimetres_and_some_joints_absent(tmp_path: Path) -> None:
    joints = ("head", "torso", "left_hand")
    rows = [[0.0, 0, 100.0, 1500.0, 2400.0, 0.0, 1000.0, 2500.0, -300.0, 900.0, 2300.0]]
    rows.append([0.04] + rows[0][1:])
    f = write_rows(tmp_path / "mm.csv", simple_header(joints), rows)
    perf = load_performance(f)
    assert perf.positions[0, INDEX["head"]] == pytest.approx([-0.1, 1.5, 2.4])
    assert perf.positions[0, INDEX["left_hand"]] == pytest.approx([0.3, 0.9, 2.3])
    assert perf.conf[0, INDEX["right_hand"]] == 0.0 and perf.fps == pytest.approx(25.0)


def kinect_csv(path: Path, camel: bool, with_state: bool = False) -> Path:
    """A Kinect SDK v1 CSV in skeleton space (x already mirrored), joint k at x = 0.01 k."""

    def colname(j: str, part: str) -> str:
        if camel:
            return "".join(w.capitalize() for w in j.split("_")) + "_" + part.upper()
        return f"{j}_{part}"

    header = ["t"]
    for j in KINECT_JOINTS:
        header += [colname(j, a) for a in "xyz"] + ([colname(j, "state")] if with_state else [])
    rows = []
    for i in range(2):
        row: list[object] = [i / 30]
        for k in range(len(KINECT_JOINTS)):
            row += [0.01 * k, 1.0 - 0.05 * k, 2.0 + i] + (
                [2 if k != 7 else 1] if with_state else []
            )
        rows.append(row)
    hand = 1 + (4 if with_state else 3) * KINECT_JOINTS.index("hand_right")
    rows[1][hand : hand + 3] = ["", "", ""]  # right hand lost in row 1: the wrist stands in
    return write_rows(path, header, rows)


@pytest.mark.parametrize("camel", [False, True])
def test_kinect_csv_variant(tmp_path: Path, camel: bool) -> None:
    f = kinect_csv(tmp_path / "k.csv", camel, with_state=camel)
    assert detect_format(f) == "kinect-csv"
    perf = load_performance(f)
    assert perf.source == "kinect-csv:k.csv"
    k = {j: i for i, j in enumerate(KINECT_JOINTS)}

    def x_of(name: str) -> float:
        return 0.01 * k[name]  # Kinect skeleton space is mirrored already: x kept as is

    expect = {
        "head": "head",
        "neck": "shoulder_center",
        "torso": "spine",
        "left_shoulder": "shoulder_left",
        "right_elbow": "elbow_right",
        "left_hand": "hand_left",
        "right_hand": "hand_right",
        "left_hip": "hip_left",
        "right_knee": "knee_right",
        "left_foot": "ankle_left",
        "right_foot": "ankle_right",
    }
    for joint, kname in expect.items():
        assert perf.positions[0, INDEX[joint], 0] == pytest.approx(x_of(kname)), joint
    # Row 1: right hand missing -> the right wrist, still observed.
    assert perf.positions[1, INDEX["right_hand"], 0] == pytest.approx(x_of("wrist_right"))
    assert perf.conf[1, INDEX["right_hand"]] == 1.0
    if camel:  # hand_left has tracking state 1 (inferred)
        assert perf.conf[0, INDEX["left_hand"]] == 0.5
    # Forcing the OpenNI convention negates x.
    neg = load_performance(f, mirror_x=False)
    assert np.allclose(neg.positions[..., 0], -perf.positions[..., 0])


def test_bad_csv_files(tmp_path: Path) -> None:
    f = write_rows(tmp_path / "a.csv", ["time_s", "head_x", "head_y", "head_z"], [[0, 1, 1, 1]])
    msg = bad(tmp_path, f.read_text(), "a.csv")
    assert "a.csv:1:" in msg and "no 't' column" in msg
    msg = bad(tmp_path, "t,foo_x,foo_y,foo_z\n0,1,2,3\n", "b.csv")
    assert "b.csv:1:" in msg and "none of the 15 openni joints" in msg
    msg = bad(tmp_path, "t,head_x,head_y,head_z\n0,1,2,3\n0.1,1,abc,3\n", "c.csv")
    assert "c.csv:3:" in msg and "'head_y'" in msg and "'abc'" in msg
    msg = bad(tmp_path, "t,head_x,head_y,head_z\n0,1,2,3\n0,1,2,3\n", "d.csv")
    assert "d.csv:3:" in msg and "does not increase" in msg
    msg = bad(tmp_path, "t,head_x,head_y,head_z\n0,1,2,3\n0.1,1,2\n", "e.csv")
    assert "e.csv:3:" in msg and "expected 4" in msg
    msg = bad(tmp_path, "t,head_x,head_y\n0,1,2\n", "f.csv")
    assert "f.csv:1:" in msg and "x, y only" in msg
    msg = bad(tmp_path, "t,head_x,head_y,head_z,head_conf\n0,1,2,3,1.5\n", "g.csv")
    assert "g.csv:2:" in msg and "0..1" in msg
    msg = bad(tmp_path, "\n\nt,head_x,head_y,head_z\n0,nan,2,3\n", "h.csv")
    assert "h.csv:4:" in msg


def test_load_performance_argument_errors(tmp_path: Path) -> None:
    f = write_rows(tmp_path / "s.csv", simple_header(("head",)), [[0, 0, 0, 1, 2]])
    with pytest.raises(ValueError, match="joint maps apply to BVH"):
        load_performance(f, joint_map="cmu")
    with pytest.raises(ValueError, match="unknown format"):
        load_performance(f, format="c3d")


# -- CLI -----------------------------------------------------------------------------------------


cli = import_cli


def test_cli_writes_a_readable_recording(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from protocol.frames import Skeleton
    from protocol.recording import RecordingReader

    src = data_file("cmu-131", "131_03.bvh")
    out = tmp_path / "rec" / "hop.mcap"
    assert (
        cli(
            [
                "import",
                str(src),
                "-o",
                str(out),
                "--rate",
                "30",
                "--distance",
                "3",
                "--performer",
                "2",
                "--map",
                "cmu",
            ]
        )
        == 0
    )
    line = capsys.readouterr().out.strip()
    assert "imported 276 frames" in line and "30 Hz" in line and str(out) in line
    with RecordingReader(out) as r:
        assert r.metadata["source"] == "bvh:131_03.bvh"
        assert r.metadata["import_joint_map"] == "cmu" and r.metadata["import_unit"] == "cmu"
        frames = [fr for topic, _, fr in r.frames() if topic == "capture.skeleton"]
    assert len(frames) == 276 and all(isinstance(fr, Skeleton) for fr in frames)
    assert frames[0].performer == 2 and frames[1].t_ns - frames[0].t_ns == round(1e9 / 30)
    perf = Performance.from_frames(frames)
    assert col(perf, "torso", 2).mean() == pytest.approx(3.0, abs=0.02)


def test_cli_reports_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "t.bvh"
    f.write_text("\n".join(lines_of(tpose_bvh(frames=3))[:-1]))
    assert cli(["import", str(f), "-o", str(tmp_path / "o.mcap")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("puppet import: error: ") and "t.bvh:" in err and "truncated" in err
    assert "Traceback" not in err and not (tmp_path / "o.mcap").exists()
    assert cli(["import", str(tmp_path / "none.csv"), "-o", str(tmp_path / "o.mcap")]) == 2
    assert "no such file" in capsys.readouterr().err
    m = tmp_path / "m.toml"
    m.write_text("[map]\nhead = 'Head'\n")
    f.write_text(tpose_bvh())
    assert cli(["import", str(f), "-o", str(tmp_path / "o.mcap"), "--map", str(m)]) == 2
    assert "lacks required joints" in capsys.readouterr().err


def test_namespaced_names_and_sniffing_without_extension(tmp_path: Path) -> None:
    # Mixamo-style "mixamorig:" prefixes match the built-in names; a BVH without the .bvh
    # extension is recognised by its HIERARCHY line.
    named = "\n".join(
        line.replace(" ", " mixamorig:", 1) if line.startswith(("JOINT ", "ROOT ")) else line
        for line in tpose_bvh().splitlines()
    )
    assert "ROOT mixamorig:Hips" in named and "JOINT mixamorig:LeftWrist" in named
    f = tmp_path / "take.motion"
    f.write_text(named)
    assert detect_format(f) == "bvh"
    perf = load_performance(f)
    plain = tmp_path / "plain.bvh"
    plain.write_text(tpose_bvh())
    assert np.array_equal(perf.positions, load_performance(plain).positions)
