"""The template gate (puppetry.classify.template): descriptor, training, batch and live paths,
the profile arrays."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from puppetry.classify.model import MotionClassifier
from puppetry.classify.template import (
    ARRAY_KEYS,
    RESCUE_KEYS,
    build_gate,
    descriptors,
    full_windows,
    nearest_distance,
    padded_windows,
    window_rms,
)
from puppetry.coupling import Coupler
from puppetry.creatures import load_creature
from puppetry.design.classifier import (
    ClassifierConfig,
    gate_repetitions,
    near_miss,
    train_classifier,
)
from puppetry.design.evaluate import naive_session
from puppetry.human import INDEX, NUM_JOINTS
from puppetry.profile import ProfileError, load_profile
from puppetry.synth import designer_cycle_takes, designer_takes, preset, rest_take

FPS = 30.0
PROFILE = Path(__file__).parent / "data" / "puppetry" / "mammoth.puppet"


def _designer(name: str, seed: int = 1, seconds: float = 10.0):  # as test_classifier's
    cr = load_creature(name)
    return (cr, *designer_cycle_takes(cr, seed, seconds))


@pytest.fixture(scope="module")
def mammoth() -> tuple[object, dict[str, np.ndarray], np.ndarray, MotionClassifier]:
    cr, takes, rest = _designer("mammoth")
    cfg = ClassifierConfig(c_grid=(3.0,), gamma_grid=(1.0,))
    return cr, takes, rest, train_classifier(takes, rest, FPS, cfg, np.random.default_rng(2))


def _without_gate(clf: MotionClassifier) -> MotionClassifier:
    return MotionClassifier.from_arrays({k: v for k, v in clf.to_arrays().items() if not k.startswith("template_")})


def _without_rescue(clf: MotionClassifier) -> MotionClassifier:
    """The classifier with its template gate's veto only (as profiles made before the rescue)."""
    return MotionClassifier.from_arrays({k: v for k, v in clf.to_arrays().items() if k not in RESCUE_KEYS})


# -- descriptor --------------------------------------------------------------------------------


def _hand_window(axis: int, amp: float = 0.25, w: int = 15) -> np.ndarray:
    """Two joints (6 coordinates) over w frames: a hand swinging along ``axis`` about a point,
    its elbow following at half the amplitude and a quarter period later."""
    t = np.arange(w) / FPS
    x = np.zeros((w, 2, 3))
    x[:, 0] = [0.3, 1.2, 0.1]
    x[:, 1] = [0.25, 1.0, 0.05]
    x[:, 0, axis] += amp * np.sin(2 * np.pi * 1.2 * t)
    x[:, 1, axis] += 0.5 * amp * np.sin(2 * np.pi * 1.2 * t - 0.5 * np.pi)
    x[:, 0, 1] += 0.05 * np.cos(2 * np.pi * 2.4 * t)  # a little up and down as well
    return x.reshape(1, w, 6)


def test_descriptor_ignores_where_and_how_big_but_not_which_way() -> None:
    side = _hand_window(axis=0)
    ref = descriptors(side)
    # Translation: exact (mean-centred).
    moved = side + np.array([0.4, -0.3, 1.1] * 2)
    np.testing.assert_allclose(descriptors(moved), ref, atol=1e-12)
    # Scale: exact without the RMS floor, nearly so with it for a motion of tens of centimetres.
    for k in (0.5, 2.0):
        np.testing.assert_allclose(descriptors(side * k, floor_m=1e-12), descriptors(side, floor_m=1e-12), atol=1e-9)
    scaled = float(nearest_distance(descriptors(side * 2.0), ref)[0])
    # The same motion forward and back instead of side to side (the axes swapped): far.
    forward = descriptors(_hand_window(axis=2))
    swapped = float(nearest_distance(forward, ref)[0])
    assert swapped > 1.0 and scaled < 0.1 * swapped, (scaled, swapped)
    # Time reversed: the position-velocity moments change sign (a circle drawn the other way).
    backward = float(nearest_distance(descriptors(side[:, ::-1]), ref)[0])
    assert backward > 0.3, backward
    # Euclidean distance of descriptors = Frobenius distance of the moment matrices.
    a, b = side, _hand_window(axis=2)

    def moments(x: np.ndarray) -> np.ndarray:
        c = x[0] - x[0].mean(axis=0)
        c = c / (np.sqrt(np.mean(np.sum(c * c, axis=1))) + 0.02)
        v = np.gradient(c, axis=0)
        v = v / (np.sqrt(np.mean(np.sum(v * v, axis=1))) + 1e-3)
        z = np.concatenate([c, v], axis=1)
        return z.T @ z / z.shape[0]

    assert swapped == pytest.approx(float(np.linalg.norm(moments(a) - moments(b))), rel=1e-9)


def test_build_gate_threshold_joints_and_ungated_classes() -> None:
    rng = np.random.default_rng(3)
    t = np.arange(60) / FPS
    hand = INDEX["right_hand"]

    def rep(phase: float, noise: float) -> np.ndarray:
        x = 0.01 * rng.standard_normal((t.size, NUM_JOINTS, 3))
        x[:, hand, 0] += 0.3 * np.sin(2 * np.pi * 1.1 * t + phase) + noise * rng.standard_normal(t.size)
        return x

    reps = [rep(p, 0.02) for p in (0.0, 0.7, 1.9)]
    nones = [0.01 * rng.standard_normal((90, NUM_JOINTS, 3))]
    gate, info = build_gate([reps, reps[:1], [r[:10] for r in reps]], nones, 15, 0.3, 0.95, 1.5, 0.1)
    # Class 0: only the hand moves; threshold = max(1.5 x p95 of leave-one-repetition-out, none p10).
    assert np.flatnonzero(gate.joints[0]).tolist() == [hand]
    per = [descriptors(full_windows(r[:, hand], 15)) for r in reps]
    loo = np.concatenate([nearest_distance(per[i], np.concatenate([p for j, p in enumerate(per) if j != i]))
                          for i in range(3)])
    none_d = nearest_distance(descriptors(full_windows(nones[0][:, hand], 15)), np.concatenate(per))
    assert gate.threshold[0] == pytest.approx(max(1.5 * np.quantile(loo, 0.95), np.quantile(none_d, 0.1)))
    assert gate.refs[0].shape == (3 * 46, 21) and gate.gated[0]
    # One repetition, or none as long as the window: no leave-one-out, no gate.
    assert not gate.gated[1] and not gate.gated[2] and info["threshold"][1:] == [None, None]
    far = rep(0.0, 0.02)
    far[:, hand] = far[:, hand][:, [2, 1, 0]]  # forward and back instead
    for c in (1, 2):
        assert gate.step(far[:15], c) == c  # ungated classes pass whatever comes
    assert gate.step(far[:15], 0) == -1 and gate.step(reps[1][20:35], 0) == 0
    assert (gate.checked, gate.vetoed) == (2, 1)
    # Ignored joints are never the gate's: with the hand ignored the class has no joints left
    # that move (everything else is jitter: the largest of those is the new reference).
    ignored = np.zeros(NUM_JOINTS, dtype=bool)
    ignored[hand] = True
    g2, _ = build_gate([reps], nones, 15, 0.3, 0.95, 1.5, 0.1, ignored=ignored)
    assert not g2.joints[0, hand]


def _swing(rng: np.random.Generator, phase: float, amp: float = 0.3, axis: int | np.ndarray = 0,
           joint: int = INDEX["right_hand"], n: int = 60, jitter: float = 0.005) -> np.ndarray:
    """Body coordinates (n, 15, 3): ``joint`` in a figure of eight, its main stroke along
    ``axis`` (an index, or a unit vector), every joint jittering."""
    tt = np.arange(n) / FPS
    x = jitter * rng.standard_normal((n, NUM_JOINTS, 3))
    stroke = np.eye(3)[axis] if np.ndim(axis) == 0 else np.asarray(axis, dtype=np.float64)
    x[:, joint] += amp * np.sin(2 * np.pi * 1.1 * tt + phase)[:, None] * stroke
    x[:, joint, 1] += 0.3 * amp * np.cos(2 * np.pi * 2.2 * tt + phase)  # a figure of eight
    return x


def test_rescue_thresholds_and_what_it_turns_into_a_cycle() -> None:
    """The rescue (a None decision whose window is very like a cycle's becomes it): thresholds
    from the designer's not-that-cycle windows, the motion floors (the designer's repetitions,
    the rest jitter, a performer's rest), and the decisions, batch and live alike."""
    rng = np.random.default_rng(8)
    hand, foot = INDEX["right_hand"], INDEX["left_foot"]

    def swing(phase: float, amp: float = 0.3, axis: int = 0, joint: int = hand, n: int = 60,
              jitter: float = 0.005) -> np.ndarray:
        return _swing(rng, phase, amp, axis, joint, n, jitter)

    waves = [swing(p) for p in (0.0, 0.8, 2.0)]
    kicks = [swing(p, 0.25, axis=2, joint=foot) for p in (0.3, 1.5)]
    nones = [swing(0.0, axis=2)]  # the hand forward and back: not the wave
    rest = swing(0.0, amp=0.0, n=90)
    gate, info = build_gate([waves, kicks], nones, 15, 0.3, 0.95, 1.5, 0.1, rescue_quantile=0.01,
                            rescue_motion=1.0, rescue_noise=3.0, rest=rest)
    assert gate.rescues and gate.rescue is not None and gate.rescue_rms is not None
    # Class 0's threshold: the 1st percentile of the distances to its references of the none
    # take's and the kicks' windows, on its joints (the hand).
    ref = np.concatenate([descriptors(full_windows(w[:, hand], 15)) for w in waves])
    neg = np.concatenate([
        nearest_distance(descriptors(full_windows(nones[0][:, hand], 15)), ref),
        nearest_distance(descriptors(np.concatenate([full_windows(k[:, hand], 15) for k in kicks])), ref)])
    assert gate.rescue[0] == pytest.approx(np.quantile(neg, 0.01))
    own = np.concatenate([window_rms(full_windows(w[:, hand], 15)) for w in waves])
    still = window_rms(full_windows(rest[:, hand], 15))
    assert gate.rescue_rms[0] == pytest.approx(max(np.quantile(own, 0.05), 3.0 * np.median(still)))
    assert info["rescue_threshold"][0] == round(float(gate.rescue[0]), 4)

    big = swing(0.4, amp=0.5)  # another person's wave: bigger, elsewhere
    big[:, hand] += [0.2, -0.1, 0.1]
    turned = swing(0.4, amp=0.5, axis=2)
    quiet = swing(0.0, amp=0.0, n=40)
    assert gate.step(big[20:35], -1) == 0 and gate.rescued == 1
    assert gate.step(turned[20:35], -1) == -1  # another motion of the hand
    assert gate.step(quiet[:15], -1) == -1  # standing: below the motion floor
    assert gate.step(turned[20:35], 0) == -1 and gate.vetoed == 1  # a veto is not undone
    # A performer whose sensor jitters 10 cm at rest: their "wave" of that size is noise.
    gate.calibrate(swing(0.0, amp=0.0, n=90, jitter=0.1))
    assert gate.rescue_min is not None and gate.rescue_min[0] > window_rms(big[None, 20:35, hand])[0]
    assert gate.step(big[20:35], -1) == -1
    gate.calibrate(rest)
    assert gate.step(big[20:35], -1) == 0
    holed = rest.copy()
    holed[40:45, hand] = np.nan  # a rest take with the hand missing for a moment: the floor holds
    gate.calibrate(holed)
    assert np.all(np.isfinite(gate.rescue_min)) and gate.rescue_min[0] >= gate.rescue_rms[0]
    assert gate.step(quiet[:15], -1) == -1
    gate.calibrate(rest)
    # Batch = live, frame by frame, over a take that holds all of it (decisions all None).
    take = np.concatenate([quiet, big, turned, waves[1]])
    live = [gate.step(w, -1) for w in padded_windows(take.reshape(take.shape[0], -1), 15)]
    batch = gate.apply(take, np.full(take.shape[0], -1))
    assert live == batch.tolist()
    assert np.mean(batch[40:100] == 0) > 0.8 and np.all(batch[:40] == -1)
    # (windows reaching back into the wave before it still are one)
    assert np.mean(batch[114:160] == -1) > 0.9 and np.mean(batch[174:] == 0) > 0.9


def test_rescue_threshold_counts_an_enrolled_performers_references() -> None:
    """With an enrolled performer's windows among a class's references, the rescue threshold is
    the quantile of the not-that-cycle windows' distances to *all* of them, so the designer's
    none motion is not rescued more often than the quantile says (it was: the threshold came
    from the designer's references alone, and enrolment raised false triggers)."""
    rng = np.random.default_rng(8)
    hand, foot = INDEX["right_hand"], INDEX["left_foot"]
    waves = [_swing(rng, p) for p in (0.0, 0.8, 2.0)]
    kicks = [_swing(rng, p, 0.25, axis=2, joint=foot) for p in (0.3, 1.5)]
    nones = [_swing(rng, p, axis=2, n=120) for p in (0.0, 1.0)]  # forward and back: not the wave
    # The performer's wave is slanted two thirds of the way towards forward and back: near the
    # none motion.
    slant = np.array([1.0, 0.0, 2.0]) / np.sqrt(5.0)
    mine = [_swing(rng, p, axis=slant) for p in (0.2, 1.4)]
    other = [_swing(rng, 0.5, 0.25, axis=2, joint=foot)]
    fresh = _swing(rng, 0.9, axis=slant)  # another wave of the performer's, not a reference
    args = ([waves, kicks], nones, 15, 0.3, 0.95, 1.5, 0.1)
    gate, _ = build_gate(*args, extra=[mine, other], rescue_quantile=0.01)
    plain, _ = build_gate(*args, rescue_quantile=0.01)
    assert gate.rescue is not None and plain.rescue is not None
    np.testing.assert_array_equal(gate.threshold, plain.threshold)
    ref = gate.refs[0]
    assert ref.shape[0] > plain.refs[0].shape[0]
    neg = np.concatenate([
        nearest_distance(descriptors(np.concatenate([full_windows(w[:, hand], 15) for w in nones])), ref),
        nearest_distance(descriptors(np.concatenate([full_windows(k[:, hand], 15) for k in kicks + other])),
                         ref)])
    assert gate.rescue[0] == pytest.approx(np.quantile(neg, 0.01))
    assert gate.rescue[0] < plain.rescue[0]
    # The designer's none takes, all left at None by the SVM: rescued at about the quantile
    # (with the designer's threshold: 92 and 83 % of their frames).
    rescued = [np.mean(gate.apply(w, np.full(w.shape[0], -1)) == 0) for w in nones]
    assert max(rescued) <= 0.05
    # The performer's own wave is still rescued.
    assert np.mean(gate.apply(fresh, np.full(60, -1))[15:] == 0) > 0.8


def test_repetitions_given_or_cut_into_chunks() -> None:
    body = np.zeros((200, NUM_JOINTS, 3))
    assert [r.shape[0] for r in gate_repetitions(body, [50, 70, 80], 15)] == [50, 70, 80]
    assert [r.shape[0] for r in gate_repetitions(body, None, 15)] == [50, 50, 50, 50]  # 4 chunks at most
    assert [r.shape[0] for r in gate_repetitions(body[:40], None, 15)] == [20, 20]  # 2 at least
    with pytest.raises(ValueError, match="do not add up to the take's 200 frames"):
        gate_repetitions(body, [50, 70], 15, "walk")


# -- the classifier's gate ---------------------------------------------------------------------


def test_config_defaults_and_bad_values() -> None:
    robust, paper = ClassifierConfig(), ClassifierConfig(recipe="paper")
    assert robust.template_gate is True and paper.template_gate is False
    assert robust.template_rescue is True and paper.template_rescue is False
    assert (robust.template_rescue_quantile, robust.template_rescue_motion, robust.template_rescue_noise) == (
        0.01, 1.0, 3.0)
    assert (robust.template_window, robust.template_joint_fraction, robust.template_quantile,
            robust.template_factor, robust.template_none_quantile) == (15, 0.3, 0.95, 1.5, 0.1)
    for kw, msg in (({"template_window": 1}, "template_window must be an integer of at least 2"),
                    ({"template_window": 15.0}, "template_window must be an integer"),
                    ({"template_joint_fraction": 0.0}, r"template_joint_fraction must be in \(0, 1\]"),
                    ({"template_joint_fraction": 1.5}, "template_joint_fraction must be in"),
                    ({"template_quantile": -0.1}, r"template_quantile must be in \[0, 1\]"),
                    ({"template_none_quantile": float("nan")}, "template_none_quantile must be in"),
                    ({"template_factor": 0.0}, "template_factor must be finite and greater than 0"),
                    ({"template_factor": float("inf")}, "template_factor must be finite"),
                    ({"template_rescue_quantile": 1.5}, r"template_rescue_quantile must be in \[0, 1\]"),
                    ({"template_rescue_motion": -1.0}, "template_rescue_motion must be finite and 0 or more"),
                    ({"template_rescue_noise": float("nan")}, "template_rescue_noise must be finite")):
        with pytest.raises(ValueError, match=msg):
            ClassifierConfig(**kw)  # type: ignore[arg-type]


def test_window_longer_than_the_feature_history_is_refused() -> None:
    _, takes, rest = _designer("mammoth", seconds=4.0)
    cfg = ClassifierConfig(recipe="paper", template_gate=True, c_grid=(3.0,), gamma_grid=(1.0,))
    with pytest.raises(ValueError, match="template_window 15 exceeds the feature history of this recipe"):
        train_classifier(takes, rest, FPS, cfg, np.random.default_rng(0))
    off = train_classifier(takes, rest, FPS, ClassifierConfig(recipe="paper", c_grid=(3.0,), gamma_grid=(1.0,)),
                           np.random.default_rng(0))
    assert off.template_gate is None and "template_gate" not in off.info


def test_training_uses_the_given_repetitions(mammoth) -> None:
    _, takes, rest, clf = mammoth
    assert clf.template_gate is not None and clf.template_gate.gated.all()
    info = clf.info["template_gate"]
    assert info["repetitions"] == [[90] * 4, [90] * 4, [84] * 4]  # no repetitions given: 4 chunks
    back = MotionClassifier.from_arrays(clf.to_arrays()).template_gate  # the classifier's arrays
    assert back is not None and np.array_equal(back.threshold, clf.template_gate.threshold)
    assert all(np.array_equal(a, b) for a, b in zip(back.refs, clf.template_gate.refs))
    name = clf.classes[0]
    n = takes[name].shape[0]
    given = {name: [n // 3, n // 3, n - 2 * (n // 3)]}
    cfg = ClassifierConfig(c_grid=(3.0,), gamma_grid=(1.0,))
    other = train_classifier(takes, rest, FPS, cfg, np.random.default_rng(2), cycle_repetitions=given)
    assert other.info["template_gate"]["repetitions"][0] == given[name]
    with pytest.raises(ValueError, match="cycle_repetitions of"):
        train_classifier(takes, rest, FPS, cfg, np.random.default_rng(2), cycle_repetitions={name: [n - 1]})


def test_gate_vetoes_a_near_miss_and_passes_the_designers_held_out_cycles(mammoth) -> None:
    """The same limbs at the same place moving another way (near_miss: two body axes of the
    moving joints swapped), which the SVM alone takes for the cycle, become None; another
    session of the designer's own cycles keeps its recall."""
    _, _, rest, full = mammoth
    clf, bare = _without_rescue(full), _without_gate(full)
    _, later, _ = _designer("mammoth", seed=7, seconds=6.0)
    for m in (full, clf, bare):
        m.calibrate(rest)
    for name, plane in (("walk", "yz"), ("trunk_swing", "xy")):
        k = clf.classes.index(name)
        turned = near_miss(later[name], plane)
        assert np.mean(bare.predict(turned) == k) >= 0.7  # a near miss the SVM falls for
        assert np.mean(clf.predict(turned) == k) <= 0.1
        assert np.mean(full.predict(turned) == k) <= 0.1  # and the rescue does not bring it back
    for k, name in enumerate(clf.classes):
        gated, svm = clf.predict(later[name]), bare.predict(later[name])
        assert np.mean(gated == k) >= max(0.9, np.mean(svm == k) - 0.03), name
        assert np.all((gated == svm) | (gated == -1))  # the veto only ever says None


def test_online_gate_equals_batch_and_counts_its_vetoes(mammoth) -> None:
    cr, _, _, clf = mammoth
    tg = clf.template_gate
    assert tg is not None and tg.rescues
    bare, veto_only = _without_gate(clf), _without_rescue(clf)
    s = naive_session(cr, "child", np.random.default_rng(5))
    for m in (clf, bare, veto_only):
        m.calibrate(s.rest)
    batch = clf.predict(s.positions)
    svm = bare.predict(s.positions)
    vetoes = veto_only.predict(s.positions)
    vetoed = (svm >= 0) & (vetoes == -1)
    assert vetoed.sum() >= 10 and np.all((vetoes == svm) | vetoed)  # the session exercises it
    rescued = (vetoes == -1) & (batch >= 0)
    assert np.all((batch == vetoes) | rescued)  # the rescue only ever changes a None
    # Calibrating on the performer's rest take set the rescue's floor from their jitter.
    rest_body = clf.features.body_coordinates(s.rest).reshape(-1, 3 * NUM_JOINTS)
    assert tg.rescue_min is not None and tg.rescue_rms is not None
    for c in range(clf.num_classes):
        jitter = 3.0 * float(np.median(window_rms(full_windows(rest_body[:, tg._cols[c]], tg.window))))
        assert tg.rescue_min[c] == pytest.approx(max(float(tg.rescue_rms[c]), jitter))
    # Distances: the live window (the extractor's history) is the batch window, frame by frame.
    body = clf.features.body_coordinates(s.positions)
    clf.reset()
    tg.checked = tg.vetoed = tg.rescued = 0
    online = []
    for t, p in enumerate(s.positions):
        online.append(clf.step(p))
        if t % 7 == 0:
            c = t % clf.num_classes
            assert tg.distance_one(clf.features.recent_body(tg.window), c) == pytest.approx(
                float(tg.distances(body[: t + 1], c)[-1]), rel=1e-9, abs=1e-9)
    assert online == batch.tolist()
    assert tg.vetoed == int(vetoed.sum()) and tg.checked == int(np.sum(svm >= 0))
    assert tg.rescued == int(rescued.sum())


# -- profile -----------------------------------------------------------------------------------


def _gated_profile(tmp_path: Path):
    """The stored mammoth profile (made before the gate) with a gate built from a synthetic
    designer's takes in its classifier's body coordinates, saved and loaded again."""
    profile = load_profile(PROFILE)
    clf = MotionClassifier.from_arrays(profile.classifier)
    _, takes, _ = _designer("mammoth")
    reps = [gate_repetitions(clf.features.body_coordinates(takes[name]), None, 15) for name in clf.classes]
    # With the rescue, no noise floor (so that a naive session exercises it often).
    gate, _ = build_gate(reps, [], 15, 0.3, 0.95, 1.5, 0.1, rescue_quantile=0.01, rescue_noise=0.0)
    profile.classifier = {**profile.classifier, **gate.to_arrays()}
    return load_profile(profile.save(tmp_path / "gated.puppet")), gate


def test_profile_round_trip_with_and_without_a_gate(tmp_path: Path) -> None:
    old = load_profile(PROFILE)
    assert not any(k in old.classifier for k in ARRAY_KEYS)  # made before the gate
    assert MotionClassifier.from_arrays(old.classifier).template_gate is None
    assert Coupler(old).classifier.template_gate is None  # and runs without one
    again = load_profile(old.save(tmp_path / "old.puppet"))
    assert not any(k in again.classifier for k in ARRAY_KEYS)

    loaded, gate = _gated_profile(tmp_path)
    back = MotionClassifier.from_arrays(loaded.classifier).template_gate
    assert back is not None
    np.testing.assert_array_equal(back.joints, gate.joints)
    np.testing.assert_array_equal(back.threshold, gate.threshold)
    np.testing.assert_array_equal(back.gated, gate.gated)
    assert back.window == gate.window and back.floor_m == gate.floor_m
    for a, b in zip(back.refs, gate.refs):
        np.testing.assert_array_equal(a, b)
    assert back.rescue is not None and gate.rescue is not None and back.rescue_rms is not None
    np.testing.assert_array_equal(back.rescue, gate.rescue)
    np.testing.assert_array_equal(back.rescue_rms, np.asarray(gate.rescue_rms))
    assert back.rescue_noise == gate.rescue_noise and back.rescues
    # A gate made before the rescue (no rescue keys) loads and only vetoes.
    veto = MotionClassifier.from_arrays({k: v for k, v in loaded.classifier.items() if k not in RESCUE_KEYS})
    assert veto.template_gate is not None and not veto.template_gate.rescues
    # Parts missing or disagreeing: refused, naming what.
    part = {k: v for k, v in loaded.classifier.items() if k != "template_rescue_noise"}
    with pytest.raises(ValueError, match="template gate rescue incomplete: missing template_rescue_noise"):
        MotionClassifier.from_arrays(part)
    for key, value, msg in (("template_rescue", np.zeros(2), "template gate rescue: 2 thresholds"),
                            ("template_rescue_rms", np.full(3, np.nan), "rescue RMS must be finite"),
                            ("template_rescue_noise", -1.0, "rescue noise factor must be finite and >= 0")):
        with pytest.raises(ValueError, match=msg):
            MotionClassifier.from_arrays(dict(loaded.classifier, **{key: value}))
    broken = {k: v for k, v in loaded.classifier.items() if k != "template_threshold"}
    with pytest.raises(ValueError, match="template gate incomplete: missing template_threshold"):
        MotionClassifier.from_arrays(broken)
    short = dict(loaded.classifier, template_refs=np.asarray(loaded.classifier["template_refs"])[:-1])
    with pytest.raises(ValueError, match="template_refs has"):
        MotionClassifier.from_arrays(short)
    bad = dict(loaded.classifier, template_threshold=-np.abs(np.asarray(loaded.classifier["template_threshold"])) - 1)
    with pytest.raises(ValueError, match="thresholds must be finite and >= 0"):
        MotionClassifier.from_arrays(bad)
    # A saved profile's thresholds are finite (ungated classes store 0 and gated = 0).
    assert np.all(np.isfinite(np.asarray(loaded.classifier["template_threshold"])))
    loaded.classifier["template_joints"] = np.asarray(loaded.classifier["template_joints"])[:1]
    with pytest.raises(ProfileError):
        Coupler(loaded)


def test_coupler_gates_as_the_classifier_does(tmp_path: Path) -> None:
    """Coupler.step (fast path and reference path) decides what MotionClassifier.predict
    decides with the profile's gate, and counts the vetoes the classify service reports."""
    profile, _ = _gated_profile(tmp_path)
    cr = load_creature("mammoth")
    s = naive_session(cr, "slim", np.random.default_rng(11))
    clf = MotionClassifier.from_arrays(profile.classifier)
    clf.calibrate(s.rest)
    batch = clf.predict(s.positions).tolist()
    bare, veto_only = _without_gate(clf), _without_rescue(clf)
    bare.calibrate(s.rest)
    veto_only.calibrate(s.rest)
    svm, vetoes = bare.predict(s.positions).tolist(), veto_only.predict(s.positions).tolist()
    assert sum(a != b for a, b in zip(vetoes, svm)) >= 10
    rescued = sum(a >= 0 and b == -1 for a, b in zip(batch, vetoes))
    assert rescued >= 5
    for fast in (True, False):
        coupler = Coupler(profile, rest_pose=None)
        coupler.calibrate(s.rest)
        if not fast:
            coupler._fast_features = coupler._fast_svm = None  # the reference path
        assert coupler.fast == fast
        tg = coupler.classifier.template_gate
        assert tg is not None
        got = [coupler.step(p).decision for p in s.positions]
        assert got == batch, fast
        assert tg.vetoed == sum(a == -1 and b >= 0 for a, b in zip(vetoes, svm))
        assert tg.rescued == rescued


def test_enrolled_performers_cycles_join_the_references_not_the_threshold(mammoth) -> None:
    """An enrolled performer's own cycle takes (seen through their calibration) are windows the
    gate accepts; the threshold stays the designer's."""
    cr, takes, rest, clf = mammoth
    rng = np.random.default_rng(4)
    child = preset("child")
    name = clf.classes[1]
    mine = {name: designer_takes(cr, child, rng, repetitions=2)[name].positions}
    cfg = ClassifierConfig(c_grid=(3.0,), gamma_grid=(1.0,))
    # A none take of the designer, so the none floor does not hang on the generated gestures
    # (the training's random stream, which the performer's augmented copies move on).
    free = {k: near_miss(v, "xy") for k, v in takes.items()}
    none = [np.concatenate(list(free.values()))]
    plain = train_classifier(takes, rest, FPS, cfg, np.random.default_rng(2), none_takes=none)
    enrolled = train_classifier(takes, rest, FPS, cfg, np.random.default_rng(2), none_takes=none,
                                performer_takes=[(mine, rest_take(child, 3.0, rng).positions)])
    a, b = plain.template_gate, enrolled.template_gate
    assert a is not None and b is not None
    np.testing.assert_array_equal(a.threshold, b.threshold)
    for c in range(clf.num_classes):
        assert b.refs[c].shape[0] > a.refs[c].shape[0] if c == 1 else b.refs[c].shape[0] == a.refs[c].shape[0]
    np.testing.assert_array_equal(b.refs[1][: a.refs[1].shape[0]], a.refs[1])
