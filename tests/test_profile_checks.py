"""A profile whose parts are each valid but do not fit together is refused at load."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from puppetry.profile import ProfileError, load_profile

FIXTURE = Path(__file__).resolve().parent / "data" / "puppetry" / "mammoth.puppet"


def test_inconsistent_classifier_arrays_are_refused(tmp_path: Path) -> None:
    prof = load_profile(FIXTURE)
    prof.classifier["dual_coef"] = np.asarray(prof.classifier["dual_coef"])[:, :-3]
    bad = prof.save(tmp_path / "bad.puppet")
    with pytest.raises(ProfileError, match="do not fit together"):
        load_profile(bad)


def test_unknown_feature_names_are_refused(tmp_path: Path) -> None:
    prof = load_profile(FIXTURE)
    prof.feature_spec["names"] = ["abs_pos.x[no_such_joint]"] + list(prof.feature_spec["names"][1:])
    bad = prof.save(tmp_path / "bad.puppet")
    with pytest.raises(ProfileError, match="do not fit together"):
        load_profile(bad)
