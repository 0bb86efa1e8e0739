"""The direct mapping (y_D = A x + b) driven by real people: the acceptance test of mapping.

Recognition has its leave-one-person-out benchmark (:mod:`puppetry.design.real_people`); this
measures the other half of the puppetry phase on the same recordings: a profile (whoever designed
it) driven by people who are not its designer, each a :class:`~puppetry.design.real_people.Dataset`
person, through :class:`puppetry.direct_mapper.DirectMapper`, frame by frame as the mapping
service runs it. All figures are in % of each DOF's range (``dof_upper - dof_lower``), so a
radian of a small ear and a radian of the body weigh as the rig says.

- **Rest offset** (paper section 5.1's rest-pose tuning): a person standing at rest should hold
  the creature at its rest pose. Per person, the clips that start standing are split in two,
  alternately: the first :data:`~puppetry.design.real_people.REST_S` of the even ones are the
  person's rest take (what ``puppet rest capture`` records), those of the odd ones are scored:
  the mean over their frames and the DOFs of ``|y - dof_rest|``, with the designer's ``b``
  (untuned) and with ``b`` re-solved from the person's rest take (tuned).
- **Beyond the limits**: the share of DOF values the tuned mapping puts outside the DOF's
  limits during the cycle actions. The blend and the outputs clamp them, so the creature then
  sits pinned at a limit while the person still moves.
- **Amplitude**: per cycle action and person, the creature's motion under the tuned mapping
  (per clip, the RMS over DOFs of each DOF's standard deviation; mean over the person's clips),
  and how much it differs between people doing the same action (largest over smallest).

Pure computation over arrays and the data set; no sockets, clocks or devices.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from puppetry.classify.features import fill_missing
from puppetry.design.real_people import FPS, REST_S, CycleSet, Dataset, standing_clips
from puppetry.direct_mapper import DirectMapper
from puppetry.profile import Profile

FloatArray = NDArray[np.float64]


def _mapped(mapper: DirectMapper, positions: FloatArray) -> FloatArray:
    """y_D (T, N) of a take (T, 15, 3), from a fresh feature history; missing joints held."""
    mapper.reset()
    return np.array([mapper.step(f) for f in fill_missing(positions)])


def offset_pct(y: FloatArray, rest: FloatArray, span: FloatArray) -> float:
    """Mean over frames and DOFs of ``|y - rest|`` in % of each DOF's ``span``."""
    return float(100.0 * np.mean(np.abs(np.asarray(y) - rest) / span))


def beyond_limits(y: FloatArray, lower: FloatArray, upper: FloatArray) -> NDArray[np.bool_]:
    """Which values of y (T, N) lie outside ``[lower, upper]``."""
    return (y < lower) | (y > upper)  # type: ignore[no-any-return]


def amplitude_pct(y: FloatArray, span: FloatArray) -> float:
    """The creature's motion in a take: RMS over DOFs of each DOF's std, % of its span."""
    s = np.std(np.asarray(y), axis=0) / span
    return float(100.0 * np.sqrt(np.mean(s * s)))


@dataclass
class MappingOnPeople:
    """Per-person figures of one profile on one data set (see the module docstring)."""

    cycle_set: str
    #: Per person: rest offsets (%) of their scored standing clips, untuned and tuned.
    rest_untuned: dict[str, list[float]] = field(default_factory=dict)
    rest_tuned: dict[str, list[float]] = field(default_factory=dict)
    #: Per cycle action: [values beyond the limits, values] over everyone's clips (tuned).
    beyond: dict[str, list[int]] = field(default_factory=dict)
    #: Per DOF name: values beyond its limits over everyone's cycle actions.
    beyond_by_dof: dict[str, int] = field(default_factory=dict)
    #: Per cycle action, per person: amplitude (%).
    amplitude: dict[str, dict[str, float]] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        """JSON-ready pooled figures (medians and 90th percentiles over scored clips)."""
        def stats(per: dict[str, list[float]]) -> dict[str, float]:
            v = np.array([x for xs in per.values() for x in xs])
            return {"median": round(float(np.median(v)), 2), "p90": round(float(np.percentile(v, 90)), 2),
                    "clips": int(v.size)}

        n_out = sum(b[0] for b in self.beyond.values())
        n_all = sum(b[1] for b in self.beyond.values())
        cycles = {}
        for action, per in self.amplitude.items():
            v = np.array(list(per.values()))
            out_, all_ = self.beyond.get(action, [0, 0])
            cycles[action] = {"amplitude_median_pct": round(float(np.median(v)), 2),
                              "amplitude_max_over_min": round(float(v.max() / v.min()), 2) if v.min() > 0 else None,
                              "beyond_limits_pct": round(100.0 * out_ / all_, 2) if all_ else None,
                              "amplitude_per_person_pct": {p: round(x, 2) for p, x in per.items()}}
        worst = sorted(self.beyond_by_dof.items(), key=lambda kv: -kv[1])[:3]
        return {
            "cycle_set": self.cycle_set,
            "rest_offset_untuned_pct": stats(self.rest_untuned),
            "rest_offset_tuned_pct": stats(self.rest_tuned),
            "beyond_limits_pct": round(100.0 * n_out / n_all, 2) if n_all else None,
            #: the DOFs most often beyond their limits: their share of all such values
            "beyond_limits_by_dof_pct": {d: round(100.0 * n / max(n_out, 1), 1) for d, n in worst if n},
            "cycles": cycles,
        }


def mapping_on_people(profile: Profile, ds: Dataset, cset: CycleSet,
                      people: Sequence[str] | None = None) -> MappingOnPeople:
    """The profile's direct mapping driven by each person of ``ds`` (module docstring).

    Raises ValueError for a person with fewer than two clips that start standing (one to
    calibrate on, one to score)."""
    n = max(2, round(REST_S * FPS))
    span = np.asarray(profile.dof_upper - profile.dof_lower, dtype=np.float64)
    if np.any(~(span > 0)):
        raise ValueError("profile has a DOF whose upper limit is not above its lower limit")
    rest = np.asarray(profile.dof_rest, dtype=np.float64)
    out = MappingOnPeople(cset.name)
    by_dof = np.zeros(span.size, dtype=np.int64)
    for p in people if people is not None else ds.people:
        clips = standing_clips(ds, p, cset.rest_actions)
        if len(clips) < 2:
            raise ValueError(f"{ds.name}: person {p} has {len(clips)} clip(s) that start standing; "
                             "need two (one to calibrate on, one to score)")
        calib = fill_missing(np.concatenate([c.positions[:n] for c in clips[0::2]]))
        untuned, tuned = DirectMapper(profile), DirectMapper(profile)
        tuned.tune_rest(np.median(calib, axis=0))
        out.rest_untuned[p] = [offset_pct(_mapped(untuned, c.positions[:n]), rest, span) for c in clips[1::2]]
        out.rest_tuned[p] = [offset_pct(_mapped(tuned, c.positions[:n]), rest, span) for c in clips[1::2]]
        for action in cset.cycles:
            amps = []
            tally = out.beyond.setdefault(action, [0, 0])
            for c in ds.of(p, action):
                y = _mapped(tuned, c.positions)
                bad = beyond_limits(y, profile.dof_lower, profile.dof_upper)
                tally[0] += int(bad.sum())
                tally[1] += int(bad.size)
                by_dof += bad.sum(axis=0)
                amps.append(amplitude_pct(y, span))
            if amps:
                out.amplitude.setdefault(action, {})[p] = float(np.mean(amps))
    out.beyond_by_dof = {d: int(k) for d, k in zip(profile.dof_names, by_dof)}
    return out
