"""The four generated creatures: rig contract, tags, symmetry, mesh (rigid parts, silhouette),
clips, gaits, sheet, CLI."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from puppetry.creatures import GENERATED, list_creatures, load_creature
from puppetry.creatures.builder import MIRROR_X, mirror_name
from puppetry.creatures.dinosaur import TAIL_YAWS as DINO_TAIL_YAWS
from puppetry.creatures.mammoth import WALK_TOUCHDOWN
from puppetry.creatures.shark import TAIL_DOFS as SHARK_TAIL_DOFS
from puppetry.creatures.spider import TETRAPOD_A, TETRAPOD_B
from puppetry.human import JOINTS, MIRROR
from puppetry.rig.model import Creature, Mesh, skin_vertices


@pytest.fixture(scope="module", params=GENERATED)
def creature(request: pytest.FixtureRequest) -> Creature:
    return load_creature(request.param)


def _series(c: Creature, clip: str, dofs: list[str] | tuple[str, ...]) -> np.ndarray:
    v = c.clip(clip).values
    return np.stack([v[:, c.dof_index(n)] for n in dofs], axis=1)


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.corrcoef(a, b)[0, 1])


def _fundamental_phase(x: np.ndarray) -> float:
    """Phase (cycles, in [0, 1)) of the first Fourier harmonic of one period of samples."""
    k = np.arange(len(x)) / len(x)
    z = np.sum((x - x.mean()) * np.exp(-2j * np.pi * k))
    return float((-np.angle(z) / (2 * np.pi)) % 1.0)


# -- registry ---------------------------------------------------------------------------------


def test_registry_lists_the_four_and_fox() -> None:
    assert list_creatures() == ["dinosaur", "mammoth", "shark", "spider", "fox"]
    with pytest.raises(KeyError, match="mammoth"):
        load_creature("unicorn")


def test_load_returns_independent_copies() -> None:
    a = load_creature("spider")
    a.dofs[0].upper = 99.0
    a.clips[0].values[:] = 0.0
    b = load_creature("spider")
    assert b.dofs[0].upper != 99.0
    assert np.abs(b.clips[0].values).max() > 0.0


def test_build_is_deterministic() -> None:
    from puppetry.creatures import mammoth

    a, b = mammoth.build(), mammoth.build()
    assert np.array_equal(a.mesh.vertices, b.mesh.vertices)
    assert np.array_equal(a.mesh.weights, b.mesh.weights)
    assert all(np.array_equal(x.values, y.values) for x, y in zip(a.clips, b.clips))


# -- per creature: DOFs ----------------------------------------------------------------------------


def test_dof_count_and_tags(creature: Creature) -> None:
    assert 15 <= creature.num_dofs <= 30
    assert len(set(creature.dof_names)) == creature.num_dofs
    for d in creature.dofs:
        assert d.tag in JOINTS, d.name
        assert d.lower < d.upper
        assert d.lower <= d.rest <= d.upper


def test_symmetric_pairs_mutual_and_mirrored(creature: Creature) -> None:
    pairs = [d for d in creature.dofs if d.symmetric is not None]
    assert pairs, "every creature here has left/right DOFs"
    rest = creature.rest_values()
    rest_pos = creature.joint_positions(rest)
    for d in pairs:
        other = creature.dofs[creature.dof_index(d.symmetric)]  # type: ignore[arg-type]
        assert other.symmetric == d.name
        assert other.name == mirror_name(d.name)
        assert other.tag == MIRROR[d.tag]
        assert (other.lower, other.upper, other.rest) == (d.lower, d.upper, d.rest)
        # The partner's joint is the mirror image of this one's.
        pj, qj = creature.rig.index(d.joint), creature.rig.index(other.joint)
        assert np.allclose(MIRROR_X @ rest_pos[pj], rest_pos[qj], atol=1e-9)
        # Equal values on both give mirror-image poses (the whole skeleton).
        for value in (d.lower, d.upper):
            v = rest.copy()
            v[creature.dof_index(d.name)] = value
            v[creature.dof_index(other.name)] = value
            pos = creature.joint_positions(v)
            mirrored = pos @ MIRROR_X.T
            for j, name in enumerate(creature.rig.joint_names):
                k = creature.rig.index(mirror_name(name))
                assert np.allclose(mirrored[j], pos[k], atol=1e-9), (d.name, name)


# -- per creature: mesh --------------------------------------------------------------------------


def test_mesh_weights(creature: Creature) -> None:
    m = creature.mesh
    assert 2000 <= m.num_vertices <= 10000
    assert m.joints.shape == (m.num_vertices, 4) and m.weights.shape == (m.num_vertices, 4)
    assert np.all(m.weights >= 0.0)
    assert np.allclose(m.weights.sum(axis=1), 1.0)
    assert m.joints.min() >= 0 and m.joints.max() < creature.rig.num_joints
    assert m.triangles.min() >= 0 and m.triangles.max() < m.num_vertices
    assert m.colors is not None and m.colors.shape == (m.num_vertices, 3)
    # Smooth skinning: some vertices really blend several joints.
    assert np.mean((m.weights > 0.05).sum(axis=1) >= 2) > 0.05


def test_rest_pose_skinning_reproduces_bind_mesh(creature: Creature) -> None:
    skinned = creature.skin(creature.rest_values())
    assert np.allclose(skinned, creature.mesh.vertices, atol=1e-9)


def test_every_dof_moves_the_mesh(creature: Creature) -> None:
    rest = creature.rest_values()
    base = creature.skin(rest)
    for i, d in enumerate(creature.dofs):
        v = rest.copy()
        v[i] = d.upper
        assert np.abs(creature.skin(v) - base).max() > 1e-3, d.name


def test_ground_contact_feet_on_ground(creature: Creature) -> None:
    lowest = creature.mesh.vertices[:, 1].min()
    if creature.ground_contact:
        assert abs(lowest) < 0.03
    else:
        assert lowest > 0.3  # the shark swims clear of the floor


#: Bone-hard parts each generated creature must have, as substrings of vertex-group names.
HARD_PARTS = {
    "mammoth": ("tusk", "nail"),
    "dinosaur": ("claw", "tooth"),
    "shark": ("tooth",),
    "spider": ("fang", "claw"),
}
#: Vertex groups with these in their name are bone, horn or keratin: they must be rigid.
HARD_WORDS = ("tusk", "horn", "claw", "nail", "fang", "tooth")


def test_vertex_groups_partition_the_mesh(creature: Creature) -> None:
    m = creature.mesh
    assert m.groups, "generated creatures name their body parts"
    idx = np.concatenate([g.indices for g in m.groups])
    assert np.array_equal(np.sort(idx), np.arange(m.num_vertices))
    assert len({g.name for g in m.groups}) == len(m.groups)


def test_hard_parts_exist_and_are_rigid(creature: Creature) -> None:
    m = creature.mesh
    names = [g.name for g in m.groups]
    for word in HARD_PARTS[creature.name]:
        found = [n for n in names if word in n]
        assert found, (creature.name, word)
        # Both sides where the part is paired.
        lefts = [n for n in found if "left" in n.split("_")]
        assert all(mirror_name(n) in names for n in lefts), found
    for g in m.groups:
        if any(w in g.name for w in HARD_WORDS):
            assert g.rigid, g.name
    for g in m.rigid_groups:
        # Skinned 100 % to the one joint.
        assert np.all(m.joints[g.indices, 0] == g.joint), g.name
        assert np.all(m.weights[g.indices, 0] == 1.0), g.name
        assert np.all(m.weights[g.indices, 1:] == 0.0), g.name


def test_rigid_parts_keep_their_shape_in_every_rom_pose(creature: Creature) -> None:
    """Pairwise distances within each rigid group are preserved (1e-6 relative) at every
    frame of the ROM clip and of every cycle, under FK + linear blend skinning."""
    from scipy.spatial.distance import pdist

    m = creature.mesh
    assert m.rigid_groups
    rom = creature.rom
    assert rom is not None
    frames = np.concatenate([rom.values] + [c.values for c in creature.cycles])
    # Skin just the rigid vertices (the same FK + skinning code, a smaller mesh).
    sel = np.concatenate([g.indices for g in m.rigid_groups])
    sub = Mesh(m.vertices[sel], np.zeros((0, 3), dtype=np.int64), m.joints[sel], m.weights[sel])
    posed = skin_vertices(sub, creature.global_transforms(frames) @ creature.rig.inverse_bind)
    start = 0
    for g in m.rigid_groups:
        k = len(g.indices)
        d0 = pdist(m.vertices[g.indices])
        scale = float(d0.max())
        assert scale > 0.0, g.name
        worst = max(
            float(np.abs(pdist(posed[f, start : start + k]) - d0).max()) for f in range(len(frames))
        )
        assert worst / scale < 1e-6, (g.name, worst / scale)
        start += k


def test_mammoth_silhouette() -> None:
    """Readable mammoth: big ears, a trunk that tapers, tusks curving as one rigid piece."""
    c = load_creature("mammoth")
    m = c.mesh
    ear = m.vertices[m.group("left_ear_flap").indices]
    ext = np.ptp(ear, axis=0)
    assert ext[1] > 0.9 and ext[2] > 0.6  # about a metre tall, far wider than before (0.4 m)
    # Trunk: cross-section radius falls steadily from base to tip.
    trunk = m.vertices[m.group("trunk").indices]
    base, mid, tip = (
        c.rig.rest_global()[c.rig.index(j), :3, 3] for j in ("trunk_base", "trunk_mid", "trunk_tip")
    )

    def girth(center: np.ndarray) -> float:
        near = trunk[np.abs(trunk[:, 1] - center[1]) < 0.05]
        return float(np.ptp(near[:, 0]))

    assert girth(base) > girth(mid) > girth(tip) > 0.1
    # Tusks: one rigid piece that turns through more than 90 degrees from root to tip.
    for side in ("left", "right"):
        g = m.group(f"{side}_tusk")
        assert g.rigid and g.joint == c.rig.index("head")
        v = m.vertices[g.indices]  # pole, then the rings from root to tip, then the point
        ring = 12  # the tusk's sections
        sec = v[1:-1].reshape(-1, ring, 3).mean(axis=1)
        k = len(sec)
        a, b = sec[k // 4] - sec[0], v[-1] - sec[3 * k // 4]
        cos = float(a @ b / np.linalg.norm(a) / np.linalg.norm(b))
        assert cos < 0.0, (side, cos)


# -- per creature: clips ----------------------------------------------------------------------------


def test_rom_covers_each_dof_range(creature: Creature) -> None:
    rom = creature.rom
    assert rom is not None and rom.values.shape[1] == creature.num_dofs
    for i, d in enumerate(creature.dofs):
        tol = 1e-2 * (d.upper - d.lower)
        assert rom.values[:, i].min() <= d.lower + tol, d.name
        assert rom.values[:, i].max() >= d.upper - tol, d.name


def test_cycles_in_range_masked_and_looping(creature: Creature) -> None:
    cycles = creature.cycles
    assert 2 <= len(cycles) <= 3
    lo, hi, rest = creature.lower(), creature.upper(), creature.rest_values()
    for clip in cycles:
        v = clip.values
        assert v.shape[1] == creature.num_dofs and clip.num_frames >= 10
        assert np.all(v >= lo - 1e-9) and np.all(v <= hi + 1e-9), clip.name
        assert clip.mask is not None and clip.mask.shape == (creature.num_dofs,)
        assert set(np.unique(clip.mask)) <= {0.0, 1.0} and clip.mask.sum() >= 1
        # Unmasked DOFs hold rest; the masked ones are what moves (some may hold a pose).
        assert np.allclose(v[:, clip.mask == 0], rest[clip.mask == 0])
        assert np.ptp(v[:, clip.mask == 1], axis=0).max() > 0.05, clip.name
        # Seamless: the wrap from the last frame to the first is an ordinary step.
        steps = np.abs(np.diff(v, axis=0)).max(axis=0)
        wrap = np.abs(v[0] - v[-1])
        assert np.all(wrap <= 1.5 * steps + 1e-9), clip.name
    assert len({c.name for c in cycles}) == len(cycles)


# -- gaits and creature specifics ------------------------------------------------------------


def test_spider_walk_is_alternating_tetrapod() -> None:
    c = load_creature("spider")
    a = _series(c, "walk", [f"{leg}_swing" for leg in TETRAPOD_A])
    b = _series(c, "walk", [f"{leg}_swing" for leg in TETRAPOD_B])
    assert set(TETRAPOD_A) == {"left_leg1", "right_leg2", "left_leg3", "right_leg4"}
    for i in range(4):  # within a group in phase, across groups in antiphase
        assert _corr(a[:, 0], a[:, i]) > 0.99
        assert _corr(b[:, 0], b[:, i]) > 0.99
        assert _corr(a[:, i], b[:, i]) < -0.99
    lift_a = _series(c, "walk", [f"{leg}_lift" for leg in TETRAPOD_A]).mean(axis=1)
    lift_b = _series(c, "walk", [f"{leg}_lift" for leg in TETRAPOD_B]).mean(axis=1)
    # Never both tetrapods in the air: one group is always down (lift at rest).
    assert np.all(np.minimum(lift_a, lift_b) < 1e-9)
    assert len(c.rig.joint_names) >= 17 and sum("leg" in d.name for d in c.dofs) == 16


def test_mammoth_walk_legs_phased() -> None:
    c = load_creature("mammoth")
    legs = list(WALK_TOUCHDOWN)
    swings = _series(c, "walk", [f"{leg}_swing" for leg in legs])
    phases = {leg: _fundamental_phase(swings[:, i]) for i, leg in enumerate(legs)}
    # Lateral sequence: each leg a quarter cycle after the previous one (LH, LF, RH, RF).
    lh = phases["left_hind"]
    for leg, touchdown in WALK_TOUCHDOWN.items():
        lag = (phases[leg] - lh) % 1.0
        assert abs((lag - touchdown + 0.5) % 1.0 - 0.5) < 0.03, (leg, lag)
    # Left and right of each girdle in antiphase.
    assert _corr(swings[:, 0], swings[:, 2]) < -0.9
    assert _corr(swings[:, 1], swings[:, 3]) < -0.9
    trunk = c.clip("trunk_swing")
    played = {n for n, m in zip(c.dof_names, trunk.mask) if m}  # type: ignore[arg-type]
    assert played and all(n.startswith("trunk") for n in played)


def test_shark_swims_with_its_tail() -> None:
    c = load_creature("shark")
    assert c.ground_contact is False
    swim = c.clip("swim").values
    amp = np.ptp(swim, axis=0)
    tail = [c.dof_index(n) for n in SHARK_TAIL_DOFS]
    others = [i for i in range(c.num_dofs) if i not in tail]
    assert amp[tail].max() > amp[others].max()
    assert c.dof_names[int(np.argmax(amp))] in SHARK_TAIL_DOFS
    # A travelling wave: the swing grows towards the caudal fin.
    yaws = [c.dof_index(n) for n in SHARK_TAIL_DOFS if n.endswith("_yaw")]
    assert np.all(np.diff(amp[yaws]) > 0)


def test_dinosaur_tail_counter_swings() -> None:
    c = load_creature("dinosaur")
    for clip in ("walk", "run"):
        tail = _series(c, clip, DINO_TAIL_YAWS).sum(axis=1)
        pelvis = _series(c, clip, ["pelvis_yaw"])[:, 0]
        stride = (_series(c, clip, ["left_hip_swing"]) - _series(c, clip, ["right_hip_swing"]))[
            :, 0
        ]
        assert np.ptp(tail) > 0.1
        assert _corr(tail, pelvis) < -0.9, clip  # against the hips
        assert _corr(pelvis, stride) < -0.9, clip  # the forward leg's hip leads
    # Its legs alternate.
    legs = _series(c, "walk", ["left_hip_swing", "right_hip_swing"])
    assert _corr(legs[:, 0], legs[:, 1]) < -0.9


# -- contact sheet and CLI ----------------------------------------------------------------------------


def test_contact_sheet_renders_png(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from matplotlib.image import imread

    from tools.viz.contact_sheet import draw_contact_sheet

    out = draw_contact_sheet(load_creature("shark"), tmp_path / "sheet.png", frames_per_cycle=4)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = imread(out)
    assert img.shape[0] > 500 and img.shape[1] > 500
    # Not blank: plenty of non-white pixels, and the shark's grey-blue among them.
    non_white = np.any(img[..., :3] < 0.9, axis=-1).mean()
    assert 0.03 < non_white < 0.9


def test_cli_list_prints_the_creatures(capsys: pytest.CaptureFixture[str]) -> None:
    from services.cli import creature_cmd

    parser = argparse.ArgumentParser()
    creature_cmd.register(parser.add_subparsers())
    args = parser.parse_args(["creature", "list"])
    assert args.func(args) == 0
    lines = capsys.readouterr().out.splitlines()
    for name in GENERATED:
        row = next(line for line in lines if line.split()[0] == name)
        c = load_creature(name)
        assert str(c.num_dofs) in row.split() and str(c.mesh.num_vertices) in row.split()


def test_cli_show_writes_sheet(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from services.cli import creature_cmd

    parser = argparse.ArgumentParser()
    creature_cmd.register(parser.add_subparsers())
    out = tmp_path / "spider.png"
    args = parser.parse_args(["creature", "show", "spider", "-o", str(out), "--frames", "3"])
    assert args.func(args) == 0 and out.stat().st_size > 10_000
    bad = parser.parse_args(["creature", "show", "unicorn", "-o", str(tmp_path / "x.png")])
    assert bad.func(bad) == 2
