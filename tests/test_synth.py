"""Tests of the synthetic performer (puppetry.synth) and ``puppet synth``."""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

import numpy as np
import pytest

from puppetry.human import INDEX, JOINTS, MIRROR_INDEX
from puppetry.performance import Performance
from puppetry.rig.model import Clip, Creature, Dof, Mesh, Rig, trs_matrix
from puppetry.rig.rom import generate_rom, rom_segments
from puppetry.synth import motion, takes
from puppetry.synth.body import FLOOR_Y, PRESETS, Pose, preset
from puppetry.synth.noise import NoiseConfig, apply_noise

FPS = 30.0


# -- fixture creature ---------------------------------------------------------------------------


def make_creature() -> Creature:
    """A small quadruped-ish rig: 6 DOFs tagged to head, both hands, torso and left foot.

    Two DOFs share the right-hand tag (a leg swing about x and a tail wag about y) so the tests
    can check that different axes give different movements of the same body part.
    """
    names = ["body", "neck", "head", "tail", "leg_fl", "leg_fr", "leg_hl"]
    parents = [-1, 0, 1, 0, 0, 0, 0]
    offsets = [(0, 1.0, 0), (0, 0.2, 0.5), (0, 0.1, 0.3), (0, 0.1, -0.6),
               (0.3, -0.1, 0.4), (-0.3, -0.1, 0.4), (0.3, -0.1, -0.4)]
    q = np.array([0.0, 0.0, 0.0, 1.0])
    rest_local = np.stack([trs_matrix(np.array(o, float), q, np.ones(3)) for o in offsets])
    bind = Rig(names, np.array(parents), rest_local, np.tile(np.eye(4), (7, 1, 1))).rest_global()
    rig = Rig(names, np.array(parents), rest_local, np.linalg.inv(bind))
    mesh = Mesh(vertices=bind[:, :3, 3], triangles=np.array([[0, 1, 2]]),
                joints=np.array([[i, 0, 0, 0] for i in range(7)]),
                weights=np.array([[1.0, 0, 0, 0]] * 7))
    dofs = [
        Dof("head_pitch", "head", "rot", (1, 0, 0), -0.5, 0.5, tag="head"),
        Dof("fl_swing", "leg_fl", "rot", (1, 0, 0), -0.6, 0.6, tag="left_hand",
            symmetric="fr_swing"),
        Dof("fr_swing", "leg_fr", "rot", (1, 0, 0), -0.6, 0.6, tag="right_hand",
            symmetric="fl_swing"),
        Dof("tail_wag", "tail", "rot", (0, 1, 0), -0.8, 0.8, tag="right_hand"),
        Dof("body_lift", "body", "trans", (0, 1, 0), -0.1, 0.05, tag="torso"),
        Dof("hl_swing", "leg_hl", "rot", (1, 0, 0), -0.4, 0.7, tag="left_foot"),
    ]
    rom = generate_rom(dofs, fps=FPS)
    m = 30
    ph = 2 * np.pi * np.arange(m) / m
    walk = np.zeros((m, 6))
    walk[:, 1], walk[:, 2], walk[:, 5] = 0.5 * np.sin(ph), -0.5 * np.sin(ph), -0.5 * np.sin(ph)
    walk[:, 4] = 0.02 * np.cos(2 * ph)
    wm = 20
    wag = np.zeros((wm, 6))
    wag[:, 3] = 0.7 * np.sin(2 * np.pi * np.arange(wm) / wm)
    clips = [
        rom,
        Clip("walk", "cycle", FPS, walk, np.array([0, 1, 1, 0, 1, 1.0])),
        Clip("wag", "cycle", FPS, wag, np.array([0, 0, 0, 1, 0, 0.0])),
    ]
    return Creature("testbeast", rig, mesh, dofs, clips)


@pytest.fixture(scope="module")
def creature() -> Creature:
    return make_creature()


@pytest.fixture(scope="module")
def designer(creature: Creature) -> dict[str, Performance]:
    return takes.designer_takes(creature, PRESETS["designer"], np.random.default_rng(0))


# -- helpers -----------------------------------------------------------------------------------


def dominant_period(x: np.ndarray, fps: float = FPS) -> float:
    """Period (s) of the strongest spectral peak of a signal with NaNs filled by its mean."""
    x = np.where(np.isfinite(x), x, np.nanmean(x))
    x = x - x.mean()
    n = 16 * len(x)
    spec = np.abs(np.fft.rfft(x * np.hanning(len(x)), n=n))
    freqs = np.fft.rfftfreq(n, 1.0 / fps)
    return float(1.0 / freqs[1 + int(np.argmax(spec[1:]))])


def root_relative(perf: Performance) -> np.ndarray:
    """(T, 45) joint positions minus the torso, missing joints filled."""
    p = perf.filled_positions()
    return (p - p[:, INDEX["torso"]][:, None]).reshape(len(p), -1)


def best_match(template: np.ndarray, take: np.ndarray) -> float:
    """Max over time lags of the correlation of a (L, D) template with windows of a take."""
    t = template - template.mean(0)
    t = t.ravel() / np.linalg.norm(t)
    best = -1.0
    for a in range(len(take) - len(template) + 1):
        w = take[a : a + len(template)]
        w = (w - w.mean(0)).ravel()
        nw = np.linalg.norm(w)
        if nw > 0:
            best = max(best, float(t @ w) / nw)
    return best


# -- body ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_preset_height_and_bones(name: str) -> None:
    body = preset(name)
    pose = Pose.zeros(1)
    pose.root_z[:] = 2.5
    pos = body.positions(pose)[0]
    # Standing straight, the top of the skull is at the stature and the feet at ankle height.
    assert body.stature(pos[None])[0] == pytest.approx(body.height_m, abs=1e-9)
    assert pos[INDEX["left_foot"], 1] == pytest.approx(FLOOR_Y + 0.039 * body.height_m)
    h = body.height_m
    bones = body.bone_lengths()
    # Anthropometric plausibility as fractions of stature (Drillis & Contini ranges, widened).
    assert 0.21 <= bones["thigh"] / h <= 0.27
    assert 0.21 <= bones["shank"] / h <= 0.27
    assert 0.16 <= bones["upper_arm"] / h <= 0.21
    assert 0.14 <= bones["forearm"] / h <= 0.19
    assert 0.17 <= bones["shoulder_width"] / h <= 0.26
    assert bones["hip_width"] < bones["shoulder_width"]
    # Arm span (fingertips, about 0.1 H past the hand joints) is close to the stature.
    span = bones["shoulder_width"] + 2 * (bones["upper_arm"] + bones["forearm"] + 0.07 * h)
    assert 0.9 * h <= span <= 1.1 * h
    # The kinematic chain really has those lengths.
    assert np.linalg.norm(pos[INDEX["right_hip"]] - pos[INDEX["right_knee"]]) == pytest.approx(
        bones["thigh"]
    )
    assert np.linalg.norm(pos[INDEX["left_elbow"]] - pos[INDEX["left_hand"]]) == pytest.approx(
        bones["forearm"]
    )


def test_presets_differ_in_size() -> None:
    assert preset("child").height_m == pytest.approx(1.3)
    assert preset("designer").height_m == pytest.approx(1.75)
    assert preset("tall").height_m == pytest.approx(1.95)
    assert preset("broad").bone_lengths()["shoulder_width"] > preset("slim").bone_lengths()[
        "shoulder_width"
    ]
    # A child has a larger head and shorter legs relative to the stature.
    assert preset("child").head > preset("designer").head
    assert preset("child").leg < preset("designer").leg
    with pytest.raises(KeyError, match="presets"):
        preset("giant")


def test_body_upright_and_facing_the_sensor() -> None:
    pos = PRESETS["designer"].rest_positions()
    y = pos[:, 1]
    chain = ["head", "neck", "torso", "right_hip", "right_knee", "right_foot"]
    assert all(y[INDEX[a]] > y[INDEX[b]] for a, b in itertools.pairwise(chain))
    for j, name in enumerate(JOINTS):
        if name.startswith("right_"):
            # Performer's right hand (and every right joint) at larger x than its mirror.
            assert pos[j, 0] > pos[MIRROR_INDEX[j], 0] + 0.05
    assert pos[INDEX["torso"], 2] == pytest.approx(2.5)
    # Facing the sensor: relaxed hands hang slightly in front, i.e. nearer the sensor.
    assert pos[INDEX["right_hand"], 2] < pos[INDEX["right_shoulder"], 2]
    assert np.all(pos[:, 1] > FLOOR_Y)


def test_pose_parameters_move_the_expected_way() -> None:
    body = PRESETS["designer"]
    base = body.rest_positions()

    def moved(**params: float) -> np.ndarray:
        p = Pose.rest(1)
        for k, v in params.items():
            getattr(p, k)[:] += v
        return body.positions(p)[0]

    i = INDEX
    assert moved(spine_flex=0.4)[i["head"], 2] < base[i["head"], 2] - 0.2  # leans to the sensor
    assert moved(spine_bend=0.3)[i["head"], 0] > base[i["head"], 0] + 0.1  # to the right
    turned = moved(heading=0.5)  # towards the performer's own left: right shoulder comes forward
    assert turned[i["right_shoulder"], 2] < base[i["right_shoulder"], 2]
    assert turned[i["left_shoulder"], 2] > base[i["left_shoulder"], 2]
    up = moved(right_shoulder_flex=np.pi / 2 - 0.15, right_elbow=-0.35)
    assert up[i["right_hand"], 1] == pytest.approx(up[i["right_shoulder"], 1], abs=0.1)
    assert up[i["right_hand"], 2] < base[i["right_shoulder"], 2] - 0.5
    side = moved(right_shoulder_abd=np.pi / 2 - 0.12, left_shoulder_abd=np.pi / 2 - 0.12)
    assert side[i["right_hand"], 0] > 0.6 and side[i["left_hand"], 0] < -0.6
    crouched = moved(crouch=0.2)
    assert crouched[i["right_hip"], 1] == pytest.approx(base[i["right_hip"], 1] - 0.2, abs=1e-6)
    assert crouched[i["right_foot"], 1] == pytest.approx(base[i["right_foot"], 1], abs=1e-6)
    shifted = moved(sway=0.1)
    assert shifted[i["torso"], 0] == pytest.approx(0.1, abs=1e-9)
    assert shifted[i["left_foot"], 0] == pytest.approx(base[i["left_foot"], 0], abs=1e-9)
    kick = moved(left_hip_flex=0.8)
    assert kick[i["left_foot"], 1] > base[i["left_foot"], 1] + 0.1  # lifted leg, body stays
    assert kick[i["right_foot"], 1] == pytest.approx(base[i["right_foot"], 1], abs=1e-9)


def test_positions_vectorized_and_rigid() -> None:
    body = PRESETS["tall"]
    pose = motion.free_motion(300, FPS, np.random.default_rng(3))
    pos = body.positions(pose)
    assert pos.shape == (300, 15, 3)
    one = body.positions(Pose.from_array(pose.as_array()[[123]]))
    np.testing.assert_allclose(pos[123], one[0])
    perf = Performance(np.arange(300) / FPS, pos, np.ones((300, 15)), "t", FPS)
    for name, series in perf.bone_lengths(reduce=None).items():
        if name.endswith("_hip"):
            # torso -> hip is no bone of the model: the torso joint rides on the leaning spine.
            continue
        assert np.ptp(series) < 1e-9, name  # bones never stretch


# -- designer takes ----------------------------------------------------------------------------------


def test_designer_takes_frame_aligned(creature: Creature, designer: dict[str, Performance]) -> None:
    assert set(designer) == {"rom", "walk", "wag"}
    assert len(designer["rom"]) == creature.rom.num_frames  # type: ignore[union-attr]
    for clip in creature.cycles:
        assert len(designer[clip.name]) == 4 * clip.num_frames
        assert designer[clip.name].fps == clip.fps
    one = takes.designer_takes(creature, PRESETS["designer"], np.random.default_rng(0),
                               repetitions=1)
    assert all(len(one[c.name]) == c.num_frames for c in creature.clips)
    np.testing.assert_allclose(designer["rom"].times_s, np.arange(len(designer["rom"])) / FPS)
    # Light noise: no dropouts in the designer's takes.
    assert all(np.all(p.conf == 1.0) for p in designer.values())


def test_designer_rom_mimics_each_dof(creature: Creature, designer: dict[str, Performance]) -> None:
    rom = creature.rom
    assert rom is not None
    pos = designer["rom"].positions
    for group, a, b in rom_segments(creature.dofs, fps=FPS):
        for i in group:
            dof = creature.dofs[i]
            sig = rom.values[a:b, i]
            part = pos[a:b, INDEX[dof.tag]]
            r = [abs(np.corrcoef(sig, part[:, k])[0, 1]) for k in range(3)]
            assert max(r) > 0.9, (dof.name, r)
            assert np.ptp(part, axis=0).max() > 0.1, dof.name  # well above the sensor noise


def test_designer_distinguishes_axes_of_one_tag(
    creature: Creature, designer: dict[str, Performance]
) -> None:
    """Two DOFs tagged right_hand: the swing (rot x) moves it in z, the wag (rot y) in x."""
    pos = designer["rom"].positions[:, INDEX["right_hand"]]
    spans = {}
    for group, a, b in rom_segments(creature.dofs, fps=FPS):
        for i in group:
            spans[creature.dofs[i].name] = np.ptp(pos[a:b], axis=0)
    assert int(np.argmax(spans["fr_swing"])) == 2
    assert int(np.argmax(spans["tail_wag"])) == 0
    mims = {m.dof: m for m in motion.mimics(creature)}
    assert (mims["fr_swing"].region, mims["fr_swing"].side, mims["fr_swing"].axis_class) == (
        "arm", "right", "rot_x")
    assert mims["tail_wag"].axis_class == "rot_y"
    assert mims["body_lift"].axis_class == "trans_y" and mims["body_lift"].region == "torso"


def test_designer_symmetric_pair_moves_both_sides(
    creature: Creature, designer: dict[str, Performance]
) -> None:
    pos = designer["rom"].positions
    seg = next(s for s in rom_segments(creature.dofs, fps=FPS) if 1 in s[0])
    _, a, b = seg
    left = pos[a:b, INDEX["left_hand"], 2]
    right = pos[a:b, INDEX["right_hand"], 2]
    assert np.corrcoef(left, right)[0, 1] > 0.95
    assert np.ptp(left) == pytest.approx(np.ptp(right), rel=0.1)


def test_designer_cycle_follows_the_clip(creature: Creature, designer: dict[str, Performance]) -> None:
    walk = creature.clip("walk")
    take = designer["walk"]
    reps = len(take) // walk.num_frames
    sig = np.tile(walk.values[:, 1], reps)  # fl_swing, tagged left_hand
    r = np.corrcoef(sig, take.joint("left_hand")[:, 2])[0, 1]
    assert abs(r) > 0.9
    # The unmasked head DOF is not mimicked: relative to the torso the head only idles (and
    # jitters), while the mimicking hand swings.
    head = take.joint("head") - take.joint("torso")
    hand = take.joint("left_hand") - take.joint("torso")
    assert head.std(axis=0).max() < 0.02
    assert hand.std(axis=0).max() > 0.1


# -- naive users -----------------------------------------------------------------------------------


def test_naive_user_tempo_scales_the_period(creature: Creature) -> None:
    periods = {}
    for tempo in (0.7, 1.0, 1.4):
        perf = takes.naive_user_take(creature, "walk", PRESETS["slim"], np.random.default_rng(5),
                                     tempo=tempo, seconds=12.0)
        periods[tempo] = dominant_period(perf.joint("left_hand")[:, 2])
    clip_period = creature.clip("walk").duration_s
    for tempo, period in periods.items():
        assert period == pytest.approx(clip_period / tempo, rel=0.06)
    assert periods[0.7] / periods[1.4] == pytest.approx(2.0, rel=0.05)


def test_naive_user_body_placement_and_noise(creature: Creature) -> None:
    child = takes.naive_user_take(creature, "wag", PRESETS["child"], np.random.default_rng(1),
                                  seconds=20.0, distance_m=3.0, offset_m=0.4, yaw_deg=25.0)
    tall = takes.naive_user_take(creature, "wag", PRESETS["tall"], np.random.default_rng(1),
                                 seconds=20.0)
    assert len(child) == 600
    assert child.bone_lengths()["right_knee"] < 0.85 * tall.bone_lengths()["right_knee"]
    torso = np.nanmedian(child.joint("torso"), axis=0)
    assert torso[2] == pytest.approx(3.0, abs=0.05) and torso[0] == pytest.approx(0.4, abs=0.05)
    sh = np.nanmedian(child.joint("right_shoulder") - child.joint("left_shoulder"), axis=0)
    # Turned 25 degrees to the user's left: the shoulder line rotates about +y.
    assert np.degrees(np.arctan2(-sh[2], sh[0])) == pytest.approx(25.0, abs=3.0)
    # Full noise: some joints missing (NaN where conf is 0), never elsewhere.
    assert 0 < np.mean(child.conf == 0) < 0.2
    assert np.all(np.isnan(child.positions[child.conf == 0]))
    assert np.all(np.isfinite(child.positions[child.conf > 0]))


def test_naive_user_amplitude_and_style(creature: Creature) -> None:
    def span(amplitude: float, style: float) -> float:
        perf = takes.naive_user_take(creature, "wag", PRESETS["designer"],
                                     np.random.default_rng(2), amplitude=amplitude, style=style,
                                     seconds=6.0, noise=NoiseConfig.none())
        return float(np.ptp(perf.joint("right_hand")[:, 0]))

    assert span(0.5, 0.0) < 0.7 * span(1.0, 0.0)
    assert span(1.0, 0.0) != span(1.0, 0.8)
    with pytest.raises(ValueError):
        takes.naive_user_take(creature, "rom", PRESETS["designer"], np.random.default_rng(0))


def test_users_match_the_cycle_and_free_motion_does_not(
    creature: Creature, designer: dict[str, Performance]
) -> None:
    """Template matching on the joints the cycle moves: mimics match, free motion and rest don't."""
    free = root_relative(takes.free_motion_take(PRESETS["designer"], 60.0,
                                                np.random.default_rng(0)))
    rest = root_relative(takes.rest_take(PRESETS["designer"], 10.0, np.random.default_rng(0)))
    for cycle in ("walk", "wag"):
        template = root_relative(designer[cycle])
        moving = template.std(axis=0) > 0.02
        user = root_relative(takes.naive_user_take(creature, cycle, PRESETS["tall"],
                                                   np.random.default_rng(1), seconds=10.0))
        assert best_match(template[:, moving], user[:, moving]) > 0.85, cycle
        assert best_match(template[:, moving], free[:, moving]) < 0.7, cycle
        assert best_match(template[:, moving], rest[:, moving]) < 0.7, cycle


def test_free_motion_moves_and_turns() -> None:
    perf = takes.free_motion_take(PRESETS["designer"], 60.0, np.random.default_rng(4),
                                  noise=NoiseConfig.none())
    assert len(perf) == 1800
    hands = perf.joint("right_hand") - perf.joint("torso")
    assert np.ptp(hands, axis=0).max() > 0.3
    sh = perf.joint("right_shoulder") - perf.joint("left_shoulder")
    yaw = np.degrees(np.arctan2(-sh[:, 2], sh[:, 0]))
    assert np.ptp(yaw) > 20.0
    rest = takes.rest_take(PRESETS["designer"], 10.0, np.random.default_rng(4),
                           noise=NoiseConfig.none())
    # Idle sway: moving, but by centimetres.
    assert 0.003 < np.ptp(rest.joint("torso")[:, 0]) < 0.08


# -- noise ---------------------------------------------------------------------------------------------


def static_positions(n: int, distance: float = 2.5) -> np.ndarray:
    return np.tile(PRESETS["designer"].rest_positions(distance), (n, 1, 1))


def test_jitter_statistics() -> None:
    cfg = NoiseConfig(jitter_m=0.012, dropout_fraction=0.0, loss_per_min=0.0, swap_per_min=0.0)
    clean = static_positions(18000)
    noisy, conf, _ = apply_noise(clean, FPS, cfg, np.random.default_rng(0))
    assert np.all(conf == 1.0)
    err = noisy - clean
    depth = (clean[0, :, 2] / 2.5) ** 2
    std = err.std(axis=0) / depth[:, None]  # (15, 3) normalised to the reference depth
    trunk = [INDEX[j] for j in ("torso", "neck", "head", "left_hip", "right_shoulder")]
    np.testing.assert_allclose(std[trunk, :2], 0.012, rtol=0.1)
    np.testing.assert_allclose(std[trunk, 2], 0.012 * 1.3, rtol=0.1)
    np.testing.assert_allclose(std[INDEX["left_hand"], :2], 0.012 * 1.6, rtol=0.1)
    # Temporally correlated: lag-one autocorrelation exp(-1 / (fps tau)).
    e = err[:, INDEX["torso"], 0]
    assert np.corrcoef(e[:-1], e[1:])[0, 1] == pytest.approx(np.exp(-1 / 3.0), abs=0.05)
    # Farther from the sensor, noisier (quadratically).
    far, _, _ = apply_noise(static_positions(9000, 4.0), FPS, cfg, np.random.default_rng(1))
    ratio = (far - static_positions(9000, 4.0))[:, INDEX["torso"]].std() / err[
        :, INDEX["torso"]
    ].std()
    assert ratio == pytest.approx((4.0 / 2.5) ** 2, rel=0.1)


def test_dropouts_losses_and_swaps_at_configured_rates() -> None:
    cfg = NoiseConfig(jitter_m=0.0, dropout_fraction=0.02, loss_per_min=6.0, swap_per_min=10.0)
    n = 18000  # ten minutes
    clean = static_positions(n)
    noisy, conf, log = apply_noise(clean, FPS, cfg, np.random.default_rng(7))
    lost = np.zeros(n, bool)
    for a, b in log.losses:
        lost[a:b] = True
        assert 0.2 * FPS - 1 <= b - a <= 1.0 * FPS + 1
    assert np.all(conf[lost] == 0.0)
    assert 45 <= len(log.losses) <= 75  # 60 expected
    dropped = conf[~lost] == 0.0
    assert dropped.mean() == pytest.approx(0.02, rel=0.15)
    hands = dropped[:, INDEX["left_hand"]].mean()
    assert hands == pytest.approx(cfg.joint_dropout_fraction()[INDEX["left_hand"]], rel=0.25)
    assert hands > 1.5 * dropped[:, INDEX["torso"]].mean()
    assert all(2 <= b - a <= 8 for _, a, b in log.dropouts if b < n)
    assert np.all(np.isnan(noisy[conf == 0.0]))
    assert 80 <= len(log.swaps) <= 120  # 100 expected
    limb, a, b = log.swaps[0]
    part = "hand" if limb == "arm" else "foot"
    ok = conf[a:b, INDEX[f"left_{part}"]] > 0
    np.testing.assert_allclose(noisy[a:b, INDEX[f"left_{part}"]][ok],
                               clean[a:b, INDEX[f"right_{part}"]][ok])
    assert {s[0] for s in log.swaps} == {"arm", "leg"}


def test_noise_presets() -> None:
    clean = static_positions(3000)
    none, conf, log = apply_noise(clean, FPS, NoiseConfig.none(), np.random.default_rng(0))
    np.testing.assert_array_equal(none, clean)
    assert not (log.swaps or log.dropouts or log.losses)
    light, conf, log = apply_noise(clean, FPS, NoiseConfig.light(), np.random.default_rng(0))
    assert np.all(conf == 1.0) and 0.004 < np.std(light - clean) < 0.02
    _, conf, log = apply_noise(clean, FPS, NoiseConfig.full(), np.random.default_rng(0))
    assert log.dropouts and np.any(conf == 0.0)


# -- determinism -------------------------------------------------------------------------------------


def test_deterministic_for_a_seed(creature: Creature) -> None:
    def all_takes(seed: int) -> list[Performance]:
        d = takes.designer_takes(creature, PRESETS["designer"], np.random.default_rng(seed))
        return [
            *d.values(),
            takes.naive_user_take(creature, "walk", PRESETS["child"],
                                  np.random.default_rng(seed), tempo=1.2, yaw_deg=-20),
            takes.free_motion_take(PRESETS["broad"], 20.0, np.random.default_rng(seed)),
            takes.rest_take(PRESETS["slim"], 5.0, np.random.default_rng(seed)),
        ]

    a, b, c = all_takes(11), all_takes(11), all_takes(12)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.positions, y.positions)
        np.testing.assert_array_equal(x.conf, y.conf)
    assert not np.array_equal(a[-2].positions, c[-2].positions, equal_nan=True)


# -- CLI ---------------------------------------------------------------------------------------------


def test_cli_writes_readable_recordings(
    creature: Creature, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from protocol.frames import Skeleton
    from protocol.recording import RecordingReader
    from services.cli import synth_cmd

    monkeypatch.setattr(synth_cmd, "_load_creature", lambda name: creature)
    parser = argparse.ArgumentParser()
    synth_cmd.register(parser.add_subparsers(dest="command"))

    def run(*argv: str) -> int:
        args = parser.parse_args(list(argv))
        return int(args.func(args))

    def read(path: Path) -> list[Skeleton]:
        with RecordingReader(path) as reader:
            out = []
            for topic, _, frame in reader.frames():
                assert topic == "capture.skeleton" and isinstance(frame, Skeleton)
                out.append(frame)
            return out

    assert run("synth", "designer", "testbeast", "-o", str(tmp_path / "d")) == 0
    for clip in creature.clips:
        frames = read(tmp_path / "d" / f"testbeast-{clip.name}.mcap")
        expected = clip.num_frames * (1 if clip.role == "rom" else 4)
        assert len(frames) == expected
    rec = Performance.from_frames(read(tmp_path / "d" / "testbeast-rom.mcap"))
    again = takes.designer_takes(creature, PRESETS["designer"], np.random.default_rng(0))["rom"]
    np.testing.assert_allclose(rec.positions, again.positions)

    user = tmp_path / "user.mcap"
    assert run("synth", "user", "testbeast", "walk", "-o", str(user), "--body", "tall",
               "--tempo", "1.2", "--seed", "3", "--yaw", "20", "--distance", "3") == 0
    frames = read(user)
    assert len(frames) == 150
    torso = np.median([fr.pos[3 * INDEX["torso"] + 2] for fr in frames])
    assert torso == pytest.approx(3.0, abs=0.1)
    with RecordingReader(user) as reader:
        meta = reader.info().metadata
    assert meta["tempo"] == "1.2" and meta["body"] == "tall" and meta["seed"] == "3"

    free = tmp_path / "free.mcap"
    assert run("synth", "free", "-o", str(free), "--seconds", "4") == 0
    assert len(read(free)) == 120
    rest = tmp_path / "rest.mcap"
    assert run("synth", "rest", "-o", str(rest), "--seconds", "2") == 0
    assert len(read(rest)) == 60


REPRESENTATIVE = {"arm": "hand", "shoulder": "shoulder", "leg": "foot", "hip": "hip",
                  "head": "head", "torso": "torso"}


@pytest.mark.parametrize("key", sorted(motion.MOVEMENTS))
def test_every_movement_moves_its_tagged_joint_monotonically(key: tuple[str, str]) -> None:
    """Each movement moves the region's joint clearly, and the two signs go opposite ways."""
    region, axis = key
    side = "right" if region in ("arm", "shoulder", "leg", "hip") else ""
    joint = INDEX[f"{side}_{REPRESENTATIVE[region]}" if side else REPRESENTATIVE[region]]
    s = np.linspace(-1.0, 1.0, 41)
    pose = Pose.rest(len(s))
    motion.add_movement(pose, motion.Mimic("d", region, side, axis), s)
    pos = PRESETS["designer"].positions(pose)

    def good(track: np.ndarray) -> bool:
        rest = track[20]
        if np.linalg.norm(track[-1] - rest) < 0.04 or np.linalg.norm(track[0] - rest) < 0.03:
            return False
        direction = track[-1] - track[0]
        proj = (track - rest) @ direction / np.linalg.norm(direction)
        # Monotonic along the main direction, and nearly linear in s.
        return bool(np.all(np.diff(proj) > -1e-3) and np.corrcoef(s, proj)[0, 1] > 0.95)

    # The mapping reads a marker in absolute or in root coordinates (paper Table 3): one will do.
    absolute = pos[:, joint]
    relative = absolute - pos[:, INDEX["torso"]]
    assert good(absolute) or good(relative), key
