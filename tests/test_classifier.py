"""Motion classifier (paper 4.2.2), its numpy SVM, the queue rule (section 5) and the evaluation."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from puppetry.classify.queues import CycleQueues
from puppetry.classify.svm import SvmDecision
from puppetry.creatures import load_creature
from puppetry.design.classifier import (
    NONE,
    ClassifierConfig,
    FeatureExtractor,
    FeatureSettings,
    MotionClassifier,
    body_scale,
    train_classifier,
)
from puppetry.design.evaluate import (
    evaluate,
    frame_labels,
    load_labels,
    naive_session,
    onset_offset_latencies,
    table5_takes,
)
from puppetry.features.kinematics import to_root
from puppetry.human import INDEX, PARENT_INDEX
from puppetry.synth import (
    NoiseConfig,
    designer_cycle_takes,
    naive_user_take,
    preset,
    rest_take,
)

FPS = 30.0


def _designer(name: str, seed: int = 1, seconds: float = 10.0):
    cr = load_creature(name)
    return (cr, *designer_cycle_takes(cr, seed, seconds))


_CACHE: dict[tuple[str, str], tuple[object, MotionClassifier]] = {}


def _trained(name: str, recipe: str) -> tuple[object, MotionClassifier]:
    key = (name, recipe)
    if key not in _CACHE:
        cr, takes, rest = _designer(name)
        clf = train_classifier(takes, rest, FPS, ClassifierConfig(recipe=recipe),
                               np.random.default_rng(2))
        _CACHE[key] = (cr, clf)
    return _CACHE[key]


# -- features ---------------------------------------------------------------------------------


@pytest.mark.parametrize("recipe", ["paper", "robust"])
def test_online_features_equal_batch_with_missing_joints(recipe: str) -> None:
    cr = load_creature("spider")
    take = naive_user_take(cr, "walk", preset("child"), np.random.default_rng(4), seconds=4.0)
    pos = take.positions.copy()
    pos[:3, 5] = np.nan  # a joint missing from the very start
    pos[40:50] = np.nan  # a tracking loss
    assert np.isnan(pos).any()
    settings = FeatureSettings.from_config(ClassifierConfig(recipe=recipe), FPS)
    ext = FeatureExtractor(settings, reference_scale=4.2)
    ext.calibrate(rest_take(preset("child"), 2.0, np.random.default_rng(5)).positions)
    batch = ext.transform(pos)
    ext.reset()
    online = np.stack([ext.step(p) for p in pos])
    assert batch.shape == (pos.shape[0], settings.dim)
    assert np.all(np.isfinite(batch))
    np.testing.assert_allclose(online, batch, rtol=0, atol=1e-9)
    # paper: pos, vel, acc; robust: + window mean, std and axis shares
    assert settings.dim == (135 if recipe == "paper" else 288)


def test_robust_features_are_body_size_invariant() -> None:
    # A performer twice the size doing the same thing, calibrated on their own rest take,
    # gets the designer's features: the size normalisation is exact for uniform scaling.
    cr = load_creature("mammoth")
    take = naive_user_take(cr, "walk", preset("designer"), np.random.default_rng(6),
                           seconds=3.0, noise=None).positions
    rest = rest_take(preset("designer"), 2.0, np.random.default_rng(7)).positions
    settings = FeatureSettings.from_config(ClassifierConfig(recipe="robust"), FPS)
    ref = FeatureExtractor(settings, body_scale(rest))
    ref.calibrate(rest)
    big = FeatureExtractor(settings, body_scale(rest))
    big.calibrate(rest * 2.0)
    assert big.performer_scale == pytest.approx(2.0 * ref.performer_scale)
    np.testing.assert_allclose(big.transform(take * 2.0), ref.transform(take), atol=1e-9)
    # The paper recipe has no such normalisation: its positions double.
    paper = FeatureExtractor(FeatureSettings.from_config(ClassifierConfig(recipe="paper"), FPS))
    assert not np.allclose(paper.transform(take * 2.0), paper.transform(take), atol=1e-3)



def test_axis_shares_tell_a_side_to_side_hand_from_a_forward_one_at_any_amplitude() -> None:
    # A wave and a knock move the same hand at the same place; only the direction differs.
    rest = rest_take(preset("designer"), 2.0, np.random.default_rng(3)).positions
    settings = FeatureSettings.from_config(ClassifierConfig(recipe="robust"), FPS)
    assert settings.axis_share and "share" in settings.kinds()
    names = settings.names()
    hand = INDEX["right_hand"]
    t = np.arange(90) / FPS
    shares = {}
    for axis, amp in ((0, 0.08), (0, 0.2), (2, 0.08), (2, 0.2)):
        take = np.repeat(rest[:1], t.size, axis=0).copy()
        take[:, hand, axis] += amp * np.sin(2 * np.pi * 1.5 * t)
        ext = FeatureExtractor(settings, body_scale(rest))
        ext.calibrate(rest)
        f = ext.transform(take)[-1]
        ext.reset()
        assert np.allclose([ext.step(p) for p in take][-1], f, atol=1e-9)
        shares[axis, amp] = np.array([f[names.index(f"share:right_hand:{a}")] for a in "xyz"])
        still = [f[names.index(f"share:left_hand:{a}")] for a in "xyz"]
        assert max(still) < 1e-6  # a still joint shares nothing
    for amp in (0.08, 0.2):
        side, fwd = shares[0, amp], shares[2, amp]
        assert side[0] > 0.6 and side[2] < 0.05, side
        assert fwd[2] > 0.6 and fwd[0] < 0.05, fwd
    # amplitude moves a share only through the denominator's 3 cm floor: 0.65 at 8 cm, 0.82
    # at 20 cm, while the direction moves it from about 0 to there
    assert abs(shares[0, 0.2][0] - shares[0, 0.08][0]) < 0.2


def test_none_bias_shifts_only_the_none_pairs_and_never_turns_a_cycle_into_none() -> None:
    cr, takes, rest = _designer("mammoth")
    plain = train_classifier(takes, rest, FPS, ClassifierConfig(none_bias=0.0), np.random.default_rng(2))
    biased = train_classifier(takes, rest, FPS, ClassifierConfig(none_bias=0.5), np.random.default_rng(2))
    k = plain.num_classes  # None is libsvm class 0: its K pairs come first
    assert int(plain.svm.classes[0]) == NONE
    np.testing.assert_array_equal(biased.svm.support_vectors, plain.svm.support_vectors)
    np.testing.assert_allclose(biased.svm.intercept[:k], plain.svm.intercept[:k] - 0.5, atol=1e-12)
    np.testing.assert_array_equal(biased.svm.intercept[k:], plain.svm.intercept[k:])
    take = naive_user_take(cr, "ear_flap", preset("child"), np.random.default_rng(4), seconds=6.0).positions
    free = rest_take(preset("child"), 6.0, np.random.default_rng(5)).positions
    both = np.concatenate([take, free])
    p, b = plain.predict(both), biased.predict(both)
    assert np.all(b[p >= 0] >= 0)  # a cycle stays a cycle
    assert np.sum(b == NONE) < np.sum(p == NONE)  # and some None frames become cycles
    assert biased.info["config"]["none_bias"] == 0.5
    # the dial without refitting: the stored model set back to 0 is the model fitted at 0
    again = MotionClassifier.from_arrays(biased.to_arrays())
    assert again.none_bias == 0.5
    again.set_none_bias(0.0)
    np.testing.assert_allclose(again.svm.intercept, plain.svm.intercept, atol=1e-12)
    np.testing.assert_array_equal(again.predict(both), p)
    assert MotionClassifier.from_arrays(again.to_arrays()).none_bias == 0.0
    for bad in (math.nan, math.inf, 6.0):
        with pytest.raises(ValueError, match="none_bias"):
            again.set_none_bias(bad)
    # the recipe refuses the same values before any training (a DESIGN.toml typo, say)
    for name in ("none_bias", "enrolled_none_bias"):
        for bad_value in (math.nan, -math.inf, 6.0, True, "0.3"):
            with pytest.raises(ValueError, match=f"{name} must be a number within"):
                ClassifierConfig(**{name: bad_value})


def test_pair_corr_features_online_equal_batch_and_see_antiphase() -> None:
    cr = load_creature("dinosaur")
    take = naive_user_take(cr, "walk", preset("tall"), np.random.default_rng(11), seconds=4.0)
    settings = FeatureSettings.from_config(ClassifierConfig(recipe="robust", pair_corr=True), FPS)
    assert settings.dim == 270 + 18 and len(settings.names()) == settings.dim
    ext = FeatureExtractor(settings, reference_scale=4.2)
    ext.calibrate(rest_take(preset("tall"), 2.0, np.random.default_rng(12)).positions)
    batch = ext.transform(take.positions)
    ext.reset()
    online = np.stack([ext.step(p) for p in take.positions])
    np.testing.assert_allclose(online, batch, rtol=0, atol=1e-9)
    # A gait swings the feet in antiphase (forward-backward): their z correlation is negative;
    # standing (sensor jitter, sway) shows no such antiphase.
    col = settings.names().index("corr:left_foot:z")
    assert np.median(batch[30:, col]) < -0.3
    still = ext.transform(rest_take(preset("tall"), 3.0, np.random.default_rng(13)).positions)
    assert np.median(still[30:, col]) > -0.1


def _augmented_pair(**option: float) -> tuple[np.ndarray, np.ndarray]:
    """One random body (T, 15, 3; torso at 0) replayed by ``_augment`` without tempo, gain,
    jitter, common-mode jitter or limb offsets, and again with the one ``option`` set (same
    random draws before it)."""
    from puppetry.design.classifier import _augment

    body = np.random.default_rng(3).normal(0.0, 0.2, (120, 15, 3))
    body[:, INDEX["torso"]] = 0.0
    rest = np.zeros((15, 3))
    quiet = {"augment_common_m": 0.0, "augment_offset_m": 0.0}
    out = []
    for extra in ({}, option):
        cfg = ClassifierConfig(recipe="robust", augment_jitter_m=0.0, augment_amplitude=(1.0, 1.0),
                               **{**quiet, **extra})
        out.append(_augment(body, rest, cfg, FPS, np.random.default_rng(5), tempo=False)[0])
    return out[0], out[1]


def test_common_mode_jitter_moves_every_joint_alike_and_leaves_the_torso() -> None:
    """``augment_common_m`` is the torso's sensor jitter as body coordinates see it: one
    offset for every other joint, none for the torso, and nothing at all when it is 0."""
    plain, jittered = _augmented_pair(augment_common_m=0.05)
    moved = jittered - plain
    assert np.all(jittered[:, INDEX["torso"]] == 0.0)
    others = [j for j in range(15) if j != INDEX["torso"]]
    # Alike for every joint (the short joint holds of the augmentation aside) ...
    spread = np.median(np.abs(moved[:, others] - moved[:, others[:1]]), axis=(0, 1))
    assert np.all(spread < 1e-12)
    # ... and of the size asked for (uniform sd up to 5 cm; this draw is well above 0).
    assert 0.003 < float(np.std(moved[:, others[0]])) < 0.08
    assert ClassifierConfig(recipe="paper").augment_common_m == 0.0


def test_limb_offsets_shift_each_limb_for_the_whole_take_and_leave_the_trunk() -> None:
    """``augment_offset_m``: each hand and foot of a variant is shifted by its own constant
    offset, its elbow or knee by half of it; the torso, head, neck, shoulders and hips stay,
    and 0 adds nothing."""
    plain, shifted = _augmented_pair(augment_offset_m=0.06)
    moved = np.median(shifted - plain, axis=0)  # the short joint holds aside
    assert np.allclose(np.median(np.abs(shifted - plain - moved), axis=0), 0.0)  # constant
    for side in ("left", "right"):
        for mid, end in (("elbow", "hand"), ("knee", "foot")):
            o = moved[INDEX[f"{side}_{end}"]]
            assert 0.0 < float(np.linalg.norm(o)) < 0.5
            assert np.allclose(moved[INDEX[f"{side}_{mid}"]], 0.5 * o)
    limbs = {moved[INDEX[f"{s}_{e}"]].tobytes() for s in ("left", "right") for e in ("hand", "foot")}
    assert len(limbs) == 4  # every limb its own offset
    for still in ("torso", "head", "neck", "left_shoulder", "right_shoulder", "left_hip", "right_hip"):
        assert np.all(moved[INDEX[still]] == 0.0)
    # An option, off in both recipes (measured: within the training seeds' noise on real
    # people, two points off the synthetic shark).
    assert ClassifierConfig(recipe="robust").augment_offset_m == 0.0
    assert ClassifierConfig(recipe="paper").augment_offset_m == 0.0


def test_still_pose_scale_weighs_down_only_the_still_joints_positions() -> None:
    """``still_pose_scale``: the joints no cycle moves are found from the cycle takes, and only
    their position features (``pos``, ``mean``) get the larger standardization scale; their
    motion features and every moving joint's keep theirs. Off (1) in both recipes."""
    from puppetry.design.classifier import _still_joints
    from puppetry.human import JOINTS

    body = np.zeros((90, 15, 3))
    body[:, INDEX["right_hand"], 0] = 0.2 * np.sin(np.linspace(0.0, 12.0, 90))  # a wave
    body[:, INDEX["right_elbow"], 0] = 0.1 * np.sin(np.linspace(0.0, 12.0, 90))
    body += np.random.default_rng(1).normal(0.0, 0.005, body.shape)  # sensor noise
    still = _still_joints([body])
    assert [JOINTS[j] for j in np.flatnonzero(~still)] == ["right_elbow", "right_hand"]
    other = body.copy()  # a second cycle moving the left hand: a joint one cycle moves moves
    other[:, INDEX["left_hand"]], other[:, INDEX["right_hand"]] = body[:, INDEX["right_hand"]], 0.0
    moving = sorted(JOINTS[j] for j in np.flatnonzero(~_still_joints([body, other])))
    assert moving == ["left_hand", "right_elbow", "right_hand"]

    _, takes, rest = _designer("spider")
    scales = {}
    for k in (1.0, 2.0):
        cfg = ClassifierConfig(recipe="robust", still_pose_scale=k, c_grid=(3.0,), gamma_grid=(1.0,))
        clf = train_classifier(takes, rest, FPS, cfg, np.random.default_rng(2))
        scales[k] = clf.svm.scale
    names = clf.settings.names()
    still_names = clf.info["still_joints"]
    assert still_names and "torso" in still_names
    ratio = scales[2.0] / scales[1.0]
    for i, n in enumerate(names):
        kind, joint = n.split(":")[:2]
        want = 2.0 if kind in ("pos", "mean") and joint in still_names else 1.0
        assert ratio[i] == pytest.approx(want), n
    assert ClassifierConfig(recipe="robust").still_pose_scale == 1.0
    assert ClassifierConfig(recipe="paper").still_pose_scale == 1.0
    for bad in (0.0, -2.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="still_pose_scale must be finite and greater than 0"):
            ClassifierConfig(still_pose_scale=bad)
    for bad in (-0.01, float("nan")):
        with pytest.raises(ValueError, match="augment_offset_m must be finite and 0 or more"):
            ClassifierConfig(augment_offset_m=bad)


def test_ignore_joints_takes_the_named_body_parts_out_of_the_decision() -> None:
    """``ignore_joints``: every feature of the named joints (groups or joint names) gets the
    standardization scale times IGNORE_SCALE, nothing else changes, and a performer's knees
    and feet then neither veto nor trigger a cycle: decisions on a take whose legs move
    arbitrarily are those on the same take with the legs as the designer's. Names are checked."""
    from puppetry.design.classifier import IGNORE_SCALE, JOINT_GROUPS

    _, takes, rest = _designer("mammoth")
    fitted = {}
    for ignore in ((), ("legs", "head")):
        cfg = ClassifierConfig(recipe="robust", ignore_joints=ignore, c_grid=(3.0,), gamma_grid=(1.0,))
        fitted[ignore] = train_classifier(takes, rest, FPS, cfg, np.random.default_rng(2))
    plain, blind = fitted[()], fitted[("legs", "head")]
    ignored = set(JOINT_GROUPS["legs"]) | {"head", "neck"}
    assert set(blind.info["ignored_joints"]) == ignored and plain.info["ignored_joints"] == []
    ratio = blind.svm.scale / plain.svm.scale
    for i, n in enumerate(blind.settings.names()):
        assert ratio[i] == pytest.approx(IGNORE_SCALE if n.split(":")[1] in ignored else 1.0), n

    take = np.concatenate(list(takes.values()))
    kicked = take.copy()
    t = np.arange(len(take)) / FPS
    for j, phase in ((INDEX["left_knee"], 0.0), (INDEX["right_foot"], 1.0), (INDEX["left_foot"], 2.0)):
        kicked[:, j, 0] += 0.25 * np.sin(2.0 * np.pi * 1.3 * t + phase)  # legs kicking about
        kicked[:, j, 2] += 0.15
    changed = {}
    for name, clf in (("plain", plain), ("blind", blind)):
        clf.calibrate(rest)
        changed[name] = float(np.mean(clf.predict(take) != clf.predict(kicked)))
    assert changed["blind"] <= 0.01 and changed["plain"] >= 0.05, changed

    assert ClassifierConfig(recipe="robust").ignore_joints == ()
    assert ClassifierConfig(recipe="paper").ignore_joints == ()
    assert ClassifierConfig(ignore_joints="legs").ignore_joints == ("legs",)  # TOML: a string too
    with pytest.raises(ValueError, match="unknown joint or group 'legz'"):
        ClassifierConfig(ignore_joints=("legz",))
    with pytest.raises(ValueError, match="no joint but the torso"):
        ClassifierConfig(ignore_joints=("legs", "arms", "head"))


def test_near_miss_turns_only_the_moving_joints_motion_about_its_mean() -> None:
    """A near miss swaps the plane's two axes of each moving joint's motion about the joint's
    mean over the take (a wave side to side becomes a knock forward and back at the same
    place); the joints the take does not move stay exactly as they were."""
    from puppetry.design.classifier import near_miss

    t = np.linspace(0.0, 12.0, 90)
    body = np.zeros((90, 15, 3))
    body[:, :, 1] = 0.5  # every joint half a metre up, so the means are not zero
    hand, elbow = INDEX["right_hand"], INDEX["right_elbow"]
    body[:, hand, 0] += 0.3 + 0.2 * np.sin(t)  # the wave: side to side
    body[:, elbow, 0] += 0.1 * np.sin(t)
    body += np.random.default_rng(1).normal(0.0, 0.002, body.shape)
    for plane, axes in (("xz", (0, 2)), ("xy", (0, 1))):
        out = near_miss(body, plane)
        for j in (hand, elbow):
            np.testing.assert_allclose(out[:, j].mean(axis=0), body[:, j].mean(axis=0), atol=1e-12)
            dev, turned = body[:, j] - body[:, j].mean(axis=0), out[:, j] - out[:, j].mean(axis=0)
            np.testing.assert_allclose(turned[:, axes[1]], dev[:, axes[0]], atol=1e-12)
            np.testing.assert_allclose(turned[:, axes[0]], dev[:, axes[1]], atol=1e-12)
        others = [j for j in range(15) if j not in (hand, elbow)]
        np.testing.assert_array_equal(out[:, others], body[:, others])
    assert np.std(near_miss(body, "xz")[:, hand, 2]) > 0.1  # it now moves forward and back


def test_near_miss_none_keeps_the_cycles_and_rejects_them_turned() -> None:
    """``near_miss_none``: the cycle takes turned to another direction join None. Another
    session of the designer's cycles is still recognised as well as without it, and the same
    session turned (the same limbs at the same place, moving another way) falls into None far
    more often. Off (empty) in both recipes; planes are checked by name. (Without the template
    gate, which rejects turned motions by itself: test_template_gate_vetoes_a_near_miss_...)"""
    from puppetry.design.classifier import near_miss

    _, takes, rest = _designer("mammoth")
    _, later, _ = _designer("mammoth", seed=7, seconds=6.0)
    recall, rejected, generated = {}, {}, {}
    for planes in ((), ("xz",)):
        cfg = ClassifierConfig(recipe="robust", near_miss_none=planes, c_grid=(3.0,), gamma_grid=(1.0,),
                               template_gate=False)
        clf = train_classifier(takes, rest, FPS, cfg, np.random.default_rng(2))
        clf.calibrate(rest)
        recall[planes] = [float(np.mean(clf.predict(later[c]) == k)) for k, c in enumerate(clf.classes)]
        rejected[planes] = float(np.mean([np.mean(clf.predict(near_miss(later[c], "xz")) == NONE)
                                          for c in clf.classes]))
        generated[planes] = clf.info["n_generated"] + clf.info["n_generated_dropped"]
    np.testing.assert_allclose(recall[("xz",)], recall[()], atol=0.02)
    assert min(recall[("xz",)]) >= 0.9, recall
    assert rejected[("xz",)] >= rejected[()] + 0.2, rejected
    assert generated[("xz",)] > generated[()]
    assert ClassifierConfig(recipe="robust").near_miss_none == ()
    assert ClassifierConfig(recipe="paper").near_miss_none == ()
    assert ClassifierConfig(near_miss_none="xz").near_miss_none == ("xz",)
    with pytest.raises(ValueError, match="near_miss_none: unknown plane 'xx'"):
        ClassifierConfig(near_miss_none=("xz", "xx"))


def test_none_augment_replays_the_none_takes_as_variants_worth_one_take_more() -> None:
    """``none_augment``: the designer's none takes also come as augmented variants (as the
    cycle takes do), together as many frames again as the take itself."""
    from puppetry.synth import free_motion_take

    _, takes, rest = _designer("dinosaur")
    free = free_motion_take(preset("designer"), 12.0, np.random.default_rng(4)).positions
    kept = {}
    for on in (False, True):
        cfg = ClassifierConfig(recipe="robust", none_augment=on, gesture_takes=0,
                               generated_ratio=50.0, c_grid=(3.0,), gamma_grid=(1.0,))
        clf = train_classifier(takes, rest, FPS, cfg, np.random.default_rng(2), none_takes=[free])
        kept[on] = clf.info["n_generated"] + clf.info["n_generated_dropped"]
    assert 1.8 * kept[False] <= kept[True] <= 2.2 * kept[False], kept
    assert ClassifierConfig(recipe="robust").none_augment
    assert not ClassifierConfig(recipe="paper").none_augment


def test_gesture_none_motion_keeps_bones_and_moves_arms() -> None:
    from puppetry.design.classifier import _gestures

    rest = rest_take(preset("designer"), 1.0, np.random.default_rng(14), noise=NoiseConfig.none())
    r0 = np.median(to_root(rest.positions), axis=0)
    x = _gestures(r0, 240, FPS, np.random.default_rng(15))
    for child, parent in enumerate(PARENT_INDEX):
        if parent >= 0:
            length = np.linalg.norm(x[:, child] - x[:, parent], axis=-1)
            np.testing.assert_allclose(length, np.linalg.norm(r0[child] - r0[parent]), atol=1e-9)
    legs = [INDEX[f"{s}_{j}"] for s in ("left", "right") for j in ("hip", "knee", "foot")]
    np.testing.assert_allclose(x[:, legs], np.broadcast_to(r0[legs], x[:, legs].shape))
    hands = [INDEX["left_hand"], INDEX["right_hand"]]
    assert np.max(np.linalg.norm(x[:, hands] - r0[hands], axis=-1)) > 0.15


def test_old_arrays_without_new_keys_still_load() -> None:
    # Arrays written before the pair features existed have no "pair_corr" key (and no such
    # block: a classifier trained without it, as the robust recipe was until session 7).
    cr, takes, rest = _designer("dinosaur")
    clf = train_classifier(takes, rest, FPS, ClassifierConfig(recipe="robust", pair_corr=False),
                           np.random.default_rng(2))
    d = clf.to_arrays()
    d.pop("pair_corr")
    back = MotionClassifier.from_arrays(d)
    assert not back.settings.pair_corr
    take = naive_user_take(cr, "run", preset("child"), np.random.default_rng(16), seconds=2.0)
    np.testing.assert_array_equal(back.predict(take.positions), clf.predict(take.positions))

def test_motion_gate_only_removes_cycles_where_their_joints_stand_still() -> None:
    cr, trained = _trained("dinosaur", "robust")
    # The motion gate alone (the template gate, after it, has its own tests).
    d = {k: v for k, v in trained.to_arrays().items() if not k.startswith("template_")}
    clf = MotionClassifier.from_arrays(d)  # a copy: the cached one stays uncalibrated
    assert clf.gate_joints is not None and clf.gate_min is not None
    assert clf.gate_joints.shape == (clf.num_classes, 15) and clf.gate_joints.any(axis=1).all()
    assert np.all(clf.gate_min > 0)
    ungated = MotionClassifier.from_arrays({k: v for k, v in d.items() if not k.startswith("gate_")})
    assert ungated.gate_joints is None  # profiles made before the gate load without one
    rng = np.random.default_rng(21)
    user = preset("tall")
    rest = rest_take(user, 1.0, rng, fps=FPS).positions
    # Standing, with sensor noise and a slow sway: whatever the SVM reads, no cycle.
    still = rest_take(user, 6.0, rng, fps=FPS, noise=NoiseConfig.light()).positions
    still = still + 0.02 * np.sin(np.linspace(0, 6 * np.pi, still.shape[0]))[:, None, None]
    runs = naive_user_take(cr, "run", user, rng, seconds=4.0).positions
    for c in (clf, ungated):
        c.calibrate(rest)
    for take in (still, runs):
        feats = clf.features.transform(take)
        g, u = clf.decide(feats), ungated.decide(feats)
        kept = g >= 0
        np.testing.assert_array_equal(g[kept], u[kept])  # the gate never adds or swaps a class
        amp = clf.motion_amplitude(feats)
        for t in np.flatnonzero(u != g):  # and removes only where the cycle's joints are still
            assert g[t] == -1 and amp[t, clf.gate_joints[u[t]]].sum() < clf.gate_min[u[t]]
        # the live path's per-frame gate is the batch gate
        assert [clf.gate_one(f, int(x)) for f, x in zip(feats, u)] == g.tolist()
    assert np.all(clf.predict(still)[clf.features.warmup:] == -1)
    # Until the summary window is full (a take from its first frame) the SVM decides alone,
    # and the live path agrees frame by frame.
    w = clf.settings.summary_frames
    np.testing.assert_array_equal(clf.predict(runs)[: w - 1], ungated.predict(runs)[: w - 1])
    clf.reset()
    assert [clf.step(p) for p in runs] == clf.predict(runs).tolist()
    run = clf.classes.index("run")
    assert np.mean(clf.predict(runs) == run) >= np.mean(ungated.predict(runs) == run) - 0.05
    bad = dict(d, gate_min=-np.asarray(d["gate_min"]))
    with pytest.raises(ValueError, match="gate_min"):
        MotionClassifier.from_arrays(bad)


# -- SVM from arrays -----------------------------------------------------------------------------


def test_svm_decision_equals_sklearn_multiclass_and_binary() -> None:
    cr, clf = _trained("dinosaur", "robust")
    take = naive_user_take(cr, "run", preset("tall"), np.random.default_rng(8), seconds=4.0)
    feats = clf.features.transform(take.positions)
    rng = np.random.default_rng(9)
    feats = np.concatenate([feats, feats + rng.normal(0, 0.3, feats.shape) * clf.svm.scale])
    z = (feats - clf.svm.mean) / clf.svm.scale
    ref = clf.sklearn_model.predict(z)
    assert len(set(ref.tolist())) >= 2  # a meaningful comparison needs several classes
    # the trained model's intercepts carry the recipe's none_bias; scikit-learn's do not
    plain = SvmDecision.from_sklearn(clf.sklearn_model, clf.svm.mean, clf.svm.scale)
    np.testing.assert_array_equal(plain.predict(feats), ref)
    # one frame at a time, as at runtime
    assert [int(plain.predict(f)) for f in feats[:50]] == ref[:50].tolist()

    # binary: scikit-learn flips the public signs; SvmDecision must undo that
    from sklearn.svm import SVC

    x = rng.normal(size=(200, 5))
    y = (x[:, 0] + 0.5 * x[:, 1] ** 2 > 0.3).astype(int) * 2 - 1  # labels -1 / 1
    svc = SVC(C=3.0, gamma=0.4).fit(x, y)
    xt = rng.normal(size=(500, 5))
    np.testing.assert_array_equal(SvmDecision.from_sklearn(svc).predict(xt), svc.predict(xt))


def test_arrays_roundtrip_without_pickle() -> None:
    cr, clf = _trained("dinosaur", "robust")
    d = clf.to_arrays()
    for k, v in d.items():
        assert isinstance(v, (np.ndarray, list, str, float, int)), k
        if isinstance(v, np.ndarray):
            assert v.dtype != object, k
    # through numpy's own format with pickling refused
    import io

    buf = io.BytesIO()
    np.savez(buf, **{k: np.asarray(v) for k, v in d.items()})
    buf.seek(0)
    with np.load(buf, allow_pickle=False) as z:
        back = MotionClassifier.from_arrays({k: z[k] for k in z.files})
    assert back.classes == clf.classes and back.recipe == "robust"
    take = naive_user_take(cr, "walk", preset("short"), np.random.default_rng(10), seconds=3.0)
    np.testing.assert_array_equal(back.predict(take.positions), clf.predict(take.positions))
    # online decisions equal batch decisions
    back.reset()
    online = [back.step(p) for p in take.positions]
    assert online == back.predict(take.positions).tolist()


def test_training_records_its_time_and_cv() -> None:
    # The time budget lives in bench/bench_design_fit.py; here only that it is measured.
    _, clf = _trained("spider", "robust")
    info = clf.info
    assert info["train_s"] > 0.0
    assert set(info["cv_scores"]) and info["C"] in (3.0, 30.0)
    assert clf.num_classes == 3 and sorted(clf.svm.classes.tolist()) == [NONE, 0, 1, 2]


def test_grid_search_threads_give_the_same_classifier() -> None:
    # The grid search's fits run on a thread pool; the result may not depend on how many.
    _, takes, rest = _designer("spider")
    one, two = (train_classifier(takes, rest, FPS, ClassifierConfig(), np.random.default_rng(2), workers=w)
                for w in (1, 2))
    assert len(one.info["cv_scores"]) == 6 and one.info["cv_scores"] == two.info["cv_scores"]
    for name in ("support_vectors", "dual_coef", "intercept"):
        assert np.array_equal(getattr(one.svm, name), getattr(two.svm, name))
    with pytest.raises(ValueError, match="workers must be at least 1"):
        train_classifier(takes, rest, FPS, ClassifierConfig(), np.random.default_rng(2), workers=0)


# -- accuracy on unseen naive users ----------------------------------------------------------


@pytest.mark.parametrize("name", ["dinosaur", "mammoth", "shark", "spider"])
def test_robust_recipe_generalises_to_naive_users(name: str) -> None:
    cr, clf = _trained(name, "robust")
    ev = None
    for i, body in enumerate(("child", "broad")):
        s = naive_session(cr, body, np.random.default_rng(200 + i))
        clf.calibrate(s.rest)
        e = evaluate(clf, s.positions, s.segments)
        ev = e if ev is None else ev.merged(e)
    assert ev is not None
    # Measured (bench, 3 designers x 10 users, sessions with transitions): raw class accuracy
    # 86-93 %, fast queue rule 86-91 % with mean onset 0.26-0.37 s and offset 0.34-0.47 s;
    # here 2 users, with margin.
    assert ev.class_accuracy("raw") >= 70.0, ev.format_text()
    assert ev.class_accuracy("fast") >= 70.0, ev.format_text()
    on, off = ev.mean_latency("fast")
    assert on <= 0.5 and off <= 0.6, (on, off)
    diag = np.diag(ev.table_pct("raw"))
    assert np.all(diag >= 35.0), ev.format_text()  # no class lost entirely


def test_table5_protocol_takes_and_score() -> None:
    cr, clf = _trained("spider", "robust")
    takes = table5_takes(cr, "tall", np.random.default_rng(7), seconds=4.0)
    # One take per cycle, then the None take; each a single segment covering the whole take.
    labels = [s.segments[0][2] for s in takes]
    assert labels == [c.name for c in cr.cycles] + ["none"]
    for s in takes:
        assert s.positions.shape == (120, 15, 3) and len(s.segments) == 1
        assert s.segments[0][:2] == (0.0, 4.0)
        assert s.rest is takes[0].rest  # one spot, one calibration take
    ev = None
    for s in takes:
        clf.calibrate(s.rest)
        e = evaluate(clf, s.positions, s.segments)
        ev = e if ev is None else ev.merged(e)
    assert ev is not None
    # Every row of the table has its take's frames only (no transitions in this protocol).
    assert ev.counts["raw"].sum(axis=1).tolist() == [120] * 4
    # Measured (bench, 3 designers x 5 users): spider 99 %; one user here, with margin.
    assert ev.class_accuracy("raw") >= 80.0, ev.format_text()


def test_robust_recipe_beats_paper_recipe_on_other_bodies() -> None:
    cr, paper = _trained("mammoth", "paper")
    _, robust = _trained("mammoth", "robust")
    s = naive_session(cr, "child", np.random.default_rng(300))
    accs = {}
    for clf in (paper, robust):
        clf.calibrate(s.rest)
        accs[clf.recipe] = evaluate(clf, s.positions, s.segments).class_accuracy("raw")
    assert accs["robust"] >= accs["paper"] + 25.0, accs


def test_designer_recognised_by_paper_recipe() -> None:
    # The paper's recipe does work for the designer himself (Table 5's first row).
    cr, clf = _trained("spider", "paper")
    des = preset("designer")
    for c, clip in enumerate(cr.cycles):
        take = naive_user_take(cr, clip.name, des, np.random.default_rng(20 + c), style=0.0,
                               seconds=4.0, noise=NoiseConfig.light())
        d = clf.predict(take.positions)[15:]
        assert np.mean(d == c) >= 0.8, (clip.name, np.bincount(d + 1))


# -- queues ---------------------------------------------------------------------------------------


def test_paper_queue_rule_on_hand_made_sequence() -> None:
    q = CycleQueues(3, 30.0)
    assert (q.length, q.threshold, q.ramp) == (60, 30, 15)
    act, w = q.run([1] * 50 + [NONE] * 60)
    # active once the count exceeds 30: the 31st consecutive '1' (index 30)
    assert act[29] == -1 and act[30] == 1
    assert w[30] == pytest.approx(1 / 15) and w[44] == pytest.approx(1.0)
    # after 50 ones, the None decisions first push out the 10 initial zeros (count stays 50
    # up to frame 59), then one '1' a frame: count 50 - (t - 59), down to 30 at frame 79,
    # where the queue is released ("until its count drops to the threshold").
    assert act[78] == 1 and act[79] == -1
    assert np.all(w[act == -1] == 0.0)


def test_paper_queue_hysteresis_and_ties() -> None:
    # threshold below half the length: two queues can exceed it together
    q = CycleQueues(2, 10.0, length_s=1.0, threshold_s=0.3, ramp_s=0.2)  # L=10, thr=3
    act, _ = q.run([0, 0, 0, 0, 1, 1, 1, 1, 1, 1])
    assert act[3] == 0  # count 4 > 3
    # class 1 exceeds the threshold at index 7 (count 4) and later has more ones than class 0,
    # but class 0 stays active while its count (4) is above 3
    assert np.all(act[3:] == 0)
    act2, _ = q.run([NONE] * 6 + [1])
    # the window [0,0,0,...] ages out: class 0 drops to 3 -> released, class 1 (count 6) takes over
    assert act2[0] == 1


def test_queue_rule_is_rate_independent() -> None:
    seq30 = [NONE] * 20 + [0] * 70 + [NONE] * 70
    seq120 = [d for d in seq30 for _ in range(4)]
    for rule in ("paper", "fast"):
        a30, _ = CycleQueues(1, 30.0, rule=rule).run(seq30)
        a120, _ = CycleQueues(1, 120.0, rule=rule).run(seq120)
        on30, on120 = np.argmax(a30 == 0) / 30.0, np.argmax(a120 == 0) / 120.0
        off30 = (np.flatnonzero(a30 == 0)[-1] + 1) / 30.0
        off120 = (np.flatnonzero(a120 == 0)[-1] + 1) / 120.0
        assert on30 == pytest.approx(on120, abs=0.05) and off30 == pytest.approx(off120, abs=0.05)


def test_fast_rule_latency_and_false_trigger_robustness() -> None:
    q = CycleQueues(2, 30.0, rule="fast")
    act, w = q.run([NONE] * 30 + [1] * 60 + [NONE] * 60)
    onset = (np.argmax(act == 1) - 30) / 30.0
    offset = (np.flatnonzero(act == 1)[-1] + 1 - 90) / 30.0
    a = q.alpha
    # onset: the n-th '1' (frame n - 1 of the segment) is the first with 1 - (1-a)^n >= on
    n_on = math.ceil(math.log(1 - q.on) / math.log(1 - a))
    assert onset == pytest.approx((n_on - 1) / 30.0, abs=1e-9) and onset <= 0.5
    assert 0.0 < offset <= 0.5
    assert w[np.argmax(act == 1)] > 0 and w[-1] == 0.0
    # isolated wrong decisions (every third frame) never activate
    act2, _ = CycleQueues(2, 30.0, rule="fast").run([0, NONE, NONE] * 100)
    assert np.all(act2 == -1)
    # ... while the paper rule needs a full second
    act3, _ = CycleQueues(2, 30.0).run([1] * 90)
    assert np.argmax(act3 == 1) == 30


# -- evaluation --------------------------------------------------------------------------------


def test_latencies_on_hand_made_active_sequence() -> None:
    fps = 10.0
    segs = [(0.0, 1.0, "none"), (1.0, 3.0, "a"), (3.0, 4.0, "none"), (4.0, 5.0, "b")]
    active = np.full(50, -1)
    active[14:33] = 0  # class a active from 1.4 s until 3.3 s
    # class b never becomes active
    lat = onset_offset_latencies(active, segs, fps, ["a", "b"])
    assert lat["a"]["onset_s"] == [pytest.approx(0.4)]
    assert lat["a"]["offset_s"] == [pytest.approx(0.3)]
    assert lat["b"]["missed"] == [1] and lat["b"]["onset_s"] == []
    assert lat["b"]["offset_s"] == [0.0]
    # active until the very end: offset censored
    active[40:] = 1
    lat = onset_offset_latencies(active, segs, fps, ["a", "b"])
    assert lat["b"]["onset_s"] == [0.0] and lat["b"]["censored"] == [1]


def test_load_labels_csv_and_toml(tmp_path: Path) -> None:
    csv_p = tmp_path / "l.csv"
    csv_p.write_text("# a session\nstart_s,end_s,label\n0,1.5,none\n1.5,3,walk\n3,3.5,ignore\n")
    toml_p = tmp_path / "l.toml"
    toml_p.write_text(
        '[[segment]]\nstart_s = 0.0\nend_s = 1.5\nlabel = "none"\n'
        '[[segment]]\nstart_s = 1.5\nend_s = 3.0\nlabel = "walk"\n'
        '[[segment]]\nstart_s = 3.0\nend_s = 3.5\nlabel = "ignore"\n'
    )
    a, b = load_labels(csv_p), load_labels(toml_p)
    assert a == b == [(0.0, 1.5, "none"), (1.5, 3.0, "walk"), (3.0, 3.5, "ignore")]
    lab = frame_labels(a, 40, 10.0, ["walk"])
    assert lab[14] == NONE and lab[15] == 0 and lab[29] == 0 and lab[30] == -2 and lab[39] == NONE
    bad = tmp_path / "bad.csv"
    bad.write_text("from,to,what\n0,1,x\n")
    with pytest.raises(ValueError):
        load_labels(bad)


def test_evaluation_table_and_json() -> None:
    cr, clf = _trained("spider", "robust")
    s = naive_session(cr, "slim", np.random.default_rng(400), cycle_s=3.0)
    clf.calibrate(s.rest)
    ev = evaluate(clf, s.positions, s.segments)
    pct = ev.table_pct("raw")
    assert pct.shape == (4, 4)
    np.testing.assert_allclose(np.nansum(pct, axis=1), 100.0)
    assert int(ev.counts["raw"].sum()) == s.positions.shape[0]
    doc = json.loads(ev.to_json())
    assert doc["classes"] == [*clf.classes, "none"]
    assert set(doc["latency"]) == {"paper", "fast"}
    text = ev.format_text()
    assert "queue rule 'paper'" in text and "walk" in text


# -- real data ---------------------------------------------------------------------------------

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def _real(path: str):
    from puppetry.importers import load_performance

    p = DATA / path
    if not p.exists():
        pytest.fail(f"shared test data missing: {p} (expected at <repo>/../shared/data)")
    return load_performance(p, rate=30).positions


def test_real_walk_vs_idle() -> None:
    from puppetry.design.evaluate import locomotion_segments

    walk = _real("cmu-131/131_01.bvh")
    idle = _real("reactidle/000_genuine.bvh")
    segs = locomotion_segments(walk, FPS, "walk")
    t = np.arange(walk.shape[0]) / FPS
    moving = np.zeros(walk.shape[0], dtype=bool)
    for a, b, lab in segs:
        if lab == "walk":
            moving |= (t >= a + 0.5) & (t < b - 0.5)
    assert moving.sum() > 90
    clf = train_classifier({"walk": walk[moving]}, walk[:30], FPS, ClassifierConfig(recipe="robust"),
                           np.random.default_rng(3), none_takes=[idle])
    # other people idling: never a walk
    for f in ("reactidle/003_genuine.bvh", "reactidle/007_acted.bvh"):
        pos = _real(f)[:900]
        clf.calibrate(pos[:60])
        assert np.mean(clf.predict(pos) == NONE) >= 0.95, f
    # the same walker in another (slower) take: mostly recognised while walking
    test = _real("cmu-131/131_02.bvh")
    clf.calibrate(test[:30])
    ev = evaluate(clf, test, locomotion_segments(test, FPS, "walk"))
    # Measured 90 % walk recall, 48 % None (the stopping/starting margins are ignored).
    assert ev.table_pct("raw")[0, 0] >= 70.0, ev.format_text()


def test_motion_gate_of_a_cycle_take_shorter_than_the_warm_up() -> None:
    # An HDM05 repetition left alone by a held-out fold can be shorter than the extractor's
    # warm-up: the gate is taken from the frames there are (this crashed with NaN before).
    _, takes, rest = _designer("dinosaur")
    short = dict(takes, walk=takes["walk"][:10])
    clf = train_classifier(short, rest, FPS, ClassifierConfig(), np.random.default_rng(2))
    assert clf.gate_min is not None and np.all(np.isfinite(clf.gate_min)) and clf.gate_min[0] > 0
