"""The labelled-people ceiling (``puppetry.design.people_ceiling``) on a UTD-MHAD subset.

The full figures are ``bench/bench_real_people_ceiling.py`` (``make bench``). The subset is four
people, the arm cycles and eleven other actions; the bounds sit below what it measures.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from puppetry.classify.features import NONE
from puppetry.design import real_people as rp
from puppetry.design.evaluate import IGNORE
from puppetry.design.people_ceiling import ceiling_curve, fit_labelled, votes_at_bias

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
ARMS = rp.CYCLE_SETS["utd-arms"]


@pytest.fixture(scope="module")
def utd() -> rp.Dataset:
    if not (DATA / "utd-mhad").exists():
        pytest.fail(f"shared test data missing: {DATA / 'utd-mhad'} (expected at <repo>/../shared/data)")
    return rp.load_utd_mhad(DATA / "utd-mhad", people=(1, 2, 3, 4),
                            actions=(3, 4, 16, 1, 2, 5, 6, 7, 8, 11, 18, 19, 20, 27))


def test_the_bias_dial_of_the_vote_is_the_svms_own_at_zero() -> None:
    rng = np.random.default_rng(0)
    x = [rng.normal(size=(300, 4)) + np.repeat(np.eye(4)[:3] * 3, 100, axis=0)]
    y = [np.repeat(np.array([NONE, 0, 1]), 100)]
    y[0][:5] = IGNORE  # ignore frames are not trained on
    svm = fit_labelled(x, y, stride=1)
    assert set(svm.classes.tolist()) == {NONE, 0, 1}
    dec = svm.decision_function(x[0])
    assert np.array_equal(votes_at_bias(svm, dec, 0.0), svm.predict(x[0]))
    # a large bias towards the cycles leaves nothing at None; a large one away, everything
    assert not np.any(votes_at_bias(svm, dec, 50.0) == NONE)
    assert np.all(votes_at_bias(svm, dec, -50.0) == NONE)
    with pytest.raises(ValueError, match="fewer than two classes"):
        fit_labelled([x[0][:50]], [np.zeros(50, dtype=np.int64)])


def test_more_labelled_people_lift_the_curve(utd: rp.Dataset) -> None:
    one = ceiling_curve(utd, ARMS, 1)
    three = ceiling_curve(utd, ARMS, 3)
    for c in (one, three):
        assert [p.none_bias for p in c.points] == sorted(p.none_bias for p in c.points)
        fts = [p.false_trigger_pct for p in c.points]
        # the dial only moves frames towards the cycles: false triggers never fall as it rises
        assert all(a <= b + 1e-9 for a, b in itertools.pairwise(fts))
        assert c.points[0].false_other[1] > 1000  # every user's other actions are scored
    b1, b3 = one.best_within(3.0), three.best_within(3.0)
    assert b1 is not None and b3 is not None
    # measured on this subset: one person 54.1 % (2.0 %), three people 64.2 % (2.7 %) within 3 %
    assert b3.accuracy > b1.accuracy + 7.0, (b1.accuracy, b3.accuracy)
    s = three.summary()
    assert s["training_people"] == 3 and len(s["curve"]) == len(three.points)
    assert s["best_within_3_pct"]["class_accuracy_raw"] == round(b3.accuracy, 2)


def test_training_people_must_leave_the_user_out(utd: rp.Dataset) -> None:
    with pytest.raises(ValueError, match="training people must be 1..3"):
        ceiling_curve(utd, ARMS, 4)
    with pytest.raises(ValueError, match="got 0"):
        ceiling_curve(utd, ARMS, 0)
