"""Tests of the ASF/AMC importer (puppetry.importers.asf_amc) and ``puppet import FILE.amc``.

The real files are HDM05 (5 actors, ASF/AMC, 120 Hz) in ``../shared/data/hdm05`` next to the
repo root (see its SOURCE.md). Tests needing them fail with a clear message when they are
missing. Small synthetic skeletons check the rotation conventions exactly.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from puppetry.human import INDEX
from puppetry.importers.asf_amc import (
    ACCLAIM_MAP,
    AsfSkeleton,
    euler_fixed,
    find_asf,
    load_amc,
    parse_asf,
    read_amc,
    read_asf,
)
from puppetry.importers.errors import PerformanceImportError
from puppetry.performance import Performance
from tests.helpers import assert_adult_limbs, axis_rot, import_cli

REPO = Path(__file__).resolve().parents[1]
HDM05 = REPO.parent / "shared" / "data" / "hdm05"
ACTORS = ("bd", "bk", "dg", "mm", "tr")
M_PER_UNIT = 0.0254 / 0.45


def hdm05(*parts: str) -> Path:
    """A file of the HDM05 set, failing the test clearly when the data set is not there."""
    p = HDM05.joinpath(*parts)
    if not p.exists():
        pytest.fail(
            f"missing test data {p}: the HDM05 ASF/AMC files are expected in "
            f"../shared/data/hdm05 relative to the repo root ({REPO}); see "
            "shared/data/hdm05/SOURCE.md for their origin"
        )
    return p


def takes(actor: str, cls: str) -> list[Path]:
    found = sorted(hdm05("amc").glob(f"HDM_{actor}_{cls}_*_120.amc"))
    if not found:
        pytest.fail(f"no HDM05 take of class {cls} for actor {actor} in {hdm05('amc')}")
    return found


_cache: dict[Path, Performance] = {}


def take(path: Path) -> Performance:
    if path not in _cache:
        _cache[path] = load_amc(path)
    return _cache[path]


def col(perf: Performance, joint: str, axis: int) -> np.ndarray:
    return perf.positions[:, INDEX[joint], axis]


def knee_angle(perf: Performance, side: str) -> np.ndarray:
    """(T,) hip-knee-ankle angle in degrees (180 = straight leg)."""
    a = perf.joint(f"{side}_hip") - perf.joint(f"{side}_knee")
    b = perf.joint(f"{side}_foot") - perf.joint(f"{side}_knee")
    cos = np.sum(a * b, axis=1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def frame_lines(path: Path) -> int:
    return sum(
        1 for line in path.read_text(errors="replace").splitlines() if line.strip().isdigit()
    )


# -- real HDM05 files -----------------------------------------------------------------------------


@pytest.mark.parametrize("actor", ACTORS)
def test_hdm05_skeletons(actor: str) -> None:
    sk = read_asf(hdm05("asf", f"HDM_{actor}.asf"))
    assert len(sk.bones) == 31 and sk.bones[0].name == "root"
    assert (sk.length_unit, sk.angle_unit) == (0.45, "deg")
    assert sk.metres_per_unit == pytest.approx(0.056444, abs=1e-6)  # the CMU FAQ's factor
    assert sk.bones[0].dof == ("tx", "ty", "tz", "rx", "ry", "rz")
    assert sk.bones[sk.index("lfemur")].dof == ("rx", "ry", "rz")
    assert sk.bones[sk.index("lfoot")].dof == ("rx", "rz")
    assert sk.bones[sk.index("lhipjoint")].dof == ()
    assert sk.bones[sk.bones[sk.index("ltibia")].parent].name == "lfemur"
    assert sk.num_channels == 62
    # The rest pose stands upright: toes to the end of the head bone 1.5-1.9 m, left at +x.
    rest = sk.rest_positions() * sk.metres_per_unit
    assert 1.5 < float(rest[:, 1].max() - rest[:, 1].min()) < 1.9
    assert rest[sk.index("lhumerus"), 0] > 0.2 > -0.2 > rest[sk.index("rhumerus"), 0]
    ACCLAIM_MAP.resolve(sk.names)


@pytest.mark.parametrize("actor", ACTORS)
def test_hdm05_frames_fps_and_info(actor: str) -> None:
    path = takes(actor, "squat1Reps")[0]
    perf = take(path)
    n = frame_lines(path)
    assert len(perf) == n > 50
    assert perf.fps == 120.0 and perf.times_s[0] == 0.0
    assert perf.times_s[-1] == pytest.approx((n - 1) / 120)
    assert np.all(np.isfinite(perf.positions)) and np.all(perf.conf == 1.0)
    assert perf.source == f"amc:{path.name}"
    assert perf.info["format"] == "amc" and perf.info["joint_map"] == "acclaim"
    assert Path(perf.info["asf"]).name == f"HDM_{actor}.asf"  # found in ../asf/
    assert perf.info["amc_fps"] == "120"
    # Another rate is only a time base: the same positions.
    slow = load_amc(path, fps=60.0)
    assert slow.fps == 60.0 and slow.times_s[-1] == pytest.approx((n - 1) / 60)
    assert np.allclose(slow.positions, perf.positions)


@pytest.mark.parametrize("actor", ACTORS)
def test_hdm05_height_bones_and_floor(actor: str) -> None:
    perf = take(takes(actor, "squat1Reps")[0])
    # Standing (the top of the squat): head above the feet by an adult's size.
    feet = np.minimum(col(perf, "left_foot", 1), col(perf, "right_foot", 1))
    rise = float(np.percentile(col(perf, "head", 1) - feet, 95))
    assert 1.4 <= rise <= 2.1, rise
    # Rigid FK: the limb bones keep their lengths (the head, neck and torso span bending spine
    # bones). The forearm too, although its lwrist part twists: dof ry turns about the bone's
    # own axis in the fixed-axis convention, and about a crosswise one in the moving-axes one.
    bones = assert_adult_limbs(perf, rigid=("shoulder", "elbow", "hand", "knee", "foot"))
    sk = read_asf(hdm05("asf", f"HDM_{actor}.asf"))
    femur = sk.bones[sk.index("lfemur")].length * M_PER_UNIT
    assert bones["left_knee"] == pytest.approx(femur, abs=1e-9)
    # Ankles above the floor at y = -1 while standing (the take's start): 5-15 cm in HDM05,
    # the floor being the toes' level.
    assert -0.97 < float(feet[:10].mean()) < -0.83


@pytest.mark.parametrize("actor", ACTORS)
def test_hdm05_faces_the_sensor_left_is_left(actor: str) -> None:
    perf = take(takes(actor, "squat1Reps")[0])
    # The stack convention (as for BVH): the performer's right at +x, facing -z.
    for joint in ("shoulder", "hip"):
        dx = col(perf, f"right_{joint}", 0) - col(perf, f"left_{joint}", 0)
        assert dx.mean() > 0.08 and np.mean(dx > 0) > 0.95, joint
    left = perf.joint("left_shoulder") - perf.joint("right_shoulder")
    assert np.mean(np.cross(left, [0.0, 1.0, 0.0])[:, 2] < 0) > 0.95
    torso = perf.joint("torso")
    assert torso[:, 2].mean() == pytest.approx(2.5) and torso[:, 0].mean() == pytest.approx(0.0)
    # And the performer's own sides by what they do: the left foot kicks...
    kick = take(takes(actor, "kickLFront1Reps")[0])
    assert col(kick, "left_foot", 1).max() - col(kick, "right_foot", 1).max() > 0.5
    # ... the right hand grabs high and deposits on the floor ...
    grab = take(takes(actor, "grabHighR")[0])
    assert col(grab, "right_hand", 1).max() - col(grab, "left_hand", 1).max() > 0.4
    deposit = take(takes(actor, "depositFloorR")[0])
    assert col(deposit, "right_hand", 1).min() < col(deposit, "left_hand", 1).min() - 0.08
    # ... and elbowToKnee "LelbowStart" brings the left elbow to the right knee first.
    etk = take(takes(actor, "elbowToKnee1RepsLelbowStart")[0])
    half = len(etk) // 2

    def reach(elbow: str, knee: str) -> float:
        d = etk.joint(elbow)[:half] - etk.joint(knee)[:half]
        return float(np.linalg.norm(d, axis=1).min())

    assert reach("left_elbow", "right_knee") < reach("right_elbow", "left_knee") - 0.3


@pytest.mark.parametrize("actor", ACTORS)
def test_hdm05_squat_bends_knees_feet_stay(actor: str) -> None:
    for path in takes(actor, "squat1Reps")[:3]:
        perf = take(path)
        hips = (col(perf, "left_hip", 1) + col(perf, "right_hip", 1)) / 2
        assert hips[:10].mean() - hips.min() > 0.35, path.name
        for side in ("left", "right"):
            knee = knee_angle(perf, side)
            assert knee[:10].mean() > 130 and knee.min() < 60, (path.name, side)
        # The feet stay planted while the body goes down and up: the root translation comes
        # from the markers, the ankles from the joint angles, so a wrong rotation convention
        # lets them wander. Measured over all 52 squats: the ankles move 0.05-0.17 m
        # horizontally; with the moving-axes reading (R1 @ R2 @ R3) 0.17-1.7 m.
        sk = read_asf(find_asf(path))
        world = sk.global_positions(read_amc(path, sk).values, scale=sk.metres_per_unit)
        for ankle in ("ltibia", "rtibia"):
            xz = world[:, sk.index(ankle)][:, [0, 2]]
            assert float(np.ptp(xz, axis=0).max()) < 0.2, (path.name, ankle)


def test_every_hdm05_take_imports() -> None:
    files = sorted(hdm05("amc").glob("*.amc"))
    assert len(files) == 202, "SOURCE.md lists 202 takes"
    for path in files:
        perf = take(path)
        assert len(perf) > 30 and np.all(np.isfinite(perf.positions)), path.name
        lying = "lieDownFloor" in path.name
        rise = float(np.percentile(col(perf, "head", 1) - col(perf, "torso", 1), 95))
        assert lying or rise > 0.3, path.name


# -- synthetic skeletons: the rotation conventions exactly ---------------------------------------

ARM_ASF = """# a two-bone arm
:version 1.10
:name arm
:units
  mass 1.0
  length {length}
  angle {angle}
:documentation
  free text: begin end dof rx
:root
  order {order}
  axis XYZ
  position 0 0 0
  orientation 0 0 0
:bonedata
  begin
    id 1
    name upper
    direction 1 0 0
    length 2
    axis {upper_axis}
    dof rx
    limits (-180.0 180.0)
  end
  begin
    id 2
    name lower
    direction 0 0 1
    length 1
    axis 0 0 0 XYZ
    dof {lower_dof}
  end
:hierarchy
  begin
    root upper
    upper lower
  end
"""


def arm(
    *,
    order: str = "TX TY TZ RX RY RZ",
    upper_axis: str = "0 0 90 XYZ",
    lower_dof: str = "rz rx",
    length: float = 1.0,
    angle: str = "deg",
) -> AsfSkeleton:
    return parse_asf(
        ARM_ASF.format(
            order=order, upper_axis=upper_axis, lower_dof=lower_dof, length=length, angle=angle
        ),
        "arm.asf",
    )


def amc_lines(text: str) -> list[tuple[int, str]]:
    return list(enumerate(text.splitlines(), start=1))


def positions(sk: AsfSkeleton, body: str) -> np.ndarray:
    from puppetry.importers.asf_amc import parse_amc_lines

    motion = parse_amc_lines(amc_lines(":FULLY-SPECIFIED\n:DEGREES\n" + body), sk, "arm.amc")
    return sk.global_positions(motion.values, degrees=motion.degrees)


def test_euler_fixed_axes() -> None:
    a = np.radians([30.0, 40.0, 50.0])
    xyz = axis_rot("Z", 50) @ axis_rot("Y", 40) @ axis_rot("X", 30)
    zxy = axis_rot("Y", 50) @ axis_rot("X", 40) @ axis_rot("Z", 30)
    assert np.allclose(euler_fixed(a, "XYZ"), xyz)
    assert np.allclose(euler_fixed(a, "ZXY"), zxy)


def test_rest_pose_and_bone_axis() -> None:
    sk = arm()
    assert sk.names == ["root", "upper", "lower"]
    assert np.allclose(sk.rest_positions(), [[0, 0, 0], [2, 0, 0], [2, 0, 1]])
    # upper's axis is Rz(90): its rx turns about C @ x = world +y. 90 degrees take the bone
    # (1, 0, 0) to (0, 0, -1), and the child along with it: (0, 0, 1) -> (1, 0, 0).
    p = positions(sk, "1\nroot 0 0 0 0 0 0\nupper 90\nlower 0 0\n")[0]
    assert np.allclose(p, [[0, 0, 0], [0, 0, -2], [1, 0, -2]])
    # The same angle about a bone whose axis is zero turns about world x: no motion of the
    # bone, which lies on x, but the child turns from +z to -y.
    sk0 = arm(upper_axis="0 0 0 XYZ")
    p = positions(sk0, "1\nroot 0 0 0 0 0 0\nupper 90\nlower 0 0\n")[0]
    assert np.allclose(p, [[0, 0, 0], [2, 0, 0], [2, -1, 0]])


def test_axis_order_is_the_order_of_fixed_axis_rotations() -> None:
    # axis 90 90 0: XYZ -> C = Ry(90) Rx(90), so rx turns about C x = -z; in YXZ order
    # C = Rx(90) Ry(90), C x = +y.
    for order, end in (("XYZ", [0, -2, 0]), ("YXZ", [0, 0, -2])):
        sk = arm(upper_axis=f"90 90 0 {order}")
        assert np.allclose(
            sk.bones[1].c_matrix @ [1, 0, 0], [0, 0, -1] if order == "XYZ" else [0, 1, 0]
        )
        p = positions(sk, "1\nroot 0 0 0 0 0 0\nupper 90\nlower 0 0\n")[0]
        assert np.allclose(p[1], end), order


def test_dof_order_gives_value_order_and_rotation_order() -> None:
    body = "1\nroot 0 0 0 0 0 0\nupper 0\nlower 90 {second}\n"
    # dof "rz rx", values (90, 90): rz first, then rx, about fixed axes: M = Rx @ Rz.
    p = positions(arm(lower_dof="rz rx"), body.format(second=90))[0]
    r_lower = axis_rot("X", 90) @ axis_rot("Z", 90)
    assert np.allclose(p[2], np.array([2, 0, 0]) + r_lower @ [0, 0, 1])
    assert np.allclose(p[2], [2, -1, 0])
    # dof "rx rz", values (90, 90): M = Rz @ Rx.
    p = positions(arm(lower_dof="rx rz"), body.format(second=90))[0]
    assert np.allclose(p[2], [3, 0, 0])
    # The values follow the dof order: "rx rz" with (90, 0) is a pure rx.
    p = positions(arm(lower_dof="rx rz"), body.format(second=0))[0]
    assert np.allclose(p[2], [2, -1, 0])


def test_root_order_translation_and_rotation() -> None:
    # Interleaved root order: values go to the named channels; rotations about fixed axes in
    # the order listed (here Z before X).
    sk = arm(order="RZ TX RX TY TZ RY", upper_axis="0 0 0 XYZ")
    p = positions(sk, "1\nroot 90 1 90 2 3 0\nupper 0\nlower 0 0\n")[0]
    r = axis_rot("X", 90) @ axis_rot("Z", 90)
    t = np.array([1.0, 2.0, 3.0])
    assert np.allclose(p[0], t)
    assert np.allclose(p[1], t + r @ [2, 0, 0])
    assert np.allclose(p[2], t + r @ [2, 0, 0] + r @ [0, 0, 1])


def test_translation_and_length_dofs() -> None:
    text = ARM_ASF.format(
        order="TX TY TZ RX RY RZ",
        upper_axis="0 0 90 XYZ",
        lower_dof="tx l",
        length=1.0,
        angle="deg",
    )
    sk = parse_asf(text, "arm.asf")
    # lower: tx = 0.5 in its axis frame (= upper's world frame here, axis zero), l = +1 length.
    p = positions(sk, "1\nroot 0 0 0 0 0 0\nupper 0\nlower 0.5 1\n")[0]
    assert np.allclose(p[2], [2.5, 0, 2])


def test_units_radians_and_bom(tmp_path: Path) -> None:
    sk = arm(length=0.5, angle="rad", upper_axis=f"0 0 {math.pi / 2} XYZ")
    assert sk.metres_per_unit == pytest.approx(0.0254 / 0.5)
    # Angles in radians: the ASF's unit applies when the AMC names none.
    from puppetry.importers.asf_amc import parse_amc_lines

    m = parse_amc_lines(
        amc_lines(f"1\nroot 0 0 0 0 0 0\nupper {math.pi / 2}\nlower 0 0\n"), sk, "arm.amc"
    )
    assert not m.degrees
    assert np.allclose(sk.global_positions(m.values)[0, 1], [0, 0, -2])
    # A UTF-8 byte order mark and CRLF line ends are accepted in both files.
    asf = tmp_path / "arm.asf"
    asf.write_bytes(
        b"\xef\xbb\xbf"
        + ARM_ASF.format(
            order="TX TY TZ RX RY RZ",
            upper_axis="0 0 90 XYZ",
            lower_dof="rz rx",
            length=1,
            angle="deg",
        )
        .replace("\n", "\r\n")
        .encode()
    )
    amc = tmp_path / "arm.amc"
    amc.write_bytes(
        b"\xef\xbb\xbf:FULLY-SPECIFIED\r\n:DEGREES\r\n1\r\nroot 0 0 0 0 0 0\r\n"
        b"upper 90\r\nlower 0 0\r\n2\r\nroot 0 0 0 0 0 0\r\nupper 0\r\nlower 0 0\r\n"
    )
    sk2 = read_asf(asf)
    m2 = read_amc(amc, sk2)
    assert m2.num_frames == 2 and m2.first_frame == 1 and m2.fully_specified
    assert np.allclose(sk2.global_positions(m2.values)[0, 1], [0, 0, -2])


# -- a synthetic full figure: map, units and placement ------------------------------------------


def figure_asf(length_unit: float = 0.45) -> str:
    """A T-pose figure with the HDM05/CMU bone names, facing +z, its left at +x."""
    bones: list[tuple[str, tuple[float, float, float], float]] = []
    for s, sx in (("l", 1.0), ("r", -1.0)):
        bones += [
            (f"{s}hipjoint", (sx, -1.0, 0.0), 0.1 * math.sqrt(2)),
            (f"{s}femur", (0.0, -1.0, 0.0), 0.4),
            (f"{s}tibia", (0.0, -1.0, 0.0), 0.4),
            (f"{s}foot", (0.0, -0.5, 1.0), 0.1),
            (f"{s}clavicle", (sx, 0.0, 0.0), 0.18),
            (f"{s}humerus", (sx, 0.0, 0.0), 0.28),
            (f"{s}radius", (sx, 0.0, 0.0), 0.17),
            (f"{s}wrist", (sx, 0.0, 0.0), 0.08),
        ]
    bones += [
        ("lowerback", (0.0, 1.0, 0.0), 0.15),
        ("upperback", (0.0, 1.0, 0.0), 0.15),
        ("thorax", (0.0, 1.0, 0.0), 0.15),
        ("lowerneck", (0.0, 1.0, 0.0), 0.1),
        ("upperneck", (0.0, 1.0, 0.0), 0.1),
        ("head", (0.0, 1.0, 0.0), 0.1),
    ]
    units_per_m = length_unit / 0.0254
    out = [":version 1.10", ":units", f"  length {length_unit}", "  angle deg", ":root"]
    out += ["  order TX TY TZ RX RY RZ", "  axis XYZ", "  position 0 0 0", "  orientation 0 0 0"]
    out.append(":bonedata")
    for i, (name, d, length) in enumerate(bones, start=1):
        dof = "" if "hipjoint" in name else "    dof rx ry rz\n"
        out.append(
            f"  begin\n    id {i}\n    name {name}\n    direction {d[0]} {d[1]} {d[2]}\n"
            f"    length {length * units_per_m}\n    axis 0 0 0 XYZ\n{dof}  end"
        )
    out += [
        ":hierarchy",
        "  begin",
        "    root lhipjoint rhipjoint lowerback",
        "    lowerback upperback",
        "    upperback thorax",
        "    thorax lowerneck lclavicle rclavicle",
        "    lowerneck upperneck",
        "    upperneck head",
    ]
    for s in "lr":
        out += [
            f"    {s}hipjoint {s}femur",
            f"    {s}femur {s}tibia",
            f"    {s}tibia {s}foot",
            f"    {s}clavicle {s}humerus",
            f"    {s}humerus {s}radius",
            f"    {s}radius {s}wrist",
        ]
    out.append("  end")
    return "\n".join(out) + "\n"


def figure_amc(frames: int = 3, elbow_deg: float = 0.0) -> str:
    names = [
        "root", "lfemur", "ltibia", "lfoot", "lclavicle", "lhumerus", "lradius", "lwrist",
        "rfemur", "rtibia", "rfoot", "rclavicle", "rhumerus", "rradius", "rwrist",
        "lowerback", "upperback", "thorax", "lowerneck", "upperneck", "head",
    ]  # fmt: skip
    out = ["#!OML:ASF figure.asf", ":FULLY-SPECIFIED", ":DEGREES"]
    for f in range(1, frames + 1):
        out.append(str(f))
        for n in names:
            if n == "root":
                out.append("root 10 20 30 0 0 0")
            elif n == "lradius":
                out.append(f"lradius 0 {elbow_deg} 0")
            else:
                out.append(f"{n} 0 0 0")
    return "\n".join(out) + "\n"


def write_figure(folder: Path, stem: str = "figure", **kw: float) -> tuple[Path, Path]:
    folder.mkdir(parents=True, exist_ok=True)
    asf = folder / f"{stem}.asf"
    asf.write_text(figure_asf())
    amc = folder / f"{stem}_01.amc"
    amc.write_text(figure_amc(**kw))
    return asf, amc


def test_figure_map_units_and_placement(tmp_path: Path) -> None:
    asf, amc = write_figure(tmp_path)
    perf = load_amc(amc, asf, fps=50.0)
    assert len(perf) == 3 and perf.fps == 50.0 and perf.times_s[-1] == pytest.approx(0.04)
    pos = perf.positions[0]
    # Sizes in metres (length 0.45: file value / 0.45 inch); the file's root translation and
    # position on the floor are replaced by the placement: torso at (0, 2.5), floor at -1.
    assert perf.bone_lengths()["left_elbow"] == pytest.approx(0.28, abs=1e-6)
    assert perf.bone_lengths()["right_hand"] == pytest.approx(0.17 + 0.08, abs=1e-6)
    assert perf.bone_lengths()["left_hip"] == pytest.approx(math.hypot(0.1, 0.1 + 0.225), abs=1e-6)
    assert pos[INDEX["torso"]] == pytest.approx([0.0, pos[INDEX["torso"], 1], 2.5])
    lowest_y = -0.1 - 0.8 - 0.1 / math.sqrt(1.25) * 0.5  # toes below the root
    assert pos[INDEX["left_foot"], 1] == pytest.approx(-1.0 + (-0.9 - lowest_y), abs=1e-6)
    # Facing the sensor: the performer's right hand at +x, the left at -x.
    reach = 0.18 + 0.28 + 0.17 + 0.08
    assert pos[INDEX["right_hand"], 0] == pytest.approx(reach, abs=1e-6)
    assert pos[INDEX["left_hand"], 0] == pytest.approx(-reach, abs=1e-6)
    assert pos[INDEX["neck"], 1] - pos[INDEX["torso"], 1] == pytest.approx(0.225, abs=1e-6)
    assert perf.info["scale_m_per_unit"] == f"{0.0254 / 0.45:.6g}"
    # A -90-degree ry of lradius (about world y, its axis being zero) turns the forearm from +x
    # to the front of the figure, +z in the file, -z (towards the sensor) after the placement.
    bent = load_amc(write_figure(tmp_path / "bent", elbow_deg=-90.0)[1], asf)
    hand = bent.positions[0, INDEX["left_hand"]] - bent.positions[0, INDEX["left_elbow"]]
    assert hand == pytest.approx([0.0, 0.0, -0.25], abs=1e-6)


def test_find_asf(tmp_path: Path) -> None:
    # Same folder, one .asf.
    asf, amc = write_figure(tmp_path / "a")
    assert find_asf(amc) == asf
    # ../asf/ (the HDM05 layout), the one whose stem prefixes the AMC's.
    (tmp_path / "b" / "amc").mkdir(parents=True)
    (tmp_path / "b" / "asf").mkdir()
    for stem in ("HDM_bd", "HDM_bk", "HDM_b"):
        (tmp_path / "b" / "asf" / f"{stem}.asf").write_text(figure_asf())
    take_ = tmp_path / "b" / "amc" / "HDM_bd_squat1Reps_001_120.amc"
    take_.write_text(figure_amc())
    assert find_asf(take_) == tmp_path / "b" / "asf" / "HDM_bd.asf"
    assert len(load_amc(take_)) == 3
    other = tmp_path / "b" / "amc" / "xyz.amc"
    other.write_text(figure_amc())
    with pytest.raises(PerformanceImportError, match=r"3 \.asf files in .* give the skeleton"):
        find_asf(other)
    # Nothing anywhere.
    (tmp_path / "c").mkdir()
    lone = tmp_path / "c" / "t.amc"
    lone.write_text(figure_amc())
    with pytest.raises(PerformanceImportError, match=r"t\.amc: no \.asf skeleton found in"):
        load_amc(lone)


# -- errors ---------------------------------------------------------------------------------------


def one_line_error(exc: pytest.ExceptionInfo[PerformanceImportError], where: str) -> str:
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith(where), msg
    return msg


def test_amc_errors_name_file_and_line(tmp_path: Path) -> None:
    asf, _ = write_figure(tmp_path)
    good = figure_amc(frames=2).splitlines()

    def amc_with(lines: list[str]) -> Path:
        p = tmp_path / "bad.amc"
        p.write_text("\n".join(lines) + "\n")
        return p

    def error(lines: list[str], max_frames: int = 1000) -> str:
        with pytest.raises(PerformanceImportError) as e:
            load_amc(amc_with(lines), asf, max_frames=max_frames)
        return one_line_error(e, p)

    at = {line: i + 1 for i, line in reversed(list(enumerate(good)))}
    p = str(tmp_path / "bad.amc")
    # A bone the skeleton does not have.
    bad = [*good[:5], "ltail 1 2 3", *good[5:]]
    assert error(bad) == f"{p}:6: bone 'ltail' is not in the skeleton figure.asf"
    # Wrong number of values.
    bad = [line.replace("lhumerus 0 0 0", "lhumerus 0 0") for line in good]
    assert error(bad) == (
        f"{p}:{at['lhumerus 0 0 0']}: bone 'lhumerus' has 3 dof (rx ry rz) in figure.asf, but "
        "2 values are given"
    )
    bad = [*good[:5], "lhipjoint 3", *good[5:]]
    assert "bone 'lhipjoint' has no dof in figure.asf, but 1 values" in error(bad)
    # Non-finite or non-numeric values.
    for word in ("nan", "inf", "-Infinity", "1e999", "x"):
        bad = [line.replace("lhumerus 0 0 0", f"lhumerus 0 {word} 0") for line in good]
        assert error(bad) == (
            f"{p}:{at['lhumerus 0 0 0']}: value 2 of bone 'lhumerus' ({word!r}) is not a finite "
            "number"
        )
    # Frame structure.
    bad = [line if line != "2" else "4" for line in good]
    assert error(bad) == f"{p}:{good.index('2') + 1}: frame number 4 after frame 1 (expected 2)"
    bad = [line for i, line in enumerate(good) if i != good.index("lhumerus 0 0 0")]
    assert error(bad) == f"{p}:4: frame 1 lacks bone(s) lhumerus (the file is :FULLY-SPECIFIED)"
    bad = [line for i, line in enumerate(good) if i != 3]  # the first frame number
    assert error(bad) == f"{p}:4: values of bone 'root' before the first frame number"
    bad = [*good[:6], good[5], *good[6:]]
    assert error(bad) == f"{p}:7: bone {good[5].split()[0]!r} given twice in frame 1"
    assert error(good[:3]) == f"{p}: no frames in the AMC file"
    # Bounds: frames, line length.
    assert (
        error(good, max_frames=1)
        == f"{p}:{good.index('2') + 1}: more than 1 frames (the limit of one file)"
    )
    bad = [*good[:4], "root " + "0 " * 3000, *good[5:]]
    assert error(bad) == f"{p}:5: line longer than 4096 characters"
    # Absurd sizes after conversion: the limits every importer applies.
    bad = [line.replace("root 10 20 30", "root 1e300 20 30") for line in good]
    assert error(bad) == (
        f"{p}: frame 1: a translation of 5.64444e+298 m, beyond MAX_POSITION_M = 1000 m "
        "(wrong units?)"
    )
    with pytest.raises(PerformanceImportError, match="MAX_FPS"):
        load_amc(amc_with(good), asf, fps=1e6)
    # Files.
    with pytest.raises(PerformanceImportError) as e:
        load_amc(tmp_path / "none.amc", asf)
    one_line_error(e, f"{tmp_path / 'none.amc'}: no such AMC file")
    with pytest.raises(PerformanceImportError) as e:
        load_amc(amc_with(good), tmp_path / "none.asf")
    one_line_error(e, f"{tmp_path / 'none.asf'}: no such ASF file")
    with pytest.raises(ValueError, match="fps must be positive"):
        load_amc(amc_with(good), asf, fps=0.0)


def test_asf_errors_name_file_and_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    good = figure_asf().splitlines()

    def error(lines: list[str]) -> str:
        with pytest.raises(PerformanceImportError) as e:
            parse_asf("\n".join(lines) + "\n", "f.asf")
        msg = str(e.value)
        assert "\n" not in msg
        return msg

    def line_of(text: str) -> int:
        return next(i for i, line in enumerate(good, start=1) if text in line)

    bad = [line.replace("dof rx ry rz", "dof rx rq rz", 1) for line in good]
    assert (
        error(bad)
        == f"f.asf:{line_of('dof rx ry rz')}: unknown dof 'rq'; expected rx ry rz tx ty tz l"
    )
    bad = [line.replace("length 0.45", "length -1") for line in good]
    assert (
        error(bad)
        == f"f.asf:{line_of('length 0.45')}: the length multiplier must be positive, got -1"
    )
    bad = [line.replace("angle deg", "angle grad") for line in good]
    assert (
        error(bad) == f"f.asf:{line_of('angle deg')}: angle unit must be deg or rad, found 'grad'"
    )
    bad = [line.replace("upperback thorax", "upperback thorax tail") for line in good]
    assert error(bad) == (
        f"f.asf:{line_of('upperback thorax')}: hierarchy names bone 'tail', which :bonedata does "
        "not define"
    )
    bad = [line for line in good if line.strip() != "upperneck head"]
    assert re.fullmatch(
        r"f\.asf:\d+: bone 'head' \(line \d+\) is not connected to the root in :hierarchy",
        error(bad),
    )
    bad = [line.replace("    root lhipjoint", "    lowerback lhipjoint") for line in good]
    assert "is not connected to the root" in error(bad)
    bad = [line.replace("direction 0.0 1.0 0.0", "direction 0.0 nan 0.0", 1) for line in good]
    assert (
        error(bad)
        == f"f.asf:{line_of('direction 0.0 1.0 0.0')}: a direction value is not finite ('nan')"
    )
    bad = [line.replace("name lfemur", "name lhipjoint") for line in good]
    assert error(bad).endswith("duplicate bone name 'lhipjoint'")
    assert error([line for line in good if not line.startswith(":hierarchy")]).endswith(
        "not an ASF file: no :hierarchy section"
    )
    # Size bound.
    big = tmp_path / "big.asf"
    big.write_text(figure_asf())
    monkeypatch.setattr("puppetry.importers.asf_amc.MAX_ASF_BYTES", 100)
    with pytest.raises(PerformanceImportError, match=r"big\.asf: ASF file of \d+ bytes is larger"):
        read_asf(big)


# -- CLI ------------------------------------------------------------------------------------------


cli = import_cli


def test_cli_imports_amc_and_puppet_info_reads_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from protocol.recording import RecordingReader
    from services.cli.main import main

    src = takes("bd", "squat1Reps")[0]
    n = frame_lines(src)
    out = tmp_path / "rec" / "squat.mcap"
    assert cli(["import", str(src), "-o", str(out), "--performer", "3"]) == 0  # .asf found
    line = capsys.readouterr().out.strip()
    assert f"imported {n} frames" in line and "120 Hz" in line and "(amc)" in line
    assert main(["info", str(out)]) == 0
    info = capsys.readouterr().out
    assert re.search(rf"^Messages:\s+{n}$", info, re.MULTILINE), info
    assert re.search(rf"^\s+capture\.skeleton\s+skeleton\s+{n}\s+120\.00$", info, re.MULTILINE), (
        info
    )
    with RecordingReader(out) as r:
        assert r.metadata["source"] == f"amc:{src.name}"
        assert r.metadata["import_joint_map"] == "acclaim"
        assert Path(r.metadata["import_asf"]).name == "HDM_bd.asf"
        frames = [fr for topic, _, fr in r.frames() if topic == "capture.skeleton"]
    assert len(frames) == n and frames[0].performer == 3
    # Explicit skeleton, another capture rate, resampled.
    out2 = tmp_path / "squat30.mcap"
    asf = hdm05("asf", "HDM_bd.asf")
    argv = ["import", str(src), "--asf", str(asf), "--fps", "60", "--rate", "30", "-o", str(out2)]
    assert cli(argv) == 0
    m = math.floor((n - 1) / 60 * 30 + 1e-6) + 1
    assert f"imported {m} frames" in capsys.readouterr().out
    with RecordingReader(out2) as r:
        assert r.metadata["import_amc_fps"] == "60" and r.metadata["import_resampled_hz"] == "30"


def test_cli_amc_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    asf, amc = write_figure(tmp_path)
    out = tmp_path / "o.mcap"

    def err(argv: list[str]) -> str:
        assert cli(["import", *argv, "-o", str(out)]) == 2
        text = capsys.readouterr().err
        assert text.startswith("puppet import: error: ") and text.count("\n") == 1, text
        assert "Traceback" not in text and not out.exists()
        return text

    assert "none.asf: no such ASF file" in err([str(amc), "--asf", str(tmp_path / "none.asf")])
    bad = tmp_path / "bad.amc"
    bad.write_text(figure_amc().replace("lhumerus 0 0 0", "lhumerus 0 0"))
    assert "bad.amc:" in err([str(bad), "--asf", str(asf)]) and "2 values are given" in err(
        [str(bad)]
    )
    assert "--fps must be positive" in err([str(amc), "--fps", "0"])
    bvh = tmp_path / "x.bvh"
    bvh.write_text("HIERARCHY\n")
    assert "--asf and --fps apply to .amc files" in err([str(bvh), "--fps", "30"])
    lone = tmp_path / "alone" / "t.amc"
    lone.parent.mkdir()
    lone.write_text(figure_amc())
    assert "no .asf skeleton found" in err([str(lone)])
