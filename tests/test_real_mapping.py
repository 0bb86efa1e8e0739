"""The direct mapping driven by real people (UTD-MHAD Kinect v1 skeletons): rest-pose tuning on
people who are not the profile's designer, the limits and the amplitude figures.

The full figures are ``bench/bench_real_mapping.py`` (``make bench``); the thresholds here sit
below what the same subset measures (rest offset 32 % of the DOF ranges untuned, 3.0 % tuned).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from puppetry.design import real_people as rp
from puppetry.design.real_mapping import amplitude_pct, beyond_limits, mapping_on_people, offset_pct
from puppetry.profile import Profile, load_profile

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
PROFILE = REPO / "tests" / "data" / "puppetry" / "mammoth.puppet"


@pytest.fixture(scope="module")
def profile() -> Profile:
    return load_profile(PROFILE)


@pytest.fixture(scope="module")
def utd() -> rp.Dataset:
    if not (DATA / "utd-mhad").exists():
        pytest.fail(f"shared test data missing: {DATA / 'utd-mhad'} (expected at <repo>/../shared/data)")
    # two people: the arm cycles (wave, clap, curl) and two other actions
    return rp.load_utd_mhad(DATA / "utd-mhad", people=(1, 2), actions=(3, 4, 16, 2, 6))


def test_figures_of_known_arrays() -> None:
    rest = np.array([0.0, 1.0])
    span = np.array([2.0, 4.0])
    assert offset_pct(np.array([[0.0, 1.0], [0.0, 1.0]]), rest, span) == 0.0
    # |1| / 2 and |-2| / 4, averaged: 50 %
    assert offset_pct(np.array([[1.0, -1.0]]), rest, span) == pytest.approx(50.0)
    assert amplitude_pct(np.tile(rest, (5, 1)), span) == 0.0
    # a DOF swinging +-1 over a span of 2 (std 1: 50 %) beside a still one: RMS 35.4 %
    y = np.array([[1.0, 1.0], [-1.0, 1.0]])
    assert amplitude_pct(y, span) == pytest.approx(100.0 * math.sqrt(0.5**2 / 2))
    lo, hi = np.array([-1.0, 0.0]), np.array([1.0, 2.0])
    out = beyond_limits(np.array([[-1.0, 2.0], [1.5, -0.1]]), lo, hi)
    assert out.tolist() == [[False, False], [True, True]]


def test_rest_tuning_holds_a_new_person_at_the_creatures_rest(profile: Profile, utd: rp.Dataset) -> None:
    res = mapping_on_people(profile, utd, rp.CYCLE_SETS["utd-arms"])
    s = res.summary()
    untuned, tuned = s["rest_offset_untuned_pct"], s["rest_offset_tuned_pct"]
    # scored on standing frames the rest take did not use, every person and clip counted
    assert tuned["clips"] == untuned["clips"] == sum(len(v) for v in res.rest_tuned.values()) >= 10
    assert set(res.rest_tuned) == {"s1", "s2"}
    # the designer's offset leaves the creature far from rest; the re-solved one close to it
    assert untuned["median"] > 20.0
    assert tuned["median"] < 5.0
    assert tuned["median"] < untuned["median"] / 5


def test_cycle_figures_cover_every_cycle_and_person(profile: Profile, utd: rp.Dataset) -> None:
    s = mapping_on_people(profile, utd, rp.CYCLE_SETS["utd-arms"]).summary()
    assert set(s["cycles"]) == {"wave", "clap", "arm_curl"}
    for c in s["cycles"].values():
        assert set(c["amplitude_per_person_pct"]) == {"s1", "s2"}
        # the people move: the creature moves (a still mapping would give 0)
        assert min(c["amplitude_per_person_pct"].values()) > 2.0
        assert c["amplitude_max_over_min"] >= 1.0
        assert 0.0 <= c["beyond_limits_pct"] <= 100.0
    assert s["beyond_limits_pct"] is not None
    assert set(s["beyond_limits_by_dof_pct"]) <= set(profile.dof_names)


def test_a_person_without_two_standing_clips_is_a_clear_error(profile: Profile, utd: rp.Dataset) -> None:
    # s1 keeps a single clip: nothing left to score once it is the rest take
    one = rp.Dataset(utd.name, tuple(c for c in utd.clips if c.person == "s2") + tuple(utd.of("s1", "wave")[:1]))
    with pytest.raises(ValueError, match="person s1 has 1 clip.*need two"):
        mapping_on_people(profile, one, rp.CYCLE_SETS["utd-arms"])
