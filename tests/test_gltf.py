"""The Fox from glTF, glTF export round trips, the TOML sidecar and DOF fitting."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pygltflib
import pytest

from puppetry.creatures.fox import SIDECAR, find_fox_glb, load_fox, reproduction_error
from puppetry.human import JOINTS, MIRROR
from puppetry.rig.gltf import fit_dof_values, load_animations, load_gltf, save_creature_glb
from puppetry.rig.model import Clip, Creature, Dof, Mesh, Rig, trs_matrix
from puppetry.rig.rom import generate_rom
from puppetry.rig.sidecar import SidecarError, load_creature, read_sidecar, save_creature

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="module")
def fox_glb() -> Path:
    path = DATA / "fox" / "Fox.glb"
    if not path.is_file():
        pytest.fail(f"shared test data missing: {path} (expected at <repo>/../shared/data)")
    return path


@pytest.fixture(scope="module")
def fox(fox_glb: Path) -> Creature:
    return load_fox(fox_glb.parent)


def _poses(c: Creature, n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(c.lower(), c.upper(), size=(n, c.num_dofs))


# -- the Fox glTF --------------------------------------------------------------------------------


def test_fox_loads(fox_glb: Path) -> None:
    rig, mesh, anims = load_gltf(fox_glb)
    assert rig.num_joints == 24
    assert mesh.num_vertices == 1728 and mesh.triangles.shape == (576, 3)
    assert all(p < j for j, p in enumerate(rig.parents))
    assert rig.joint_names[:3] == ["_rootJoint", "b_Root_00", "b_Hip_01"]
    assert rig.parents[rig.index("b_Head_05")] == rig.index("b_Neck_04")
    assert {"Survey", "Walk", "Run"} <= set(anims)
    walk = anims["Walk"]
    assert walk.fps == 24.0 and walk.num_frames == 18 and walk.local.shape == (18, 24, 4, 4)
    assert abs(anims["Run"].times[-1] - 28 / 24) < 1e-9  # 1.158 s of keys, on the 24 fps grid
    # the bind pose: rest globals times IBMs are (float32) identities
    rest = Creature("fox", rig, mesh, []).skin(np.zeros(0))
    np.testing.assert_allclose(rest, mesh.vertices, atol=1e-4)


def test_fox_creature(fox: Creature) -> None:
    assert fox.name == "fox" and fox.ground_contact
    assert 15 <= fox.num_dofs <= 30
    joints = set(fox.rig.joint_names)
    for d in fox.dofs:
        assert d.joint in joints and d.tag in JOINTS
        if d.symmetric is not None:
            partner = fox.dofs[fox.dof_index(d.symmetric)]
            assert partner.symmetric == d.name
            assert partner.tag == MIRROR[d.tag] != d.tag  # a left/right pair
    tagged = {d.tag for d in fox.dofs}
    assert {
        "torso",
        "neck",
        "head",
        "left_hip",
        "right_hip",
        "left_shoulder",
        "right_shoulder",
    } <= tagged
    # metres: about 1.55 m nose to tail
    assert 1.4 < np.ptp(fox.mesh.vertices[:, 2]) < 1.7
    assert [c.name for c in fox.cycles] == ["walk", "run"]
    walk = fox.clip("walk")
    assert walk.num_frames == 17 and walk.fps == 24.0
    assert walk.mask is not None
    on = {fox.dof_names[i] for i in np.nonzero(walk.mask)[0]}
    assert {"l_hip_swing", "r_knee_bend", "tail1_pitch"} <= on and "head_pitch" not in on
    rom = fox.rom
    assert rom is not None
    expected = generate_rom(fox.dofs, fps=30.0, seconds_per_group=2.0)
    np.testing.assert_array_equal(rom.values, expected.values)


def test_fox_ranges_cover_its_animations(fox: Creature, fox_glb: Path) -> None:
    side = read_sidecar(SIDECAR)
    for name, anim in load_animations(fox_glb).items():
        local = anim.local.copy()
        local[..., :3, 3] *= side.scale
        vals = fit_dof_values(fox.rig, fox.dofs, local)
        assert np.all(vals >= fox.lower() - 1e-9), name
        assert np.all(vals <= fox.upper() + 1e-9), name


def test_fox_walk_reproduced_through_dofs(fox: Creature, fox_glb: Path) -> None:
    err = reproduction_error(fox, "walk", fox_glb.parent)
    # 1.55 m fox: within 2 cm everywhere (the worst is the tail tip, which also follows the
    # hip's small roll/yaw that no DOF carries), a few mm on average
    assert err["max_m"] < 0.02 and err["mean_m"] < 0.005
    run = reproduction_error(fox, "run", fox_glb.parent)
    assert run["max_m"] < 0.08 and run["mean_m"] < 0.01


def test_fox_missing_data_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="Fox.glb not found"):
        find_fox_glb(tmp_path)
    with pytest.raises(FileNotFoundError, match="data_dir"):
        load_fox(tmp_path / "nowhere")


# -- glTF export round trips ---------------------------------------------------------------


def test_glb_round_trip(fox: Creature, tmp_path: Path) -> None:
    path = save_creature_glb(fox, tmp_path / "fox.glb")
    rig, mesh, anims = load_gltf(path)
    assert rig.joint_names == fox.rig.joint_names
    np.testing.assert_array_equal(rig.parents, fox.rig.parents)
    np.testing.assert_allclose(
        rig.rest_global()[:, :3, 3], fox.rig.rest_global()[:, :3, 3], atol=1e-5
    )
    np.testing.assert_array_equal(mesh.triangles, fox.mesh.triangles)
    np.testing.assert_allclose(mesh.weights, fox.mesh.weights, atol=1e-6)
    back = Creature(fox.name, rig, mesh, fox.dofs)
    poses = np.concatenate([fox.rest_values()[None], _poses(fox, 4)])
    np.testing.assert_allclose(back.skin(poses), fox.skin(poses), atol=1e-5)
    for clip in fox.clips:
        a = anims[clip.name]
        assert a.fps == clip.fps and a.num_frames == clip.num_frames
        np.testing.assert_allclose(a.local, fox.local_transforms(clip.values), atol=1e-5)


def test_glb_is_valid_for_other_readers(fox: Creature, tmp_path: Path) -> None:
    path = save_creature_glb(fox, tmp_path / "fox.glb", clips=[fox.clip("walk")])
    data = path.read_bytes()
    magic, version, length = struct.unpack_from("<III", data)
    assert (magic, version, length) == (0x46546C67, 2, len(data))
    jlen, jtype = struct.unpack_from("<II", data, 12)
    assert jtype == 0x4E4F534A and jlen % 4 == 0
    doc = json.loads(data[20 : 20 + jlen])
    for acc in doc["accessors"]:
        view = doc["bufferViews"][acc["bufferView"]]
        assert view["byteOffset"] % 4 == 0
    prim = doc["meshes"][0]["primitives"][0]
    assert {"POSITION", "NORMAL", "JOINTS_0", "WEIGHTS_0"} <= set(prim["attributes"])
    assert "min" in doc["accessors"][prim["attributes"]["POSITION"]]
    # an independent reader (pygltflib) sees the same structure
    g = pygltflib.GLTF2().load(str(path))
    assert len(g.skins[0].joints) == 24 and g.skins[0].inverseBindMatrices is not None
    assert [a.name for a in g.animations] == ["walk"]
    assert len(g.binary_blob()) == g.buffers[0].byteLength


def test_colors_survive_the_round_trip(tmp_path: Path) -> None:
    c = _tiny_creature()
    c.mesh.colors = np.random.default_rng(0).random((c.mesh.num_vertices, 4))
    _, mesh, _ = load_gltf(save_creature_glb(c, tmp_path / "c.glb"))
    assert mesh.colors is not None
    np.testing.assert_allclose(mesh.colors, c.mesh.colors, atol=1e-6)


# -- sidecar round trips ---------------------------------------------------------------------


def _assert_same_creature(a: Creature, b: Creature, tol: float = 1e-6) -> None:
    assert a.name == b.name and a.ground_contact == b.ground_contact
    assert a.dofs == b.dofs
    assert sorted(c.name for c in a.clips) == sorted(c.name for c in b.clips)
    for ca in a.clips:
        cb = b.clip(ca.name)
        assert (ca.role, ca.fps, ca.values.shape) == (cb.role, cb.fps, cb.values.shape)
        np.testing.assert_allclose(cb.values, ca.values, atol=tol)
        if ca.mask is None:
            assert cb.mask is None
        else:
            assert cb.mask is not None
            np.testing.assert_array_equal(cb.mask, ca.mask)


def test_save_creature_round_trip(fox: Creature, tmp_path: Path) -> None:
    glb, side = save_creature(fox, tmp_path / "fox.glb")
    assert side == tmp_path / "fox.toml"
    back = load_creature(glb)
    _assert_same_creature(fox, back, tol=1e-12)  # stored DOF values: exact
    np.testing.assert_allclose(back.skin(_poses(fox, 3)), fox.skin(_poses(fox, 3)), atol=1e-5)


def test_save_creature_round_trip_by_fitting(fox: Creature, tmp_path: Path) -> None:
    """Without stored values every clip is refitted from its glTF animation."""
    glb, _ = save_creature(fox, tmp_path / "fox.glb", include_dof_values=False)
    data = glb.read_bytes()
    doc = json.loads(data[20 : 20 + struct.unpack_from("<I", data, 12)[0]])
    assert all("extras" not in a for a in doc["animations"])
    _assert_same_creature(fox, load_creature(glb), tol=1e-6)


def test_edited_animation_is_refitted_not_trusted(tmp_path: Path) -> None:
    c = _tiny_creature()
    glb, _ = save_creature(c, tmp_path / "c.glb")
    data = bytearray(glb.read_bytes())
    jlen = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20 : 20 + jlen])
    # pretend a DCC tool changed the animation but kept stale extras
    doc["animations"][0]["extras"]["puppetry"]["dof_values"][1][0] += 0.5
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    rest = data[20 + jlen :]
    out = struct.pack("<III", 0x46546C67, 2, 12 + 8 + len(js) + len(rest))
    glb.write_bytes(out + struct.pack("<II", len(js), 0x4E4F534A) + js + rest)
    back = load_creature(glb)
    np.testing.assert_allclose(back.clip("wave").values, c.clip("wave").values, atol=1e-6)


def _tiny_creature() -> Creature:
    """Three joints; the middle one has three non-orthogonal rotation DOFs and a translation."""
    rest = trs_matrix(
        np.array([[0, 0, 0], [0, 1, 0], [0, 1, 0.2]]),
        np.array([[0, 0, 0, 1], [0.2, 0, 0, 0.98], [0, 0.1, 0, 0.995]]),
        np.ones((3, 3)),
    )
    rig0 = Rig(["root", "mid", "tip"], np.array([-1, 0, 1]), rest, np.tile(np.eye(4), (3, 1, 1)))
    rig = Rig(rig0.joint_names, rig0.parents, rest, np.linalg.inv(rig0.rest_global()))
    rng = np.random.default_rng(0)
    verts = rng.normal(size=(30, 3))
    mesh = Mesh(
        verts, rng.integers(0, 30, (20, 3)), rng.integers(0, 3, (30, 4)), np.full((30, 4), 0.25)
    )
    dofs = [
        Dof("a", "mid", "rot", (1.0, 0.0, 0.0), -1.2, 1.2, 0.1, "torso", None),
        Dof("b", "mid", "rot", (0.3, 1.0, 0.0), -1.2, 1.2, 0.0, "neck", None),
        Dof("s", "mid", "trans", (0.0, 2.0, 0.0), -0.5, 0.5, 0.0, "torso", None),
        Dof("c", "mid", "rot", (0.0, 0.4, 1.0), -1.2, 1.2, -0.2, "head", None),
        Dof("l", "tip", "rot", (0.0, 0.0, 1.0), -1.0, 1.0, 0.0, "left_hip", "r"),
        Dof("r", "root", "rot", (0.0, 0.0, 1.0), -1.0, 1.0, 0.0, "right_hip", "l"),
    ]
    t = np.linspace(0, 2 * np.pi, 40, endpoint=False)[:, None]
    wave = np.array([d.rest for d in dofs]) + 0.9 * np.sin(t + np.arange(6)) * 0.9
    rom = generate_rom(dofs, fps=10.0, seconds_per_group=1.0)
    mask = np.array([1.0, 1.0, 0.0, 0.5, 1.0, 0.0])
    c = Creature(
        "tiny",
        rig,
        mesh,
        dofs,
        [rom, Clip("wave", "cycle", 20.0, wave, mask)],
        ground_contact=False,
    )
    return c


def test_fit_general_axes_recovers_values() -> None:
    """Non-orthogonal axes, a translation between rotations: the fit recovers the values."""
    c = _tiny_creature()
    vals = c.clip("wave").values
    fitted = fit_dof_values(c.rig, c.dofs, c.local_transforms(vals))
    np.testing.assert_allclose(fitted, vals, atol=1e-9)
    # three orthogonal axes = an Euler decomposition, angles well inside +-pi/2 for the middle
    rig = c.rig
    euler = [Dof(n, "mid", "rot", ax, -3, 3, 0.0) for n, ax in zip("xyz", np.eye(3).tolist())]
    v = np.random.default_rng(1).uniform(-1.4, 1.4, size=(50, 3))
    local = Creature("e", rig, c.mesh, euler).local_transforms(v)
    np.testing.assert_allclose(fit_dof_values(rig, euler, local), v, atol=1e-9)


def test_tiny_creature_round_trips_with_fractional_mask(tmp_path: Path) -> None:
    c = _tiny_creature()
    for include in (True, False):
        glb, side = save_creature(c, tmp_path / f"t{include}.glb", include_dof_values=include)
        assert "mask = { " in side.read_text()
        _assert_same_creature(c, load_creature(glb), tol=1e-6)


# -- sidecar validation -----------------------------------------------------------------------

BASE = """name = "fox"
[[dof]]
name = "neck_pitch"
joint = "b_Neck_04"
kind = "rot"
axis = [0.0, 0.0, 1.0]
lower = -0.5
upper = 0.5
tag = "neck"
[[dof]]
name = "l"
joint = "b_LeftLeg01_015"
kind = "rot"
axis = [0.0, 0.0, 1.0]
lower = -0.5
upper = 0.5
tag = "left_hip"
symmetric = "r"
[[dof]]
name = "r"
joint = "b_RightLeg01_019"
kind = "rot"
axis = [0.0, 0.0, 1.0]
lower = -0.5
upper = 0.5
tag = "right_hip"
symmetric = "l"
[[cycle]]
name = "walk"
animation = "Walk"
mask = ["l", "r"]
"""


def _sidecar(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (
            lambda s: s.replace('name = "fox"', 'name = "fox"\ncolour = "red"'),
            "'colour': unknown key",
        ),
        (
            lambda s: s.replace('tag = "neck"', 'tag = "neck"\nlimit = 3'),
            "'neck_pitch' key 'limit': unknown key",
        ),
        (
            lambda s: s.replace('tag = "neck"', 'tag = "tail"'),
            "key 'tag': 'tail' is not a human joint",
        ),
        (
            lambda s: s.replace(
                'lower = -0.5\nupper = 0.5\ntag = "neck"', 'lower = 0.6\nupper = 0.5\ntag = "neck"'
            ),
            "key 'lower': lower 0.6 > upper 0.5",
        ),
        (
            lambda s: s.replace('symmetric = "r"', 'symmetric = "x"'),
            "'l' key 'symmetric': partner DOF 'x' does not exist",
        ),
        (lambda s: s.replace('symmetric = "l"\n', ""), "'l' key 'symmetric': not mutual"),
        (lambda s: s.replace('kind = "rot"', 'kind = "twist"', 1), "key 'kind'"),
        (
            lambda s: s.replace('mask = ["l", "r"]', 'mask = ["l", "tail"]'),
            "'walk' key 'mask': unknown DOF 'tail'",
        ),
        (lambda s: s.replace("axis = [0.0, 0.0, 1.0]", "axis = [0.0, 1.0]", 1), "key 'axis'"),
        (
            lambda s: s + '[rom]\nsource = "generate"\nanimation = "Walk"\n',
            r"\[rom\]: needs exactly one",
        ),
        (
            lambda s: s + '[rom]\nsource = "generate"\nlength = 2\n',
            r"\[rom\] key 'length': unknown key",
        ),
        (
            lambda s: s.replace("[[cycle]]\nname", "[[cycle]]\nloop = true\nname"),
            "'walk' key 'loop': unknown key",
        ),
        (lambda s: s + "= broken", "not valid TOML"),
    ],
)
def test_sidecar_errors_name_file_and_key(tmp_path: Path, fox_glb: Path, edit, match: str) -> None:  # type: ignore[no-untyped-def]
    path = _sidecar(tmp_path, edit(BASE))
    with pytest.raises(SidecarError, match=match) as info:
        load_creature(fox_glb, path)
    assert str(path) in str(info.value)


def test_sidecar_errors_needing_the_glb(tmp_path: Path, fox_glb: Path) -> None:
    ok = load_creature(fox_glb, _sidecar(tmp_path, BASE))
    assert ok.dof_names == ["neck_pitch", "l", "r"] and ok.clip("walk").num_frames == 18
    bad_joint = BASE.replace('joint = "b_Neck_04"', 'joint = "b_Nek"')
    with pytest.raises(SidecarError, match="'neck_pitch' key 'joint': no joint 'b_Nek' in Fox.glb"):
        load_creature(fox_glb, _sidecar(tmp_path, bad_joint))
    bad_anim = BASE.replace('animation = "Walk"', 'animation = "Trot"')
    with pytest.raises(
        SidecarError, match="key 'animation': no animation 'Trot' .*Survey, Walk, Run"
    ):
        load_creature(fox_glb, _sidecar(tmp_path, bad_anim))
    bad_frames = BASE.replace('mask = ["l", "r"]', 'mask = "all"\nframes = [0, 99]')
    with pytest.raises(SidecarError, match="key 'frames'"):
        load_creature(fox_glb, _sidecar(tmp_path, bad_frames))
