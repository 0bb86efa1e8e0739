"""Offline rendering (moderngl on EGL) and glTF export of recorded takes.

The renderer needs EGL with Mesa (Debian: libegl1 libegl-mesa0 libgl1-mesa-dri, installed by
the test setup). Without it these tests fail with RenderUnavailableError naming the packages;
they never skip.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterator
from pathlib import Path

import imageio_ffmpeg
import numpy as np
import pytest
from PIL import Image

from protocol import frames as f
from protocol.recording import write_frames
from puppetry.creatures import load_creature
from puppetry.human import JOINTS
from puppetry.profile import CycleProfile, Profile
from puppetry.rig.dofs import dof_set_id
from puppetry.rig.gltf import fit_dof_values, load_gltf
from puppetry.rig.model import Creature
from puppetry.synth import takes
from puppetry.synth.body import Body
from services.cli import render_cmd
from tools.render import gl
from tools.render.export import export_take, resample, take_clip
from tools.render.gl import RenderUnavailableError, SceneRenderer
from tools.render.take import (
    TakeError,
    frame_times,
    latest_index,
    read_take,
    resolve_rig,
)
from tools.render.video import RenderOptions, creature_bounds, render_take

N_POSES = 30
FPS = 30.0
T0_NS = 5_000_000_000
W, H = 320, 180


def _t_ns(k: int) -> int:
    return T0_NS + round(k * 1e9 / FPS)


@pytest.fixture(scope="module")
def mammoth() -> Creature:
    return load_creature("mammoth")


def _write_take(
    path: Path,
    c: Creature,
    values: np.ndarray,
    dof_set: str,
    *,
    metadata: dict[str, str] | None = None,
    skeletons: bool = True,
) -> Path:
    """A recording like the stack's: creature.pose, capture.skeleton and classify.state."""
    frames: list[tuple[str, f.Frame]] = []
    for k, v in enumerate(values):
        frames.append(
            (
                "creature.pose",
                f.CreaturePose(seq=k, t_ns=_t_ns(k), dof_set=dof_set, values=v.tolist()),
            )
        )
        frames.append(
            (
                "classify.state",
                f.ClassifierState(
                    seq=k,
                    t_ns=_t_ns(k),
                    classes=["walk", "trunk_swing", "ear_flap"],
                    fill=[min(1.0, k / 20), 0.0, 0.1],
                    decision=0,
                    active=0 if k >= 15 else -1,
                    weight=min(1.0, max(0.0, (k - 15) / 10)),
                ),
            )
        )
    if skeletons:
        perf = takes.naive_user_take(
            c, "walk", Body(), np.random.default_rng(3), seconds=len(values) / FPS, style=0.0
        )
        for k, sk in enumerate(perf.to_frames(t0_ns=0)):
            sk.t_ns = sk.src_t_ns = _t_ns(k)
            frames.append(("capture.skeleton", sk))
    frames.sort(key=lambda tf: tf[1].t_ns)
    write_frames(path, frames, metadata or {})
    return path


@pytest.fixture(scope="module")
def walk_values(mammoth: Creature) -> np.ndarray:
    return mammoth.clip("walk").values[:N_POSES].copy()


@pytest.fixture(scope="module")
def recording(
    tmp_path_factory: pytest.TempPathFactory, mammoth: Creature, walk_values: np.ndarray
) -> Path:
    path = tmp_path_factory.mktemp("render") / "walk-take.mcap"
    return _write_take(path, mammoth, walk_values, dof_set_id("mammoth", mammoth.dof_names))


@pytest.fixture(scope="module")
def renderer(mammoth: Creature) -> Iterator[SceneRenderer]:
    r = SceneRenderer(mammoth, W, H, samples=4)
    yield r
    r.release()


def _rest_skeleton() -> np.ndarray:
    perf = takes.rest_take(Body(), 0.1, np.random.default_rng(0))
    return perf.positions[0]


# -- renderer: pixels ------------------------------------------------------------------------------


def test_creature_pixels_appear_in_its_half(renderer: SceneRenderer, mammoth: Creature) -> None:
    empty = renderer.render(None)
    img = renderer.render(mammoth.rest_values())
    assert img.shape == (H, W, 3) and img.dtype == np.uint8
    changed = np.any(img != empty, axis=2)
    ys, xs = np.nonzero(changed)
    assert changed.sum() > 0.05 * (W // 2) * H, "the creature covers too few pixels"
    assert xs.max() < W // 2, "creature pixels leaked into the performer's half"
    # The creature's projected body centre is covered, and lies inside the changed box.
    centre = mammoth.skin(mammoth.rest_values()).mean(axis=0)
    ((cx, cy),) = renderer.project(0, centre[None])
    assert xs.min() <= cx <= xs.max() and ys.min() <= cy <= ys.max()
    assert changed[int(cy), int(cx)]


def test_moving_a_dof_changes_pixels_of_the_moving_part(
    renderer: SceneRenderer, mammoth: Creature
) -> None:
    rest = mammoth.rest_values()
    bent = rest.copy()
    i = mammoth.dof_index("trunk_base_pitch")
    d = mammoth.dofs[i]
    bent[i] = d.upper if d.upper - d.rest > d.rest - d.lower else d.lower
    a, b = renderer.render(rest), renderer.render(bent)
    changed = np.any(a != b, axis=2)
    assert changed.sum() > 100
    assert not changed[:, W // 2 :].any()
    joints = mammoth.rig.joint_names
    tip = mammoth.joint_positions(np.stack([rest, bent]))[:, joints.index("trunk_tip")]
    px = renderer.project(0, tip)
    ys, xs = np.nonzero(changed)
    for x, y in px:  # both trunk tips lie in the changed region
        assert xs.min() - 3 <= x <= xs.max() + 3 and ys.min() - 3 <= y <= ys.max() + 3
    # The hind feet do not move: their neighbourhood is untouched.
    for name in ("left_hind_foot", "right_hind_foot"):
        ((x, y),) = renderer.project(0, mammoth.joint_positions(rest)[joints.index(name)][None])
        x, y = round(x), round(y)
        assert not changed[max(y - 4, 0) : y + 5, max(x - 4, 0) : x + 5].any(), name


def test_skeleton_half_has_pixels(renderer: SceneRenderer) -> None:
    skel = _rest_skeleton()
    empty = renderer.render(None)
    img = renderer.render(None, skel, np.ones(15))
    changed = np.any(img != empty, axis=2)
    xs = np.nonzero(changed)[1]
    assert changed.sum() > 200
    assert xs.min() >= W // 2, "skeleton pixels leaked into the creature's half"
    ((hx, hy),) = renderer.project(1, skel[JOINTS.index("head")][None])
    assert changed[int(hy), int(hx)]
    # Mirrored view: the performer's right hand (+x) is on the screen's right of the left hand.
    hands = renderer.project(1, skel[[JOINTS.index("left_hand"), JOINTS.index("right_hand")]])
    assert hands[1, 0] > hands[0, 0]
    # A missing joint is drawn grey, not in its side colour.
    conf = np.ones(15)
    conf[JOINTS.index("right_hand")] = 0.0
    grey = renderer.render(None, skel, conf)
    ((rx, ry),) = renderer.project(1, skel[JOINTS.index("right_hand")][None])
    px_ok, px_grey = img[int(ry), int(rx)].astype(int), grey[int(ry), int(rx)].astype(int)
    assert px_ok[0] - px_ok[2] > 30  # orange-ish
    assert abs(px_grey[0] - px_grey[2]) < 20  # grey


def test_rendering_is_deterministic(renderer: SceneRenderer, mammoth: Creature) -> None:
    v = mammoth.clip("walk").values[7]
    skel = _rest_skeleton()
    a = renderer.render(v, skel)
    renderer.render(mammoth.rest_values())  # something else in between
    b = renderer.render(v, skel)
    assert np.array_equal(a, b)
    with SceneRenderer(mammoth, W, H, samples=4) as other:
        assert np.array_equal(other.render(v, skel), a)


def test_gpu_skinning_matches_creature_skin(renderer: SceneRenderer, mammoth: Creature) -> None:
    # The shader blends the matrices Creature.skin uses: same vertices on the CPU.
    v = mammoth.clip("walk").values[11]
    m = renderer.skinning_matrices(v)
    mesh = mammoth.mesh
    blended = np.einsum("vk,vkij->vij", mesh.weights, m[mesh.joints])
    verts = np.einsum("vij,vj->vi", blended[:, :3, :3], mesh.vertices) + blended[:, :3, 3]
    np.testing.assert_allclose(verts, mammoth.skin(v), atol=1e-9)


def test_missing_egl_names_the_debian_packages(monkeypatch: pytest.MonkeyPatch) -> None:
    import moderngl

    def boom(**_: object) -> None:
        raise OSError("libEGL.so: cannot open shared object file")

    monkeypatch.setattr(moderngl, "create_standalone_context", boom)
    with pytest.raises(RenderUnavailableError) as exc:
        gl.create_context()
    for pkg in ("libegl1", "libegl-mesa0", "libgl1-mesa-dri"):
        assert pkg in str(exc.value)


# -- clock -----------------------------------------------------------------------------------------


def test_frame_clock_is_sample_and_hold() -> None:
    t = np.array([_t_ns(k) for k in range(N_POSES)])
    times = frame_times(int(t[0]), int(t[-1]), FPS)
    assert len(times) == N_POSES
    assert np.array_equal(latest_index(t, times), np.arange(N_POSES))
    slow = frame_times(int(t[0]), int(t[-1]), 20.0)
    assert len(slow) == 20  # 29/30 s at 20 fps: frames 0..19
    # frame k at k/20 s shows the newest pose at or before it: floor(1.5 k)
    assert np.array_equal(latest_index(t, slow), np.floor(1.5 * np.arange(20) + 1e-9).astype(int))


# -- video and PNG ---------------------------------------------------------------------------------


def _cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="puppet")
    sub = parser.add_subparsers(dest="command")
    render_cmd.register(sub)
    args = parser.parse_args(argv)
    return int(args.func(args))


def test_render_cli_writes_mp4_and_pngs(recording: Path, tmp_path: Path) -> None:
    out, png = tmp_path / "out.mp4", tmp_path / "frames"
    rc = _cli(
        [
            "render",
            str(recording),
            "-o",
            str(out),
            "--size",
            f"{W}x{H}",
            "--fps",
            "20",
            "--png",
            str(png),
            "--no-progress",
            "--samples",
            "0",
        ]
    )
    assert rc == 0
    frames, _ = imageio_ffmpeg.count_frames_and_secs(str(out))
    assert frames == 20
    files = sorted(png.glob("frame_*.png"))
    assert [p.name for p in files] == [f"frame_{k:05d}.png" for k in range(20)]
    first, last = np.asarray(Image.open(files[0])), np.asarray(Image.open(files[-1]))
    assert first.shape == (H, W, 3)
    assert not np.array_equal(first[:, : W // 2], last[:, : W // 2])  # the creature walked
    # Decoded video frames are the PNG frames up to compression.
    decoded = imageio_ffmpeg.read_frames(str(out))
    meta = next(decoded)
    assert tuple(meta["size"]) == (W, H)
    video0 = np.frombuffer(next(decoded), dtype=np.uint8).reshape(H, W, 3)
    decoded.close()
    assert np.mean(np.abs(video0.astype(int) - first.astype(int))) < 6.0


def test_render_without_hud_equals_the_renderer(
    recording: Path, mammoth: Creature, walk_values: np.ndarray, tmp_path: Path
) -> None:
    take = read_take(recording)
    binding = resolve_rig(take)
    assert binding.creature.name == "mammoth" and "dof_set" in binding.source
    opts = RenderOptions(width=W, height=H, fps=10.0, hud=False, samples=0)
    report = render_take(take, binding, None, opts, png_dir=tmp_path / "p", progress=False)
    assert report.frames == 10 and report.output is None
    frame3 = np.asarray(Image.open(tmp_path / "p" / "frame_00003.png"))
    # Frame 3 at 0.3 s shows pose 9 and skeleton 9 (sample-and-hold), framed as the video is.
    with SceneRenderer(
        mammoth,
        W,
        H,
        samples=0,
        creature_bounds=creature_bounds(binding, walk_values),
        skeleton_bounds=_skel_bounds(take)[:2],
        floor_y=_skel_bounds(take)[2],
    ) as r:
        expected = r.render(walk_values[9], take.skel_pos[9], take.skel_conf[9])
    assert np.array_equal(frame3, expected)
    # With the HUD the frame differs only where the HUD is drawn (top-left boxes, text).
    with_hud = render_take(
        take,
        binding,
        None,
        RenderOptions(width=W, height=H, fps=10.0, samples=0),
        png_dir=tmp_path / "h",
        progress=False,
    )
    assert with_hud.frames == 10
    hud3 = np.asarray(Image.open(tmp_path / "h" / "frame_00003.png"))
    assert not np.array_equal(hud3, frame3)


def _skel_bounds(take: object) -> tuple[np.ndarray, np.ndarray, float]:
    from tools.render.video import skeleton_bounds

    sb = skeleton_bounds(take)  # type: ignore[arg-type]
    assert sb is not None
    return sb


# -- creature resolution and DOF order -------------------------------------------------------------


def _profile(c: Creature, names: list[str]) -> Profile:
    """A loadable profile with the DOF order ``names``: the stored test profile's classifier and
    features (load_profile checks they fit together), this creature's DOF metadata, A = 0."""
    from puppetry.profile import load_profile

    base = load_profile(Path(__file__).resolve().parent / "data" / "puppetry" / "mammoth.puppet")
    n = len(names)
    idx = [c.dof_index(k) for k in names]
    return Profile(
        creature=c.name,
        designer="test",
        dof_names=names,
        dof_lower=c.lower()[idx],
        dof_upper=c.upper()[idx],
        dof_rest=c.rest_values()[idx],
        feature_spec=base.feature_spec,
        a_data=np.zeros(0),
        a_indices=np.zeros(0, dtype=np.int64),
        a_indptr=np.zeros(n + 1, dtype=np.int64),
        b=np.zeros(n),
        classifier=base.classifier,
        # The stored cycles re-ordered to these DOFs (a profile needs at least one cycle).
        cycles=[
            CycleProfile(cy.name, cy.mask[idx], cy.human_features, cy.creature_values[:, idx], cy.fps)
            for cy in base.cycles
        ],
        rest_pose=base.rest_pose,
    )


def test_dof_order_is_checked(tmp_path: Path, mammoth: Creature, walk_values: np.ndarray) -> None:
    # Poses from a profile with another DOF order cannot be shown on the bare creature.
    names = list(reversed(mammoth.dof_names))
    prof = _profile(mammoth, names)
    rec = _write_take(
        tmp_path / "rev.mcap", mammoth, walk_values[:, ::-1], prof.dof_set, skeletons=False
    )
    take = read_take(rec)
    with pytest.raises(TakeError, match="--profile"):
        resolve_rig(take, creature="mammoth")
    with pytest.raises(TakeError, match="another DOF list or order"):
        resolve_rig(take)  # the dof_set names the mammoth, but not in its own order
    # With the profile the values land on the right DOFs.
    path = prof.save(tmp_path / "rev.puppet")
    binding = resolve_rig(take, profile=path)
    np.testing.assert_array_equal(binding.full_values(take.pose_values), walk_values)
    # A profile that did not make these poses is refused.
    other = _profile(mammoth, mammoth.dof_names[:5]).save(tmp_path / "five.puppet")
    with pytest.raises(TakeError, match="not performed with this profile"):
        resolve_rig(take, profile=other)


def test_creature_from_the_launch_files_profile(
    tmp_path: Path, mammoth: Creature, walk_values: np.ndarray, monkeypatch: pytest.MonkeyPatch
) -> None:
    # A profile driving 3 DOFs (the others stay at rest), named in the recorded launch file.
    names = ["trunk_mid_pitch", "head_yaw", "tail_swing"]
    prof = _profile(mammoth, names)
    prof.save(tmp_path / "three.puppet")
    launch = '[services.blend]\ntype = "blend"\n[services.blend.config]\nprofile = "three.puppet"\n'
    idx = [mammoth.dof_index(k) for k in names]
    rec = _write_take(
        tmp_path / "three.mcap",
        mammoth,
        walk_values[:, idx],
        prof.dof_set,
        metadata={"launch": launch},
        skeletons=False,
    )
    monkeypatch.chdir(tmp_path)  # launch paths are relative to where the stack ran
    binding = resolve_rig(read_take(rec))
    assert "launch file" in binding.source
    full = binding.full_values(walk_values[:, idx])
    np.testing.assert_array_equal(full[:, idx], walk_values[:, idx])
    others = [i for i in range(mammoth.num_dofs) if i not in idx]
    np.testing.assert_array_equal(
        full[:, others], np.broadcast_to(mammoth.rest_values()[others], (N_POSES, len(others)))
    )


def test_no_poses_is_a_clear_error(tmp_path: Path) -> None:
    sk = f.Skeleton(seq=0, t_ns=1, src_t_ns=1, pos=[0.0] * 45, conf=[1.0] * 15)
    path = tmp_path / "skel.mcap"
    write_frames(path, [("capture.skeleton", sk)])
    with pytest.raises(TakeError, match="no 'creature.pose' frames"):
        read_take(path)


# -- export ----------------------------------------------------------------------------------------


def test_export_round_trips_the_keyframes(
    recording: Path, mammoth: Creature, walk_values: np.ndarray, tmp_path: Path
) -> None:
    out = tmp_path / "take.glb"
    assert _cli(["export", str(recording), "-o", str(out)]) == 0
    rig, mesh, anims = load_gltf(out)
    assert (
        rig.joint_names == mammoth.rig.joint_names
        and mesh.num_vertices == mammoth.mesh.num_vertices
    )
    anim = anims["walk-take"]
    assert anim.num_frames == N_POSES and anim.fps == FPS
    # The stored DOF values are the recorded ones exactly ...
    assert anim.dof_names == mammoth.dof_names
    np.testing.assert_array_equal(anim.dof_values, walk_values)
    # ... and the animation channels themselves (what Blender reads) give them back.
    fitted = fit_dof_values(rig, mammoth.dofs, anim.local)
    assert np.max(np.abs(fitted - walk_values)) < 1e-5


def test_export_resamples_to_the_requested_rate(
    recording: Path, mammoth: Creature, walk_values: np.ndarray, tmp_path: Path
) -> None:
    take = read_take(recording)
    binding = resolve_rig(take)
    half = take_clip(take, binding, fps=15.0)
    assert half.num_frames == 15
    np.testing.assert_array_equal(half.values, walk_values[::2])
    clip20 = take_clip(take, binding, fps=20.0)
    t = np.arange(N_POSES) / FPS
    expected = np.stack(
        [np.interp(np.arange(20) / 20.0, t, walk_values[:, j]) for j in range(mammoth.num_dofs)],
        axis=1,
    )
    np.testing.assert_allclose(clip20.values, expected, atol=1e-9)
    path, clip = export_take(
        take, binding, tmp_path / "t20.glb", fps=20.0, name="t20", with_clips=True
    )
    anims = load_gltf(path)[2]
    assert {"t20", "walk", "trunk_swing", "ear_flap"} <= set(anims)
    assert anims["t20"].num_frames == 20
    fitted = fit_dof_values(mammoth.rig, mammoth.dofs, anims["t20"].local)
    assert np.max(np.abs(fitted - clip.values)) < 1e-5


def test_resample_is_exact_on_recorded_times() -> None:
    t = np.array([0, 10, 30], dtype=np.int64) * 1_000_000
    v = np.array([[0.0], [1.0], [3.0]])
    got = resample(t, v, np.array([0.0, 5e6, 10e6 + 400, 20e6, 30e6]))
    np.testing.assert_array_equal(got[:, 0], [0.0, 0.5, 1.0, 2.0, 3.0])


def test_creature_from_a_glb_with_sidecar(
    recording: Path, mammoth: Creature, tmp_path: Path
) -> None:
    from puppetry.rig.sidecar import save_creature

    glb, _ = save_creature(mammoth, tmp_path / "mammoth.glb")
    binding = resolve_rig(read_take(recording), creature=str(glb))
    assert binding.creature.dof_names == mammoth.dof_names
    with pytest.raises(TakeError, match="no-such"):
        resolve_rig(read_take(recording), creature=str(tmp_path / "no-such.glb"))
    with pytest.raises(TakeError, match="unknown creature 'dragon'"):
        resolve_rig(read_take(recording), creature="dragon")
