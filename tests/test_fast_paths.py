"""The runtime's fast per-frame paths reproduce the reference code they stand in for.

- :class:`puppetry.coupling.FastSvm`: a float32 screen with a proven error bound, the float64
  decision near a boundary; same labels as :class:`puppetry.classify.svm.SvmDecision`.
- :class:`puppetry.coupling.NearestFrame`: the same screen for the nearest clip frame.
- :class:`puppetry.coupling.FastFeatureStep`: :meth:`FeatureExtractor.step` in a ring buffer.
- :class:`puppetry.conditioning.JointConditioner`: the all-tracked frames' deferred velocity
  update equals the per-frame one bit for bit.
- :class:`puppetry.blending.Blender`: the ring-buffer smoothing equals a plain history stack.
- :class:`puppetry.classify.queues.CycleQueues`: the paper rule against a direct count.
- Profiles the fuzzer found that loaded but broke the classify service at start: refused now.
"""

from __future__ import annotations

import subprocess
import sys
from collections import deque
from pathlib import Path

import msgspec
import numpy as np
import pytest

from puppetry import coupling
from puppetry.blending import Blender
from puppetry.classify.queues import CycleQueues
from puppetry.conditioning import JointConditioner
from puppetry.coupling import Coupler, FastFeatureStep, FastSvm, NearestFrame
from puppetry.design.classifier import FeatureExtractor, FeatureSettings, MotionClassifier
from puppetry.human import INDEX, NUM_JOINTS
from puppetry.profile import Profile, ProfileError, load_profile
from services.classify.node import ClassifyConfig, ClassifyCore
from services.runtime.config import NodeSpec
from services.runtime.node import EXIT_CANNOT_START
from tests import process_replay as pr
from tests.helpers import short_run_dir

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def profile() -> Profile:
    return load_profile(pr.PROFILE)


@pytest.fixture(scope="module")
def classifier(profile: Profile) -> MotionClassifier:
    return MotionClassifier.from_arrays(profile.classifier)


@pytest.fixture(scope="module")
def take_features(classifier: MotionClassifier) -> np.ndarray:
    """Classifier features (T, D) of the process-replay input, conditioned as the service does."""
    cond = JointConditioner()
    fe = classifier.features.clone()
    rows = []
    for sk in pr.load_input():
        p, _ = cond.step_positions(sk.src_t_ns / 1e9, sk.pos, sk.conf)
        rows.append(fe.step(p))
    return np.array(rows)


def _moving_take(rest: np.ndarray, frames: int, seed: int, missing: bool = True) -> np.ndarray:
    """The rest pose with every coordinate swinging at its own phase and rate, some joints
    missing (NaN) now and then, one of them already in the first frame."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames)[:, None, None]
    rate = rng.uniform(0.1, 0.6, (1, NUM_JOINTS, 3))
    phase = rng.uniform(0, 2 * np.pi, (1, NUM_JOINTS, 3))
    take = rest[None] + 0.2 * np.sin(rate * t + phase) + 0.01 * rng.normal(size=(frames, NUM_JOINTS, 3))
    if missing:
        take[0, INDEX["left_hand"]] = np.nan
        take[7::11, INDEX["right_knee"]] = np.nan
        take[20:26, INDEX["head"]] = np.nan
    return take


# -- SVM ----------------------------------------------------------------------------------------


def _boundary_points(classifier: MotionClassifier, x: np.ndarray, count: int) -> np.ndarray:
    """Feature vectors within a hair of a decision boundary: bisection, in float64, between take
    frames of different labels, stopped at several distances (down to ~1e-12 of the segment)."""
    svm = classifier.svm
    labels = np.asarray(svm.predict(x))
    rng = np.random.default_rng(0)
    out = []
    while len(out) < count:
        i, j = rng.integers(0, len(x), 2)
        if labels[i] == labels[j]:
            continue
        a, b = x[i].copy(), x[j].copy()
        la = labels[i]
        for step in range(42):
            mid = 0.5 * (a + b)
            if svm.predict(mid) == la:
                a = mid
            else:
                b = mid
            if step in (14, 22, 30, 41):
                out += [a.copy(), b.copy()]
    return np.array(out[:count])


def test_fast_svm_labels_equal_the_reference_on_the_take_and_at_boundaries(
    classifier: MotionClassifier, take_features: np.ndarray
) -> None:
    fs = FastSvm(classifier.svm)
    ref = np.asarray(classifier.svm.predict(take_features))
    assert np.array_equal([fs.predict(x) for x in take_features], ref)
    # The screen settles nearly every real frame by itself (that is what makes it fast) ...
    assert fs.exact_calls <= 0.05 * len(take_features), fs.exact_calls
    # ... and defers to float64 at a boundary, where float32 rounding could flip a vote.
    near = _boundary_points(classifier, take_features, 80)
    before = fs.exact_calls
    got = [fs.predict(x) for x in near]
    assert got == [int(v) for v in classifier.svm.predict(near)]
    assert fs.exact_calls - before >= len(near) // 2
    # Far from the data (huge |z|) the screen steps aside too, and the label is still right.
    far = take_features[100] * 1e3
    assert fs.predict(far) == int(classifier.svm.predict(far))


def test_fast_svm_without_its_error_bound_gets_boundary_labels_wrong(
    classifier: MotionClassifier, take_features: np.ndarray
) -> None:
    # What the bound is for: drop the float32 term and the screen decides frames it cannot.
    fs = FastSvm(classifier.svm)
    fs._alpha = 0.0
    near = _boundary_points(classifier, take_features, 80)
    ref = [int(v) for v in classifier.svm.predict(near)]
    wrong = sum(fs.predict(x) != r for x, r in zip(near, ref))
    assert wrong > 0


def test_fast_svm_refuses_standardization_of_the_wrong_shape(classifier: MotionClassifier) -> None:
    svm = classifier.svm
    with pytest.raises(ValueError, match="standardization"):
        FastSvm(type(svm)(svm.support_vectors, svm.dual_coef, svm.intercept, svm.n_support, svm.gamma,
                          svm.classes, mean=svm.mean, scale=np.asarray(svm.scale)[:-1]))


# -- nearest frame ------------------------------------------------------------------------------


def test_nearest_frame_screen_equals_the_reference(profile: Profile, take_features: np.ndarray) -> None:
    coupler = Coupler(profile)
    assert coupler.fast
    mean, scale = np.asarray(coupler._mean), np.asarray(coupler._scale)
    deferred = 0
    for c, clip in enumerate(coupler._clips):
        near = NearestFrame(clip, coupler._clip_sq[c])
        for x in take_features[::3]:
            z = (x - mean) / scale
            k = near.nearest(z, float(np.linalg.norm(z)))
            ref = coupler.nearest_frame(c, x)
            deferred += k < 0
            assert k in (-1, ref)
        # A feature vector halfway between two neighbouring frames: too close to call.
        x = clip[10] * 0.5 + clip[11] * 0.5
        z = x.copy()
        assert near.nearest(z, float(np.linalg.norm(z))) == -1
    assert deferred <= 0.05 * 3 * len(take_features[::3])


# -- classifier features ------------------------------------------------------------------------


@pytest.mark.parametrize(
    "settings",
    [
        FeatureSettings(fps=30.0, derivative_window=7),  # the paper recipe: pos, vel, acc
        FeatureSettings(fps=30.0, derivative_window=15, summary_frames=24, normalise_scale=True, subtract_rest=True),
        FeatureSettings(fps=60.0, derivative_window=9, summary_frames=30, log_std=True, velocity_std=True),
        # today's robust recipe: + axis shares and left-right pair correlations
        FeatureSettings(fps=30.0, derivative_window=15, summary_frames=24, normalise_scale=True, subtract_rest=True,
                        axis_share=True, pair_corr=True),
        FeatureSettings(fps=30.0, derivative_window=7, summary_frames=12, pair_corr=True),  # plain std + pairs
    ],
    ids=["paper", "mean-std", "log-vstd", "robust", "pairs"],
)
def test_fast_feature_step_equals_the_extractor(profile: Profile, settings: FeatureSettings) -> None:
    rest = np.asarray(profile.rest_pose)
    fe = FeatureExtractor(settings, reference_scale=6.5, reference_rest=0.01 * np.ones((NUM_JOINTS, 3)))
    fe.calibrate(_moving_take(rest, 40, seed=3, missing=False) * 0.9)  # a smaller performer
    fast = FastFeatureStep(fe)
    assert FastFeatureStep.supports(fe) and fast.dim == settings.dim
    take = _moving_take(rest, 3 * fast.hist + 5, seed=1)
    ref = fe.clone()
    got = np.array([fast.step(p) for p in take])
    want = np.array([ref.step(p) for p in take])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-10)
    # reset starts over: the same take gives the same features again
    fast.reset()
    np.testing.assert_array_equal(np.array([fast.step(p) for p in take]), got)
    # the extractor's batch transform agrees as well (its documented equivalence)
    np.testing.assert_allclose(fe.transform(take), got, rtol=0, atol=1e-10)
    # a new calibration of the extractor is followed at once, without a reset: the newest
    # frame's body coordinates (the first block) are the recalibrated extractor's
    more = _moving_take(rest, 10, seed=5, missing=False)
    before = np.array([fast.step(p)[:45] for p in more])
    fe.calibrate(_moving_take(rest, 40, seed=4, missing=False) * 1.2)
    ref = fe.clone()
    after = np.array([fast.step(p)[:45] for p in more])
    np.testing.assert_allclose(after, [ref.step(p)[:45] for p in more], rtol=0, atol=1e-10)
    if settings.normalise_scale or settings.subtract_rest:
        assert not np.allclose(after, before)


def test_fast_feature_step_declines_what_it_cannot_reproduce() -> None:
    # pair correlations without a summary window: the extractor has no such block either
    fe = FeatureExtractor(FeatureSettings(fps=30.0, derivative_window=7, summary_frames=0, pair_corr=True))
    assert not FastFeatureStep.supports(fe)


def test_coupler_falls_back_to_the_reference_when_a_fast_path_cannot_be_built(
    profile: Profile, monkeypatch: pytest.MonkeyPatch
) -> None:
    def broken(self: FastSvm, svm: object) -> None:
        raise ValueError("cannot")

    monkeypatch.setattr(coupling.FastSvm, "__init__", broken)
    slow = Coupler(profile)
    assert not slow.fast
    monkeypatch.undo()
    fast = Coupler(profile)
    assert fast.fast
    frames = pr.load_input()[:200]
    cond_a, cond_b = JointConditioner(), JointConditioner()
    for sk in frames:
        pa, _ = cond_a.step_positions(sk.src_t_ns / 1e9, sk.pos, sk.conf)
        pb, _ = cond_b.step_positions(sk.src_t_ns / 1e9, sk.pos, sk.conf)
        a, b = slow.step(pa), fast.step(pb)
        assert (a.decision, a.state.active, a.frame_index) == (b.decision, b.state.active, b.frame_index)


# -- conditioning -------------------------------------------------------------------------------


class _PerFrame(JointConditioner):
    """The velocity update applied every frame (no deferral): the plain recurrence."""

    def _step_all_valid(self, t_s: float, p: np.ndarray) -> None:
        super()._step_all_valid(t_s, p)
        self._settle()


def test_deferred_velocity_update_equals_the_per_frame_one_bit_for_bit() -> None:
    rng = np.random.default_rng(7)
    base = np.tile(np.array([0.0, 0.0, 2.5]), (NUM_JOINTS, 1)) + 0.1 * np.arange(NUM_JOINTS)[:, None]
    a, b = JointConditioner(), _PerFrame()
    t = 0.0
    for k in range(400):
        t += 1 / 30 + (0.004 * rng.standard_normal() if k % 17 == 0 else 0.0)  # uneven now and then
        p = base + 0.3 * np.sin(0.1 * k + np.arange(NUM_JOINTS * 3).reshape(NUM_JOINTS, 3))
        p += 0.002 * rng.standard_normal(p.shape)
        c = np.ones(NUM_JOINTS)
        if 100 <= k < 103:
            p[3] += 2.0 * (k - 99)  # faster than the speed cap
        if k % 37 == 36 or 200 <= k < 230:  # a dropout (long enough to go stale)
            c[INDEX["left_hand"]] = 0.0
            p[INDEX["left_hand"]] = np.nan
        out_a, conf_a, fl_a = a.step(t, p, c)
        out_b, conf_b, fl_b = b.step(t, p, c)
        assert np.array_equal(out_a, out_b) and np.array_equal(conf_a, conf_b) and fl_a == fl_b, k
    a._settle()
    assert np.array_equal(a._vel, b._vel)
    # the extrapolated hand actually used that velocity (the comparison above saw it)
    assert a.extrapolated > 0 and a.stale_frames > 0


def test_step_positions_equals_step() -> None:
    frames = pr.load_input()
    a, b = JointConditioner(), JointConditioner()
    for i, sk in enumerate(frames):
        conf = list(sk.conf)
        if i % 50 == 7:
            conf[2] = float("nan")  # a NaN confidence takes the general path
        pa, _, fa = a.step(sk.src_t_ns / 1e9, np.asarray(sk.pos).reshape(NUM_JOINTS, 3), np.asarray(conf))
        pb, fb = b.step_positions(sk.src_t_ns / 1e9, sk.pos, conf)
        assert np.array_equal(pa, pb) and fa == fb, i


# -- blending and queues ------------------------------------------------------------------------


def test_blender_ring_equals_a_plain_history_stack() -> None:
    rng = np.random.default_rng(2)
    n = 6
    lo, hi = -np.ones(n), np.ones(n)
    weights = (0.5, 0.3, 0.2)
    blender = Blender(lo, hi, weights)
    history: deque[np.ndarray] = deque(maxlen=3)
    w = np.asarray(weights) / sum(weights)
    mask = np.array([1.0, 0.5, 0.0, 1.2, -0.1, 0.7])  # out of range entries are clipped
    for k in range(60):
        if k in (17, 40):
            blender.reset()
            history.clear()
        yd, ym = rng.uniform(-1.5, 1.5, n), rng.uniform(-1, 1, n)
        wt = float(rng.uniform(0, 1)) if k % 3 else 0.0
        got = blender.step(yd, ym, mask, wt, mask_clipped=False) if k % 2 else blender.step(
            yd, ym, np.clip(mask, 0, 1), wt, mask_clipped=True)
        mw = np.clip(mask, 0, 1) * wt
        y = np.clip((1 - mw) * yd + mw * ym if wt > 0 else yd, lo, hi)
        history.appendleft(y)
        ww = w[: len(history)] / w[: len(history)].sum()
        want = np.clip(ww @ np.array(history), lo, hi)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-15)


def test_paper_queue_rule_equals_a_direct_count() -> None:
    rng = np.random.default_rng(4)
    q = CycleQueues(3, 30.0, 2.0, 1.0, 0.5, rule="paper")
    window: deque[int] = deque([-1] * 60, maxlen=60)
    active = -1
    # runs of one decision, with noise: queues fill, switch and release
    decisions = np.repeat(rng.integers(-1, 3, 40), rng.integers(5, 70, 40))
    decisions = np.where(rng.random(decisions.size) < 0.15, rng.integers(-1, 3, decisions.size), decisions)
    seen = set()
    for d in decisions.tolist():
        st = q.update(d)
        window.append(d)
        counts = [sum(1 for x in window if x == c) for c in range(3)]
        if active >= 0 and counts[active] <= 30:
            active = -1
        if active < 0 and max(counts) > 30:
            active = counts.index(max(counts))
        w = min(max((counts[active] - 30) / 15, 0.0), 1.0) if active >= 0 else 0.0
        assert (st.active, st.weight) == (active, w)
        assert st.fill.tolist() == [c / 60 for c in counts]
        seen.add(active)
    assert seen == {-1, 0, 1, 2}


# -- profiles that loaded but broke the classify service (found by python -m tests.fuzz) -------------


def _bad_standardization(profile: Profile, tmp_path: Path, key: str) -> Path:
    prof = load_profile(pr.PROFILE)
    prof.classifier[key] = np.asarray(prof.classifier[key]).reshape(-1, 1)  # (D, 1): broadcasts
    return prof.save(tmp_path / f"bad-{key}.puppet")


@pytest.mark.parametrize("key", ["scaler_mean", "scaler_scale"])
def test_standardization_of_the_wrong_shape_is_refused_at_load(profile: Profile, tmp_path: Path, key: str) -> None:
    bad = _bad_standardization(profile, tmp_path, key)
    name = "mean" if key == "scaler_mean" else "scale"
    with pytest.raises(ProfileError, match=rf"do not fit together .*standardization {name} must have shape"):
        load_profile(bad)
    with pytest.raises(ProfileError):
        ClassifyCore(ClassifyConfig(profile=str(bad)))
    # A Profile built in memory (not loaded) gets the same kind of error from the coupler.
    prof = load_profile(pr.PROFILE)
    prof.classifier[key] = np.asarray(prof.classifier[key]).reshape(-1, 1)
    with pytest.raises(ProfileError, match="classifier cannot be used"):
        Coupler(prof)


def test_a_profile_without_a_positive_frame_rate_is_refused_at_load(tmp_path: Path) -> None:
    prof = load_profile(pr.PROFILE)
    prof.fps = 0.0
    bad = prof.save(tmp_path / "fps0.puppet")
    with pytest.raises(ProfileError, match="fps must be positive"):
        load_profile(bad)


def test_classify_service_exits_with_the_config_code_and_says_why(profile: Profile, tmp_path: Path) -> None:
    bad = _bad_standardization(profile, tmp_path, "scaler_mean")
    with short_run_dir() as d:
        spec = NodeSpec(name="classify", type="classify", run_dir=str(d), config={"profile": str(bad)})
        path = d / "classify.json"
        path.write_bytes(msgspec.json.encode(spec))
        r = subprocess.run([sys.executable, "-m", "services.node", str(path)], capture_output=True, text=True,
                           timeout=60, cwd=REPO, check=False)
    assert r.returncode == EXIT_CANNOT_START, r.stderr
    assert "standardization mean must have shape" in r.stderr and "Traceback" not in r.stderr


def test_a_rest_pose_the_classifier_cannot_use_is_refused_at_load(tmp_path: Path) -> None:
    # Finite but absurd (the fuzzer's 1e308): the classifier's features overflow to NaN.
    prof = load_profile(pr.PROFILE)
    prof.rest_pose = prof.rest_pose.copy()
    prof.rest_pose[3, 1] = 1e308
    bad = prof.save(tmp_path / "far.puppet")
    with pytest.raises(ProfileError, match="rest pose hold NaN or Inf"):
        load_profile(bad)
