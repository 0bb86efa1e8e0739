"""Recognition of real people (issue 13): the leave-one-person-out protocol and a regression
test on a small UTD-MHAD subset (real Kinect v1 skeletons of people the designer is not).

The full benchmark is ``bench/bench_real_people.py`` (``make bench``); this keeps CI honest:
the thresholds sit a little below the figures measured on the same subset, so a change that
makes real people fall into None (or triggers on their other actions) fails here.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from puppetry.design import real_people as rp
from puppetry.design.classifier import ClassifierConfig
from puppetry.design.evaluate import IGNORE, frame_labels

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
#: The subset: three people, the arms-only cycles and the designer's none actions, plus two
#: other right-arm actions the users do (false triggers).
PEOPLE = (1, 2, 3)
ACTIONS = (3, 4, 16, 2, 6, 14, 18, 26, 9, 19)


def _need(p: Path) -> Path:
    if not p.exists():
        pytest.fail(f"shared test data missing: {p} (expected at <repo>/../shared/data)")
    return p


@pytest.fixture(scope="module")
def utd() -> rp.Dataset:
    _need(DATA / "utd-mhad")
    return rp.load_utd_mhad(DATA / "utd-mhad", people=PEOPLE, actions=ACTIONS)


@pytest.fixture(scope="module")
def lopo(utd: rp.Dataset) -> rp.LopoResult:
    return rp.run_lopo(utd, rp.CYCLE_SETS["utd-arms"], designers=["s1", "s2"], biases=SWEEP)


#: The operating curve's biases in the fixture; 0.3 is the robust recipe's own.
SWEEP = (-0.5, 0.3, 1.5)


def test_spans_find_the_motion_and_its_core(utd: rp.Dataset) -> None:
    clip = utd.of("s1", "wave")[0]
    n = clip.positions.shape[0]
    i, j = rp.active_span(clip.positions)
    a, b = rp.core_span(clip.positions)
    # The person stands at the start and the end of a UTD-MHAD clip.
    assert 0 < i < a < b < j <= n
    assert a - i == round(rp.MARGIN_S * rp.FPS) and j - b == round(rp.MARGIN_S * rp.FPS)
    still = np.zeros((20, 15, 3)) + clip.positions[:1]
    assert rp.active_span(still) == (0, 0)


def test_designer_takes_hold_the_cores_and_leave_a_fold_out(utd: rp.Dataset) -> None:
    cset = rp.CYCLE_SETS["utd-arms"]
    full = rp.designer_takes(utd, cset, "s1")
    assert list(full.cycles) == ["wave", "clap", "curl"]
    reps = utd.of("s1", "wave")
    cores = sum(np.subtract(*rp.core_span(c.positions)[::-1]) for c in reps)
    assert full.cycles["wave"].shape[0] == cores
    assert len(full.none) == len(cset.designer_none)
    held = rp.designer_takes(utd, cset, "s1", exclude_fold=0)
    first = reps[0]
    assert held.cycles["wave"].shape[0] == cores - np.subtract(*rp.core_span(first.positions)[::-1])


def test_a_user_session_holds_every_clip_labelled(utd: rp.Dataset) -> None:
    cset = rp.CYCLE_SETS["utd-arms"]
    s = rp.user_session(utd, cset, "s2")
    clips = utd.of("s2")
    assert s.positions.shape[0] == sum(c.positions.shape[0] for c in clips) == len(s.actions)
    labels = frame_labels(s.segments, s.positions.shape[0], rp.FPS, cset.classes)
    # Every cycle clip contributes its core to its class and its raise/lowering to ignore.
    for k, cls in enumerate(cset.classes):
        want = sum(np.subtract(*rp.core_span(c.positions)[::-1]) for c in clips
                   if cset.cycles.get(c.action) == cls)
        assert int(np.sum(labels == k)) == want
    other = np.array([a not in cset.cycles for a in s.actions])
    assert np.all(labels[other] == -1)
    assert np.any(labels == IGNORE)
    # The order is shuffled (not the sorted clip order) and reproducible.
    assert s.actions != [a for c in clips for a in [c.action] * c.positions.shape[0]]
    again = rp.user_session(utd, cset, "s2")
    assert again.actions == s.actions


def test_real_people_regression(lopo: rp.LopoResult) -> None:
    """Two UTD-MHAD designers, each scored on the two other people (raw decision).

    Measured figures are beside the bounds (below); the bounds sit a few points under them.
    """
    pooled = lopo.pooled()
    acc = pooled.class_accuracy("raw")
    per_class = dict(zip(pooled.labels, np.diag(pooled.table_pct("raw"))))
    false_other, _ = lopo.false_trigger_pct()
    assert acc >= ACC_MIN, f"mean per-class accuracy {acc:.1f} % < {ACC_MIN} % ({per_class})"
    for cls in ("wave", "clap", "curl"):
        assert per_class[cls] >= CLASS_MIN, f"{cls}: {per_class[cls]:.1f} % < {CLASS_MIN} %"
    assert false_other <= FALSE_MAX, f"false triggers on other actions {false_other:.1f} % > {FALSE_MAX} %"
    # The fast queue rule must not lose what the raw decision finds.
    assert pooled.class_accuracy("fast") >= ACC_MIN - 5.0


#: Bounds of :func:`test_real_people_regression`, measured on this subset (robust recipe,
#: 2026-12-20): mean per-class 77.8 % (wave 99.5, clap 57.4, curl 77.1, none 77.3), fast rule
#: 77.0 %, false triggers on the other actions 18.7 %; with the motion gate (0.2) 78.0 % (none
#: 77.8), fast 77.0 %, false triggers 18.4 % (the subset holds draw-circle and knock,
#: the right-arm actions most often taken for a wave); with the axis shares and none_bias 0.2
#: 81.9 % (wave 99.5, clap 70.2, curl 81.9, none 76.0), fast 83.7 %, false triggers 19.8 %;
#: with pair correlations, common-mode jitter and none_bias 0.3 (session 7) 85.8 % (wave
#: 99.7, clap 75.0, curl 97.1, none 71.4), fast 85.3 %, false triggers 23.7 %; with the none
#: takes augmented too 86.7 % (wave 100, clap 75.5, curl 98.1, none 73.1), fast 86.1 %, false
#: triggers 22.2 %.
#: With the template gate 89.6 % (none 88.7), fast 88.4 %, false triggers 9.4 %; with its
#: rescue (session 12) 89.4 % (wave 96.0, clap 75.5, curl 98.1, none 88.0), fast 88.3 %, false
#: triggers 9.9 % (this subset's cycles are already found: the rescue's own tests are in
#: test_template_gate.py).
#: Deterministic (fixed seeds, one BLAS thread), so the margin is for BLAS builds, not for
#: chance. With the perturbed None motions (the former default) the same subset measured
#: 75.5 % and 17.8 %.
ACC_MIN = 87.0
CLASS_MIN = 70.0
FALSE_MAX = 12.0


def test_performer_enrolment_gains_on_the_same_sessions(utd: rp.Dataset) -> None:
    """Each user also does every cycle once (their first repetition): refitted with it, the
    classifier recognises their other repetitions better than zero-shot on the same sessions,
    at fewer false triggers (the enrolled classifier's own none_bias), and at the zero-shot
    classifier's bias the whole curve is higher.

    Measured on this subset (designers s1, s2; 2026-12-20, with the motion gate): zero-shot
    79.4 %, enrolled 84.5 % (clap 53.4 -> 68.5, curl 87.3 -> 95.8); with the axis shares and
    none_bias 0.2, 82.8 % and 86.7 %; with pair correlations and none_bias 0.3, 85.8 % and
    90.2 %; with the none takes augmented too, 86.8 % and 88.7 % (zero-shot closer to enrolled);
    with the template gate 89.9 % and 92.1 %; with its rescue 89.7 % and 92.0 %. With the
    enrolled classifier at its own none_bias 0 (2026-12-21): 90.4 % at 8.7 % false triggers on
    other actions (zero-shot 89.7 % at 10.0 %); at 0.3, 92.0 % at 12.2 %.
    """
    cset = rp.CYCLE_SETS["utd-arms"]
    enrol = rp.enrolment_takes(utd, cset, "s2")
    assert list(enrol) == ["wave", "clap", "curl"]
    assert len(rp.enrolment_rest(utd, cset, "s2")) == len(utd.of("s2")) - 3
    zero_run = rp.run_lopo(utd, cset, designers=["s1", "s2"], enrol_sessions=True)
    zero = zero_run.pooled()
    own = ClassifierConfig().enrolled_none_bias
    shipped = ClassifierConfig().none_bias
    assert own is not None and shipped is not None
    res = rp.run_lopo(utd, cset, designers=["s1", "s2"], enrol=True, biases=(-0.5, own, shipped))
    enrolled = res.pooled()
    z, e = zero.class_accuracy("raw"), enrolled.class_accuracy("raw")
    assert e >= ENROLLED_MIN and e >= z, f"enrolled {e:.1f} % vs zero-shot {z:.1f} %"
    fz, fe = zero_run.false_trigger_pct()[0], res.false_trigger_pct()[0]
    assert fe <= fz, f"enrolled false triggers {fe:.1f} % vs zero-shot {fz:.1f} %"
    # The enrolled classifier's operating curve: at its own bias, exactly its figures (each
    # user's refitted classifier, not the designer's); lower, fewer false triggers; at the
    # zero-shot classifier's bias, well above it.
    ev, fo = res.sweep[own]
    assert np.array_equal(ev.counts["raw"], enrolled.counts["raw"])
    assert fo == [sum(v[0] for v in res.false_other.values()), sum(v[1] for v in res.false_other.values())]
    assert res.sweep[-0.5][1][0] < fo[0]
    at_shipped = res.sweep[shipped][0].class_accuracy("raw")
    assert at_shipped >= z + ENROL_GAIN_MIN, f"enrolled at {shipped}: {at_shipped:.1f} % vs zero-shot {z:.1f} %"


#: Bounds of :func:`test_performer_enrolment_gains_on_the_same_sessions` (measured 90.4 % at
#: the enrolled bias, and +2.3 points at the zero-shot bias).
ENROLLED_MIN = 88.5
ENROL_GAIN_MIN = 1.0


def test_hdm05_actor_imports_through_the_amc_importer() -> None:
    _need(DATA / "hdm05")
    ds = rp.load_hdm05(DATA / "hdm05", people=["bd"], actions=["squat1Reps", "hopBothLegs1hops"])
    assert ds.people == ["bd"]
    squats = ds.of("bd", "squat1Reps")
    assert len(squats) > 5 and all(c.positions.shape[1:] == (15, 3) for c in squats)
    cset = rp.CYCLE_SETS["hdm05"]
    # HDM05 clips are one repetition each, all motion: labelled whole (no margin).
    s = rp.user_session(ds, cset, "bd")
    labels = frame_labels(s.segments, s.positions.shape[0], rp.FPS, cset.classes)
    assert int(np.sum(labels == cset.classes.index("squat"))) == sum(c.positions.shape[0] for c in squats)
    # Repetitions of one action play back to back (one block per action).
    changes = sum(1 for a, b in zip(s.actions, s.actions[1:]) if a != b)
    assert changes == 1


def test_the_shipped_none_prior_loads_and_feeds_the_none_class(utd: rp.Dataset) -> None:
    from importlib import resources

    from puppetry.design.classifier import ClassifierConfig, train_classifier
    from puppetry.design.priors import none_prior

    takes = none_prior(30.0)
    assert len(takes) == 3 and all(t.shape[1:] == (15, 3) and t.shape[0] > 1000 for t in takes)
    assert resources.files("puppetry.data").joinpath("none_prior.LICENSE.txt").read_text().startswith("MIT")
    # 24 fps source frames resampled: 60 s of prior at 30 Hz is about 1800 frames, at 15 Hz 900.
    assert abs(none_prior(15.0)[0].shape[0] * 2 - takes[0].shape[0]) <= 2
    t = rp.designer_takes(utd, rp.CYCLE_SETS["utd-arms"], "s1")
    off = train_classifier(t.cycles, t.rest, rp.FPS, ClassifierConfig(), none_takes=t.none)
    on = train_classifier(t.cycles, t.rest, rp.FPS, ClassifierConfig(none_prior=True), none_takes=t.none)
    assert on.info["n_generated"] >= off.info["n_generated"] + 400


def test_false_triggers_are_told_by_action(lopo: rp.LopoResult) -> None:
    # the per-action tallies add up to the pooled false-trigger count, and the summary ranks
    # the actions (the subset's knock and draw-circle are right-arm actions like the wave)
    total = np.array(list(lopo.false_other.values())).sum(axis=0)
    by = np.array(list(lopo.false_by_action.values())).sum(axis=0)
    np.testing.assert_array_equal(by, total)
    assert set(lopo.false_by_action) == {"swipe_right", "arm_cross", "baseball_swing", "push", "lunge",
                                         "draw_circle_cw", "knock"}
    ranked = list(lopo.summary()["pooled"]["false_trigger_by_action_pct"].values())
    assert ranked == sorted(ranked, reverse=True) and ranked[0] > 0


def test_the_operating_curve_holds_the_shipped_point_and_trades_recall_for_false_triggers(
    lopo: rp.LopoResult,
) -> None:
    """``run_lopo(biases=...)``: every session at each none_bias, without refitting."""
    assert sorted(lopo.sweep) == list(SWEEP)
    pooled = lopo.pooled()
    ev, fo = lopo.sweep[0.3]  # the recipe's own bias: exactly the main figures
    assert np.array_equal(ev.counts["raw"], pooled.counts["raw"])
    assert fo == [sum(v[0] for v in lopo.false_other.values()), sum(v[1] for v in lopo.false_other.values())]
    low, high = lopo.sweep[-0.5], lopo.sweep[1.5]
    assert high[1][0] > fo[0] > low[1][0]  # more false triggers as the bias rises
    recall = {b: float(np.mean(np.diag(e.table_pct("raw"))[:-1])) for b, (e, _) in lopo.sweep.items()}
    assert recall[1.5] > recall[0.3] > recall[-0.5]
    rows = lopo.summary()["pooled"]["none_bias_sweep"]
    assert [r["none_bias"] for r in rows] == list(SWEEP)
    assert rows[1]["class_accuracy_raw"] == round(pooled.class_accuracy("raw"), 2)


def test_a_crew_joins_the_design_and_false_triggers_can_count_unseen_actions_only(utd: rp.Dataset) -> None:
    """``run_lopo(crew=1)``: the person after the designer gives performer takes (cycles, rest,
    none takes) and is nobody's user; ``false_actions`` picks the actions false triggers count."""
    cset = rp.CYCLE_SETS["utd-arms"]
    seen: list[int] = []
    inner = rp.default_trainer()

    def trainer(t: rp.DesignerTakes) -> Any:
        seen.append(len(t.performers))
        cycles, rest, none = t.performers[0]  # type: ignore[misc]
        assert list(cycles) == ["wave", "clap", "curl"] and rest.shape[0] > 10
        assert len(none) == len([a for a in cset.designer_none if utd.of("s2", a)])
        return inner(t)

    only = "draw_circle_cw"
    res = rp.run_lopo(utd, cset, trainer, designers=["s1"], rules=(), crew=1, false_actions={only})
    assert seen == [1]
    s3 = rp.user_session(utd, cset, "s3")
    # s3 is the only user (s2 is the crew), and only their draw_circle_cw frames are counted
    assert res.false_other["s1"][1] == sum(a == only for a in s3.actions) > 0
    assert set(res.false_by_action) == {only}
    with pytest.raises(ValueError, match="crew must be 0..1"):
        rp.run_lopo(utd, cset, crew=2)  # three people: a designer, one crew member, one user


def test_a_background_crew_gives_only_rest_and_free_motion(utd: rp.Dataset) -> None:
    """``run_lopo(crew=1, crew_cycles=False)``: the crew member is a background person, whose
    rest and none takes (the designer's kinds) reach the trainer but none of their cycles."""
    cset = rp.CYCLE_SETS["utd-arms"]
    given: list[rp.PerformerTakes] = []
    inner = rp.default_trainer()

    def trainer(t: rp.DesignerTakes) -> Any:
        given.extend(t.performers)
        return inner(t)

    res = rp.run_lopo(utd, cset, trainer, designers=["s1"], rules=(), crew=1, crew_cycles=False)
    (cycles, rest, none), = given  # type: ignore[misc]
    assert cycles == {}
    want = rp.crew_takes(utd, cset, "s2")
    assert np.array_equal(rest, want[1]) and len(none) == len(want[2]) > 0
    assert all(np.array_equal(a, b) for a, b in zip(none, want[2], strict=True))
    s3 = rp.user_session(utd, cset, "s3")  # the only user: s2 is the background
    assert list(res.per_designer) == ["s1"]
    assert res.false_other["s1"][1] == sum(a not in cset.cycles for a in s3.actions) > 0
