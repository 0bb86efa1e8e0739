"""Training the motion classifier (paper section 4.2.2) from the designer's takes.

The runtime half lives beside the live path: the per-frame features
(:mod:`puppetry.classify.features`: the classes, the feature blocks of both recipes and what
they mean) and the trained model (:mod:`puppetry.classify.model`). This module holds the
recipes (:class:`ClassifierConfig`), the None data, the augmentation and the hyper-parameter
search, and re-exports the runtime names for older imports.

**Standardization**: see :mod:`puppetry.classify.features` (the scale floors); optionally the
position features of joints that no cycle moves weigh less (``still_pose_scale``, off).


**None data** (decisions; the paper gives no numbers). Both recipes: the designer's rest take,
and "background points": cycle feature vectors (standardized) plus independent Gaussian noise
of ``background_sigma`` (paper 1.0, robust 1.5) on every dimension, ``background_ratio`` (paper
1.0, robust 0.5) points per cycle sample. ``perturbed_none`` (off by default since 2026-12-20,
see below) adds "almost but not quite" motions
built from the designer's own takes, in body coordinates:

- *static holds*: one frame of a cycle held still (a pose on the cycle's path without motion);
- *desynchronised* cycles: the arms, one side of the body, the legs or the head play the cycle
  shifted by a quarter to three quarters of its period (estimated by autocorrelation);
- *partial* cycles: one such group frozen at rest or exaggerated 2.2x;
- optionally (``scrambled_none``) time-scrambled ones: every group wanders through the cycle's
  poses on its own random back-and-forth timeline.

and ``gesture_takes`` (6) synthetic free-motion takes of 8 s: the designer's rest pose moved
by random smooth rotations of the arms (one, the other or both), the head and the upper body
(:func:`_gestures`; the legs stay put). They teach the None class a naive user's free motion
(gesturing, leaning), which rest frames and background points do not cover. A gesture can pass
for an arm cycle, so the gesture takes go through the same conflict filter as the perturbed
motions (``gesture_filter``).

Optionally (``near_miss_none``, off) near misses: each cycle take with the motion of the joints
it moves turned into another direction (:func:`near_miss`: a knock at the place of a wave).

The perturbed motions, the gesture takes, the near misses and any ``none_takes`` (kept per 3 s
chunk, up to ``max_frames_per_take`` frames each; with ``none_augment``, robust default, also
replayed as ``augment_copies`` augmented variants worth as many frames again) are filtered: a
sample nearer (standardized) to some cycle sample than ``conflict_factor`` (2) times that
cycle's median nearest-neighbour spacing is dropped, since it would only teach the SVM that a
legitimate variant of a cycle is None; at most ``generated_ratio`` (1.0) of them per cycle
sample are kept.

**Augmentation** (robust only). Real performers are not the designer: each cycle take (and the
rest take) is also replayed as ``augment_copies`` (5) variants with a random tempo
(``augment_tempo`` 0.6-1.6, by resampling), amplitude about the rest pose (``augment_amplitude``
0.6-1.5, in body coordinates; optionally each joint's gain spread by a log-normal factor of sd
``augment_joint_gain``, as a naive user's limbs do not all exaggerate alike; off by default),
extra AR(1) jitter (uniform up to ``augment_jitter_m`` = 5 cm, tau 0.1 s), common-mode AR(1)
jitter of every joint but the torso (uniform up to ``augment_common_m`` = 2 cm: the sensor's
torso estimate jitters, and body coordinates are relative to it, so its jitter moves every other
joint alike, which the pair correlations would otherwise read as the limbs moving together), a
posture offset per limb (optional, ``augment_offset_m``, off: each hand and foot shifted by its
own constant normal offset of that sd per axis, its elbow or knee by half: a naive user holds
an arm or stands a few centimetres elsewhere than the designer) and a few short joint holds (the
runtime's fill of sensor dropouts). The ranges are wider than the
synthetic naive users' (tempo 0.7-1.4, amplitude 0.7-1.3) on purpose: a user who walks both
faster *and* bigger (a child at tempo 1.34 and amplitude 1.26, say) lies in the corner of that
box, which three uniform copies hardly visit, and fell into None or into the next faster cycle
(measured: the mammoth walk of such a user 36 % -> 98 % recognised). Body size, heading and
distance need no augmentation: steps 2-3 normalise them away. Training frames are evenly strided
down to ``max_frames_per_take`` per source take (paper 240, robust 90) to keep training (with
the CV) to a few seconds for 3 cycles + None.

**Template gate** (``template_gate``, robust default; :mod:`puppetry.classify.template`): per
class, the designer's windows of the cycle's moving joints, from the take's repetitions
(``cycle_repetitions``, else 2-4 equal chunks: :func:`gate_repetitions`) and a threshold from
the leave-one-repetition-out distances and the none takes' (or, without any, the gesture
takes'); ignored joints are never the gate's; an enrolled performer's cycle takes join the
references (not the threshold). At runtime a cycle decision farther than that
from every window becomes None. Its rescue (``template_rescue``, robust default) turns a None
decision into cycle c when the window is nearer c's windows than the designer's windows that
are not c ever come (a low quantile) and c's joints move clearly more than standing jitter.

**Hyper-parameters.** ``C`` and ``gamma`` (in units of 1/D, scikit-learn's "scale" for
standardized data) by a small grid search with *contiguous-segment* folds: every source take is
cut into ``cv_folds`` contiguous time blocks and fold k holds out block k of every take (and
every sample generated from it), so neighbouring, nearly identical frames never sit on both
sides of a split. ``balanced`` (off by default) weights the classes by their inverse frequency. The score is the mean per-class recall (balanced accuracy). For the robust
recipe the held-out blocks contain augmented variants, so the search rewards generalisation to
other tempos and amplitudes rather than memorising the designer. The grid's fits run on a
thread pool (``train_classifier(workers=...)``, default every usable CPU; libsvm trains without
the GIL), with the same result for any number of threads.


Everything is stored as explicit arrays (:meth:`MotionClassifier.to_arrays`), no pickles; the
runtime decision is :class:`puppetry.classify.svm.SvmDecision` (numpy only).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import os
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from puppetry.classify.features import (
    NONE,
    NONE_LABEL,
    FeatureExtractor,
    FeatureSettings,
    body_scale,
    fill_missing,
    hold_last,
)
from puppetry.classify.model import (
    ARRAYS_FORMAT,
    ARRAYS_VERSION,
    MAX_NONE_BIAS,
    MotionClassifier,
    biased_intercepts,
    std_block_index,
    window_amplitude,
)
from puppetry.classify.svm import SvmDecision, arrays_from_sklearn
from puppetry.classify.template import TemplateGate, build_gate
from puppetry.human import INDEX, JOINTS, NUM_JOINTS

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

__all__ = [
    "ARRAYS_FORMAT",
    "ARRAYS_VERSION",
    "NONE",
    "NONE_LABEL",
    "RECIPES",
    "ClassifierConfig",
    "FeatureExtractor",
    "FeatureSettings",
    "MotionClassifier",
    "TemplateGate",
    "body_scale",
    "estimate_period",
    "fill_missing",
    "gate_repetitions",
    "hold_last",
    "train_classifier",
]

RECIPES: tuple[str, ...] = ("paper", "robust")
#: The root of body coordinates (always at the origin there).
_TORSO = INDEX["torso"]

#: Body groups of the robust recipe's perturbed None motions (joint indices).
_GROUPS: dict[str, tuple[int, ...]] = {
    "arms": tuple(INDEX[f"{s}_{j}"] for s in ("left", "right") for j in ("elbow", "hand")),
    "legs": tuple(INDEX[f"{s}_{j}"] for s in ("left", "right") for j in ("knee", "foot")),
    "head": (INDEX["head"], INDEX["neck"]),
    "left": tuple(INDEX[f"left_{j}"] for j in ("elbow", "hand", "knee", "foot")),
}


# -- configuration ----------------------------------------------------------------------------

#: Per-recipe defaults of every :class:`ClassifierConfig` field left as None.
_RECIPE_DEFAULTS: dict[str, dict[str, Any]] = {
    "paper": {
        "derivative_window": 7,
        "summary_s": 0.0,
        "normalise_scale": False,
        "subtract_rest": False,
        "background_sigma": 1.0,
        "background_ratio": 1.0,
        "augment_copies": 0,
        "augment_common_m": 0.0,
        "augment_offset_m": 0.0,
        "still_pose_scale": 1.0,
        "ignore_joints": (),
        "near_miss_none": (),
        "none_augment": False,
        "perturbed_none": False,
        "noise_floor_m": 0.0,
        "pose_floor_m": 0.0,
        "log_std": False,
        "velocity_std": False,
        "pair_corr": False,
        "axis_share": False,
        "none_bias": 0.0,
        "enrolled_none_bias": 0.0,
        "gesture_takes": 0,
        "none_prior": False,
        "balanced": False,
        "augment_joint_gain": 0.0,
        "max_frames_per_take": 240,
        "motion_gate": 0.0,
        "template_gate": False,
        "template_rescue": False,
    },
    "robust": {
        "derivative_window": 15,
        # Measured (2026-12-20): summary_s 0.5 with augment_copies 10 took real new people
        # (UTD-MHAD s1-s4, arms set, bench/bench_real_people.py) from 63.5 to 71-72 % mean
        # per-class, but the synthetic Table 5 from 87-95 to 84-93 % and fit time x2-3; kept
        # as an option ([classifier] in DESIGN.toml), not the default. See the issue-13 note.
        "summary_s": 0.8,
        "normalise_scale": True,
        "subtract_rest": True,
        "background_sigma": 1.5,
        "background_ratio": 0.5,
        "augment_copies": 5,
        # Off since 2026-12-20: on real new people (bench/bench_real_people.py, leave-one-person-
        # out; chosen on UTD-MHAD s1-s4, arms set) the perturbed motions took real cycles into
        # None. Off: utd-arms held-out people s5-s8 63.4 -> 69.5 %, utd-legs 77.2 -> 87.2 %,
        # HDM05 80.5 -> 83.8 % mean per-class (both never used to choose), false triggers on
        # other actions 12-27 -> 13-34 %; synthetic Table 5 91.4 -> 89.9 % mean of 4 creatures.
        "perturbed_none": False,
        "noise_floor_m": 0.05,
        "pose_floor_m": 0.08,
        "log_std": False,
        "velocity_std": False,
        # balanced and augment_joint_gain (below) helped on tuning users (designer seed 11) but
        # lost 2-8 points on the benchmark's users (designer seed 1): fast cycles (dinosaur
        # run, shark fast_swim) fell into None. Off by default.
        # pair_corr with augment_common_m, on since 2026-12-20 (session 7). Chosen on UTD-MHAD
        # s1-s4 only (arms and legs sets, mean of two training seeds: one seed moves the
        # figures by 1-3 points) and the synthetic users; the benchmark's other people never
        # took part. Left-right correlations see how the limbs move together (a jog's feet in
        # antiphase), but alone they took the synthetic shark 86.3 -> 80.3 %: the sensor's
        # torso jitter, common to every body coordinate, correlated a naive user's still
        # shoulders and hips (+0.15-0.3) where the cleaner designer's did not. Training with
        # that common-mode jitter (augment_common_m 2 cm) fixed it: synthetic Table 5 (3
        # designers) dinosaur 90.7 -> 89.8, mammoth 91.9 -> 90.8, shark 85.2 -> 91.0, spider
        # 90.7 -> 93.9 %. Real dev people at none_bias 0.2: arms 74.2 -> 73.9 %, false
        # triggers on other actions 16.7 -> 13.8 %; legs 90.7 -> 93.1 %, 13.6 -> 6.7 %.
        "pair_corr": True,
        "augment_common_m": 0.02,
        # Per-limb posture offsets: an option, off (session 8). At 6 cm, on UTD-MHAD s1-s4
        # (mean of six training seeds; one seed moves a figure by 1-3 points), mean per-class
        # / false triggers on other actions: arms 77.7 / 15.4 -> 79.0 / 15.1 %, legs 94.1 / 5.6
        # -> 93.5 / 4.5 % (jog 95.8 -> 92.0 %, into walk), within the seeds' noise; the
        # synthetic shark (3 designers x 4 training seeds) 87.5 -> 85.7 %, the dinosaur 89.9 ->
        # 90.9 %. Not enough for a default that costs the shark two points.
        "augment_offset_m": 0.0,
        # Still joints' positions at half weight: an option, off (sessions 8-9). At 2, on
        # UTD-MHAD s1-s4, mean of six training seeds: arms 77.7 -> 79.0 % mean per-class (+1.3
        # paired, 5 of 6 seeds up), false triggers on other actions 15.4 -> 15.5 %; legs 94.1 ->
        # 93.9 %, 5.6 -> 5.4 %; idle 2.6 -> 2.8 / 0.9 -> 0.9 %. At 4: arms 79.5 % at 16.2 %.
        # Synthetic Table 5 (3 designers x 4 training seeds) unchanged: dinosaur 90.0, mammoth
        # 90.9, shark 87.5, spider 94.1 %. The full benchmark at 2 (session 9, all people, the
        # bench's one training seed) did not carry the gain: utd-arms 71.5 -> 71.6 % (s5-s8
        # 63.9 -> 62.9), false triggers 18.3 -> 18.7 %; utd-legs 90.6 -> 90.3 %; hdm05 92.1 ->
        # 92.1 %, false triggers 26.4 -> 25.5 %; enrolment unchanged (84.7 -> 84.3 % arms). On the
        # CI subset the enrolment gain fell from +1.9 to +0.8 points. Within the noise: off.
        "still_pose_scale": 1.0,
        # A designer's choice, so empty by default (session 9). legs + head on UTD-MHAD s1-s4's
        # arms set (six training seeds): 77.7 -> 79.8 % mean per-class, false triggers 15.4 ->
        # 15.9 %, idle 2.6 -> 3.2 %; on all eight people (one seed) 71.5 -> 71.8 %, 18.3 -> 17.6 %.
        "ignore_joints": (),
        # Near misses (session 10): an option, off. "xz" on UTD-MHAD s1-s4 (three training
        # seeds): arms 76.8 / 15.5 -> 77.3 / 11.3 % mean per-class / false triggers on other
        # actions, legs 93.8 / 7.4 -> 92.7 / 6.9 % (jog and boxing into None); xz + xy + yz took
        # legs to 87.4 %. Off for the legs' loss. All people afterwards (one seed, nothing chosen
        # on it): utd-arms 71.5 / 18.3 -> 71.3 / 14.3, utd-legs 90.6 / 3.75 -> 89.7 / 3.49,
        # hdm05 92.1 / 26.4 -> 93.4 / 21.7 %.
        "near_miss_none": (),
        # The none takes replayed as augmented variants too (session 7; UTD-MHAD s1-s4, mean
        # of two seeds, none_bias 0.3): arms 76.1 -> 77.5 %, false triggers on other actions
        # 15.8 -> 14.9 %; legs 93.5 -> 94.2 %, 8.6 -> 6.6 %; idle 2.3 -> 2.5 / 0.6 -> 0.9 %.
        "none_augment": True,
        # Measured (2026-12-20) on UTD-MHAD s1-s4 as designers and users (arms and legs sets),
        # the people the gate was chosen on; the benchmark's other people never took part.
        # Axis shares moved the whole trade curve: at the false-trigger rate of the default
        # before them, cycle recall +5 points (arms) and +2-3 (legs).
        # none_bias: the largest bias whose false triggers on other actions stay at or under
        # the previous default's on both sets. Session 6 (shares, before pair_corr): 0.2.
        # Session 7 (pair_corr + common-mode jitter; mean of two seeds; previous default arms
        # 74.2 % / 16.7 % false triggers, legs 90.7 % / 13.6 %): 0.2 / 0.3 / 0.35 gave arms
        # 73.9 / 76.1 / 77.3 % at 13.8 / 15.8 / 17.0 %, legs 93.1 / 93.5 / 93.6 % at 6.7 / 8.6 /
        # 9.6 %; 0.35 is over the arms bound (17.0 > 16.7 %), so 0.3.
        "axis_share": True,
        "none_bias": 0.3,
        # enrolled_none_bias: by the same rule, the largest bias (steps of 0.15) whose false
        # triggers with each user enrolled (their first repetition of each cycle) stay at the
        # zero-shot classifier's at none_bias 0.3, on the same sessions. UTD-MHAD s1-s4,
        # three training seeds (2026-12-21; mean per-class % / false triggers on other
        # actions %): zero-shot 81.2 / 8.25 (arms), 93.9 / 1.25 (legs); enrolled at -0.15 /
        # 0 / 0.15 / 0.3: arms 84.8 / 7.18, 87.3 / 8.29, 89.4 / 9.62, 90.5 / 11.15; legs
        # 99.0 / 0.94, 99.1 / 1.15, 99.1 / 1.44, 99.1 / 1.80. So 0 (arms equal within 0.04,
        # the seeds span 7.9-8.5): enrolment is taken as recall, not as false triggers.
        "enrolled_none_bias": 0.0,
        # Gesture takes, filtered (gesture_filter) against the cycles: measured over 3 designers
        # x 10 users (Table-5 protocol), +1.2 points of class accuracy on average over the
        # augmentation alone, most of it free motion kept in None (mammoth, spider).
        "gesture_takes": 6,
        # The shipped idle prior (puppetry.design.priors) measured on UTD-MHAD s1-s4 (arms):
        # idle false triggers on ReActIdle people outside it 16.7 -> 9.6 %, but clap 65.8 ->
        # 55.2 % and the mean per-class 70.4 -> 67.5 %: an option, not the default.
        "none_prior": False,
        "balanced": False,
        "augment_joint_gain": 0.0,
        "max_frames_per_take": 90,
        # Measured (2026-12-20) on UTD-MHAD s1-s4 (arms set) with ReActIdle persons 000/002 as
        # the idle standing (all development data; the reported idle people are 003/007/008):
        # 0 / 0.15 / 0.2 / 0.25 / 0.35 / 0.5 took idle false triggers 22.4 / 4.2 / 2.8 / 1.9 /
        # 1.0 / 0.3 %, the mean per-class 70.4 / 70.4 / 70.4 / 70.1 / 65.8 / 58.2 % and the
        # designer's own held-out repetitions (0 / 0.15 / 0.2 / 0.25) 92.6 / 92.6 / 92.3 /
        # 91.4 %. The rule: the largest gate costing at most half a point on either accuracy.
        "motion_gate": 0.2,
        # Template gate (puppetry.classify.template), on since 2026-12-21. Chosen on UTD-MHAD
        # s1-s4 (arms and legs sets, three training seeds) with ReActIdle 000/002 as idle
        # standing, the development people only; the benchmark's other people never took part.
        # Mean per-class / false triggers on other actions / idle: arms 76.8 / 15.5 / 2.6 ->
        # 78.1 / 7.6 / 1.0 %, legs 93.8 / 7.4 / 0.9 -> 93.7 / 1.1 / 0.1 % (boxing 87.7 -> 81.5).
        # Window 15, joint fraction 0.3, threshold max(1.5 x p95 of the leave-one-repetition-out
        # distances, p10 of the none takes' distances) (the template_* fields below).
        "template_gate": True,
        # Its rescue, on since 2026-12-21 (session 12), chosen the same way (development people
        # only, seed 0, then seeds 1-2 to confirm): a None frame whose window is nearer a
        # cycle's windows than the 1st percentile of the designer's not-that-cycle windows (none
        # takes, other cycles) and that moves the cycle's joints at least as much as the 5th
        # percentile of the designer's repetitions becomes that cycle. Arms 78.1 / 7.6 / 1.0
        # -> 82.0 / 8.6 / 1.2 %, legs 93.7 / 1.1 / 0.1 -> 94.0 / 1.3 / 0.2 % (3 seeds). Tried
        # and dropped: the 2nd / 5th percentile (more false triggers, +1-5 points), half the
        # motion (idle 1.6 %), and requiring 4-8 frames in a row or the same cycle within the
        # last 15 frames (most of the gain gone: the frames rescued are short gaps).
        "template_rescue": True,
    },
}


@dataclass(frozen=True)
class ClassifierConfig:
    """Training recipe of the motion classifier.

    ``recipe="paper"`` is section 4.2.2 as written (135-D per-frame features, background
    points, rest frames); ``recipe="robust"`` adds body-size and rest-pose normalisation, a
    longer derivative window, window summary features, augmentation and perturbed None motions
    (see the module docstring). Fields left as None take the recipe's default; any can be set
    explicitly to mix.
    """

    recipe: str = "robust"
    derivative_window: int | None = None
    summary_s: float | None = None
    normalise_scale: bool | None = None
    subtract_rest: bool | None = None
    background_sigma: float | None = None
    background_ratio: float | None = None
    augment_copies: int | None = None
    perturbed_none: bool | None = None
    noise_floor_m: float | None = None
    pose_floor_m: float | None = None
    log_std: bool | None = None
    velocity_std: bool | None = None
    #: Left-right correlation features over the summary window (see FeatureSettings).
    pair_corr: bool | None = None
    #: Per-joint axis shares of the window motion (FeatureSettings.axis_share): which way a
    #: joint moves, whatever its amplitude.
    axis_share: bool | None = None
    #: Least spread (standardization scale) of an axis-share dimension: people move a joint in
    #: roughly the designer's direction, not exactly.
    share_floor: float = 0.3
    #: Shift of every None-versus-cycle pair decision of the trained SVM towards the cycle
    #: (libsvm's one-vs-one vote): the operating point between cycle recall and false triggers.
    none_bias: float | None = None
    #: ``none_bias`` of a classifier fitted with a performer's enrolment takes
    #: (``performer_takes``): enrolment lifts the whole trade curve, and this point takes the
    #: gain as cycle recall at about the zero-shot classifier's false-trigger rate.
    enrolled_none_bias: float | None = None
    #: Synthetic free-motion None takes (8 s each) generated from the designer's rest pose.
    gesture_takes: int | None = None
    #: Pass the gesture takes through the conflict filter (like the perturbed motions).
    gesture_filter: bool = True
    #: Real people's idle standing (the shipped prior, :func:`puppetry.design.priors.none_prior`)
    #: as None samples, each calibrated to its own rest and scaled to the designer, filtered.
    none_prior: bool | None = None
    #: None samples kept from the prior (evenly strided over its frames).
    prior_frames: int = 600
    #: Pass the designer's none takes through the conflict filter (like the generated motions).
    none_filter: bool = True
    #: Training frames kept per source take after warm-up (evenly strided beyond this).
    max_frames_per_take: int | None = None
    #: Generated (perturbed) None samples kept, per cycle-class sample.
    generated_ratio: float = 1.0
    #: A generated None sample nearer to a class sample than this many times the class's
    #: median nearest-neighbour spacing is dropped.
    conflict_factor: float = 2.0
    #: Also generate time-scrambled None motions (off by default: measured on the synthetic
    #: naive users they take more cycle frames into None than they keep free motion out).
    scrambled_none: bool = False
    balanced: bool | None = None
    #: Motion gate (:meth:`MotionClassifier.gate`): a cycle decision needs the cycle's own
    #: joints (those moving at least half as much as its most moving joint in the designer's
    #: take) to move at least this fraction of the designer's median summed amplitude; 0 = off.
    motion_gate: float | None = None
    augment_tempo: tuple[float, float] = (0.6, 1.6)
    augment_amplitude: tuple[float, float] = (0.6, 1.5)
    augment_jitter_m: float = 0.05
    #: Replay the ``none_takes`` as augmented variants too (``augment_copies`` of them, each
    #: kept at 1/``augment_copies`` of the take's frames), as the cycle takes are.
    none_augment: bool | None = None
    #: Common-mode AR(1) jitter of every joint but the torso (uniform sd up to this, metres):
    #: the torso's own sensor jitter, as body coordinates see it (see :func:`_augment`).
    augment_common_m: float | None = None
    #: Standardization scale of the still joints' position features (``pos``, ``mean``) times
    #: this: a joint that no cycle moves (:func:`_still_joints`) says where a person stands and
    #: holds it, which differs between people and tells no cycle from another. 1 = off.
    still_pose_scale: float | None = None
    #: Body parts the classifier does not look at: joint names or the groups of
    #: :data:`JOINT_GROUPS` (``"legs"``: hips, knees and feet). A designer's choice for cycles
    #: that live in the rest of the body (arm gestures, a seated performer): every feature of
    #: those joints is standardized away (:data:`IGNORE_SCALE`), so how a performer stands or
    #: shifts their weight neither vetoes nor triggers a cycle. Empty = every joint counts.
    ignore_joints: tuple[str, ...] | None = None
    #: Near-miss None motions, made from the designer's own cycle takes: each take with its
    #: moving joints' motion turned to another direction, the axes of each named plane swapped
    #: (:data:`NEAR_MISS_PLANES`: ``"xz"``, side to side <-> forward and back, makes a knock of
    #: a wave). The same limbs at the same place, moving another way, are None; replayed as the
    #: none takes are (augmented, filtered against the classes). Empty = off.
    near_miss_none: tuple[str, ...] | None = None
    #: Posture offset per limb (metres, sd per axis): each hand and foot of a variant shifted
    #: by its own constant normal offset, its elbow or knee by half (see :func:`_augment`).
    augment_offset_m: float | None = None
    #: Per-joint amplitude spread of the augmentation (sd of the log gain; 0 = one gain for
    #: the whole body): a naive user's limbs do not all exaggerate alike.
    augment_joint_gain: float | None = None
    #: Template gate (:mod:`puppetry.classify.template`): after the SVM and the motion gate, a
    #: cycle decision becomes None when the last ``template_window`` frames of the class's
    #: joints look like none of the designer's windows of that cycle.
    template_gate: bool | None = None
    #: Frames of the template gate's window (at most the feature history).
    template_window: int = 15
    #: The gate looks at the joints moving at least this fraction of the class's most moving one.
    template_joint_fraction: float = 0.3
    #: Threshold: ``template_factor`` times this quantile of the designer's leave-one-repetition-
    #: out distances ...
    template_quantile: float = 0.95
    template_factor: float = 1.5
    #: ... and never below this quantile of the designer's none takes' distances to the class.
    template_none_quantile: float = 0.1
    #: The template gate's rescue (:mod:`puppetry.classify.template`; only with
    #: ``template_gate``): a None decision whose window is very like a cycle's becomes it.
    template_rescue: bool | None = None
    #: Rescue threshold: this quantile of the distances of the designer's windows that are not
    #: the cycle (none takes, other cycles' repetitions) to its references ...
    template_rescue_quantile: float = 0.01
    #: ... and the cycle's joints must move at least this times the 5th percentile of the RMS
    #: displacement of the designer's windows of it.
    template_rescue_motion: float = 1.0
    #: ... and at least this times the median RMS of the rest take's windows (the designer's
    #: when trained, the performer's when calibrated): standing jitter is not a small cycle.
    template_rescue_noise: float = 3.0
    c_grid: tuple[float, ...] = (3.0, 30.0)
    gamma_grid: tuple[float, ...] = (0.5, 1.0, 2.0)
    cv_folds: int = 3

    def __post_init__(self) -> None:
        if self.recipe not in RECIPES:
            raise ValueError(f"recipe must be one of {RECIPES}, got {self.recipe!r}")
        for name, value in _RECIPE_DEFAULTS[self.recipe].items():
            if getattr(self, name) is None:
                object.__setattr__(self, name, value)
        for name in ("none_bias", "enrolled_none_bias"):
            bias = getattr(self, name)
            if isinstance(bias, bool) or not isinstance(bias, (int, float)) or not math.isfinite(bias) \
                    or abs(bias) > MAX_NONE_BIAS:
                raise ValueError(f"{name} must be a number within +-{MAX_NONE_BIAS:g}, got {bias!r}")
        if int(self.derivative_window or 0) < 3:  # type: ignore[arg-type]
            raise ValueError("derivative_window must be at least 3")
        for name, least, strict in (("still_pose_scale", 0.0, True), ("augment_offset_m", 0.0, False)):
            value = float(getattr(self, name))
            if not math.isfinite(value) or value < least or (strict and value == least):
                bound = "greater than 0 (1 = off)" if strict else "0 or more (metres; 0 = off)"
                raise ValueError(f"{name} must be finite and {bound}, got {value!r}")
        for name in ("ignore_joints", "near_miss_none"):  # a name or a list of names (TOML)
            value = getattr(self, name) or ()
            object.__setattr__(self, name, (value,) if isinstance(value, str) else tuple(value))
        ignored_joint_mask(self.ignore_joints or ())  # names checked here, by name
        planes = self.near_miss_none or ()
        bad = [p for p in planes if p not in NEAR_MISS_PLANES]
        if bad:
            raise ValueError(f"near_miss_none: unknown plane {bad[0]!r}; use any of "
                             f"{', '.join(map(repr, NEAR_MISS_PLANES))} (body axes: x side to side, "
                             "y up, z front to back)")
        w = self.template_window
        if isinstance(w, bool) or not isinstance(w, int) or w < 2:
            raise ValueError(f"template_window must be an integer of at least 2 frames, got {w!r}")
        for name, lo, hi, lo_open in (("template_joint_fraction", 0.0, 1.0, True),
                                      ("template_quantile", 0.0, 1.0, False),
                                      ("template_none_quantile", 0.0, 1.0, False),
                                      ("template_rescue_quantile", 0.0, 1.0, False)):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and (lo < value if lo_open else lo <= value) and value <= hi):
                raise ValueError(f"{name} must be in {'(' if lo_open else '['}{lo:g}, {hi:g}], got {value!r}")
        factor = float(self.template_factor)
        if not (math.isfinite(factor) and factor > 0.0):
            raise ValueError(f"template_factor must be finite and greater than 0, got {factor!r}")
        for name in ("template_rescue_motion", "template_rescue_noise"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be finite and 0 or more, got {value!r}")
        if self.cv_folds < 2 and (len(self.c_grid) > 1 or len(self.gamma_grid) > 1):
            raise ValueError("a grid search needs cv_folds >= 2")


# -- training ---------------------------------------------------------------------------------


@dataclass
class _Samples:
    """Feature rows with their class label and CV block (the source take's time block)."""

    x: list[FloatArray] = field(default_factory=list)
    y: list[IntArray] = field(default_factory=list)
    block: list[IntArray] = field(default_factory=list)

    def add(self, x: FloatArray, label: int, block: IntArray) -> None:
        self.x.append(x)
        self.y.append(np.full(x.shape[0], label, dtype=np.int64))
        self.block.append(np.asarray(block, dtype=np.int64))

    def arrays(self) -> tuple[FloatArray, IntArray, IntArray]:
        return np.concatenate(self.x), np.concatenate(self.y), np.concatenate(self.block)


def _positions(take: Any) -> FloatArray:
    p = np.asarray(getattr(take, "positions", take), dtype=np.float64)
    if p.ndim != 3 or p.shape[1:] != (NUM_JOINTS, 3):
        raise ValueError(f"a take must be (T, {NUM_JOINTS}, 3), got {p.shape}")
    return p


def _blocks(source_frames: FloatArray, n_source: int, folds: int) -> IntArray:
    """CV block of each sample from its (fractional) frame index in a source take of n frames."""
    b = np.floor(np.asarray(source_frames) / max(n_source, 1) * folds).astype(np.int64)
    return np.clip(b, 0, folds - 1)


def _keep(n: int, warmup: int, max_frames: int) -> IntArray:
    """Frame indices kept for training: after the warm-up, evenly strided to ``max_frames``."""
    idx = np.arange(min(warmup, max(n - 1, 0)), n)
    if idx.size > max_frames:
        idx = idx[np.linspace(0, idx.size - 1, max_frames).round().astype(np.int64)]
    return idx


def _resample(x: FloatArray, tempo: float) -> tuple[FloatArray, FloatArray]:
    """Replay (T, ...) at ``tempo`` times the speed (linear interpolation); source frame times."""
    n = x.shape[0]
    src = np.arange(0.0, n - 1, tempo)
    i0 = np.floor(src).astype(np.int64)
    w = (src - i0).reshape((-1,) + (1,) * (x.ndim - 1))
    i1 = np.minimum(i0 + 1, n - 1)
    return (1.0 - w) * x[i0] + w * x[i1], src


def _ar1_noise(shape: tuple[int, ...], rho: float, rng: np.random.Generator) -> FloatArray:
    from scipy.signal import lfilter

    e = rng.standard_normal(shape)
    e[1:] *= math.sqrt(1.0 - rho * rho)
    return lfilter([1.0], [1.0, -rho], e, axis=0)  # type: ignore[no-any-return]


def _augment(
    body: FloatArray, rest: FloatArray, config: ClassifierConfig, fps: float,
    rng: np.random.Generator, tempo: bool = True,
) -> tuple[FloatArray, FloatArray]:
    """One variant of a take in body coordinates (T, 15, 3) and each frame's source time."""
    x = body
    src = np.arange(x.shape[0], dtype=np.float64)
    if tempo:
        x, src = _resample(x, float(rng.uniform(*config.augment_tempo)))
    amp: float | FloatArray = float(rng.uniform(*config.augment_amplitude))
    if config.augment_joint_gain:
        amp = amp * np.exp(float(config.augment_joint_gain) * rng.standard_normal((NUM_JOINTS, 1)))
    x = rest + amp * (x - rest)
    if config.augment_jitter_m > 0:
        rho = math.exp(-1.0 / (0.1 * fps))
        sd = float(rng.uniform(0.0, config.augment_jitter_m))
        x = x + sd * _ar1_noise(x.shape, rho, rng)
    if config.augment_common_m:
        # The sensor's torso estimate jitters too, and body coordinates are relative to it: that
        # jitter moves every other joint alike. It is what pair correlations see (two still
        # shoulders of a user at 3.5 m correlate at +0.2 from it alone), so train with it.
        rho = math.exp(-1.0 / (0.1 * fps))
        sd = float(rng.uniform(0.0, float(config.augment_common_m)))
        common = sd * _ar1_noise((x.shape[0], 1, 3), rho, rng)
        x = x + common
        x[:, _TORSO] -= common[:, 0]
    if config.augment_offset_m:
        # A naive user holds an arm, or stands, a few centimetres elsewhere than the designer
        # did, for the whole take; the limb's middle joint moves half as far as its end.
        x = x + _limb_offsets(float(config.augment_offset_m), rng)
    # Short holds of single joints, as the runtime's fill produces for sensor dropouts.
    x = x.copy()
    for _ in range(max(1, x.shape[0] // 60)):
        j = int(rng.integers(NUM_JOINTS))
        a = int(rng.integers(1, max(2, x.shape[0] - 8)))
        b = min(x.shape[0], a + int(rng.integers(2, 9)))
        x[a:b, j] = x[a - 1, j]
    return x, src


#: Named groups of joints for ``ignore_joints`` (any of the 15 joint names is accepted too).
JOINT_GROUPS: dict[str, tuple[str, ...]] = {
    "legs": tuple(f"{s}_{j}" for s in ("left", "right") for j in ("hip", "knee", "foot")),
    "arms": tuple(f"{s}_{j}" for s in ("left", "right") for j in ("shoulder", "elbow", "hand")),
    **{f"{s}_leg": tuple(f"{s}_{j}" for j in ("hip", "knee", "foot")) for s in ("left", "right")},
    **{f"{s}_arm": tuple(f"{s}_{j}" for j in ("shoulder", "elbow", "hand")) for s in ("left", "right")},
    "head": ("head", "neck"),
}
#: The standardization scale of an ignored joint's features is multiplied by this: a
#: performer's 10-sd difference there moves the SVM's input by 0.01 (the profile format and the
#: live path stay as they are).
IGNORE_SCALE = 1e3


def ignored_joint_mask(names: Iterable[str]) -> NDArray[np.bool_]:
    """Joints (15,) named by ``names`` (joint names or :data:`JOINT_GROUPS`); a ValueError
    names what is unknown, or says so when nothing but the torso would be left."""
    out = np.zeros(NUM_JOINTS, dtype=bool)
    for name in names:
        members = JOINT_GROUPS.get(name, (name,) if name in INDEX else None)
        if members is None:
            raise ValueError(f"ignore_joints: unknown joint or group {name!r}; use one of "
                             f"{sorted(JOINT_GROUPS)} or a joint name ({', '.join(JOINTS)})")
        for j in members:
            out[INDEX[j]] = True
    if out.sum() >= NUM_JOINTS - 1:
        raise ValueError("ignore_joints leaves no joint but the torso to recognise a cycle by")
    return out


def _still_joints(bodies: Iterable[FloatArray], ratio: float = 0.3) -> NDArray[np.bool_]:
    """Joints (15,) that no cycle take (body coordinates, T x 15 x 3) moves: in every take,
    the joint's spread over the take (norm of its per-axis std) is under ``ratio`` of the take's
    most moving joint's."""
    moving = np.zeros(NUM_JOINTS, dtype=bool)
    for body in bodies:
        moving |= _moving_joints(body, ratio)
    return ~moving


def _moving_joints(body: FloatArray, ratio: float) -> NDArray[np.bool_]:
    """Joints (15,) whose spread over the take (norm of the per-axis std) is at least ``ratio``
    of the take's most moving joint's."""
    spread = np.linalg.norm(np.nanstd(body, axis=0), axis=-1)
    return np.asarray(spread >= ratio * float(np.nanmax(spread)))


#: The planes of ``near_miss_none``: the axis order of a joint's motion once that plane's two
#: body axes (x side to side, y up, z front to back) are swapped.
NEAR_MISS_PLANES: dict[str, tuple[int, int, int]] = {"xz": (2, 1, 0), "xy": (1, 0, 2), "yz": (0, 2, 1)}


def near_miss(body: FloatArray, plane: str, ratio: float = 0.3) -> FloatArray:
    """A near miss of one cycle take (body coordinates, T x 15 x 3): its moving joints
    (:func:`_moving_joints`, the rule of :func:`_still_joints`) move about the same mean
    position, with the two axes of ``plane`` swapped in their motion; the other joints are as
    they were."""
    mean = np.nanmean(body, axis=0, keepdims=True)
    moving = _moving_joints(body, ratio)
    out = body.copy()
    dev = body[:, moving] - mean[:, moving]
    out[:, moving] = mean[:, moving] + dev[..., list(NEAR_MISS_PLANES[plane])]
    return out


#: The limbs of the posture offsets: (middle joint, end joint).
_LIMBS: tuple[tuple[int, int], ...] = tuple(
    (INDEX[f"{side}_{mid}"], INDEX[f"{side}_{end}"])
    for side in ("left", "right") for mid, end in (("elbow", "hand"), ("knee", "foot"))
)


def _limb_offsets(sd: float, rng: np.random.Generator) -> FloatArray:
    """One constant posture offset (15, 3) per limb: its end joint by N(0, sd) per axis, its
    middle joint by half of that; the torso, head, neck, shoulders and hips stay."""
    off = np.zeros((NUM_JOINTS, 3))
    for mid, end in _LIMBS:
        o = sd * rng.standard_normal(3)
        off[end] = o
        off[mid] = 0.5 * o
    return off


def estimate_period(x: FloatArray, fps: float, min_s: float = 0.3) -> int:
    """Period in frames of a cyclic take (T, ...) from its autocorrelation's highest peak."""
    flat = np.asarray(x, dtype=np.float64).reshape(x.shape[0], -1)
    flat = flat - flat.mean(axis=0)
    n = flat.shape[0]
    lo = max(2, round(min_s * fps))
    hi = max(lo + 1, n // 2)
    energy = float(np.sum(flat * flat)) / n
    if energy <= 0.0:
        return lo
    ac = np.array([float(np.sum(flat[: n - k] * flat[k:])) / (n - k) for k in range(lo, hi)])
    return int(lo + int(np.argmax(ac)))


def _perturbed(
    body: FloatArray, rest: FloatArray, fps: float, hold: int, rng: np.random.Generator,
    scrambled: bool = False,
) -> list[tuple[FloatArray, FloatArray]]:
    """Robust None motions from one cycle take in body coordinates (see the module docstring)."""
    n = body.shape[0]
    period = estimate_period(body, fps)
    out: list[tuple[FloatArray, FloatArray]] = []
    # Static holds: a few frames of the cycle, each held for twice the summary window.
    length = max(2 * hold, round(0.5 * fps))
    for k in rng.choice(n, size=min(n, 6), replace=False):
        out.append((np.repeat(body[k : k + 1], length, axis=0), np.full(length, float(k))))
    dev = body - rest
    for group in ("arms", "left", "legs", "head"):
        idx = list(_GROUPS[group])
        # Desynchronised: the group plays the cycle shifted by a quarter to three quarters.
        shift = round(period * rng.uniform(0.25, 0.75))
        x = body.copy()
        x[:, idx] = rest[idx] + np.roll(dev[:, idx], shift, axis=0)
        out.append((x, np.arange(n, dtype=np.float64)))
        # Partial: the group frozen at rest, or exaggerated.
        for gain in (0.0, 2.2):
            x = body.copy()
            x[:, idx] = rest[idx] + gain * dev[:, idx]
            out.append((x, np.arange(n, dtype=np.float64)))
    # Time-scrambled: every body group wanders through the cycle's poses on its own random,
    # smooth, back-and-forth timeline (gestures made of the cycle's material, no rhythm).
    parts = [list(_GROUPS["arms"][:2]), list(_GROUPS["arms"][2:]), list(_GROUPS["legs"]),
             [j for j in range(NUM_JOINTS) if j not in _GROUPS["arms"] + _GROUPS["legs"]]]
    for _ in range(4 if scrambled else 0):
        x = np.empty_like(body)
        for idx in parts:
            x[:, idx] = rest[idx] + _wander(dev[:, idx], fps, rng)
        out.append((x, np.arange(n, dtype=np.float64)))
    return out


#: Joints moved with each chain of the synthetic gestures (parent joint first = the pivot).
_ARM_CHAINS: tuple[tuple[int, tuple[int, ...], tuple[int, ...]], ...] = tuple(
    (INDEX[f"{s}_shoulder"], (INDEX[f"{s}_elbow"], INDEX[f"{s}_hand"]), (INDEX[f"{s}_hand"],))
    for s in ("left", "right")
)
_UPPER: tuple[int, ...] = tuple(
    INDEX[j] for j in ("neck", "head", "left_shoulder", "right_shoulder", "left_elbow",
                       "right_elbow", "left_hand", "right_hand")
)


def _smooth(n: int, fps: float, rng: np.random.Generator, bandwidth_hz: float) -> FloatArray:
    """Gaussian noise low-passed to about ``bandwidth_hz`` (n,), unit std."""
    from scipy.ndimage import gaussian_filter1d

    sigma = fps / (2.0 * math.pi * bandwidth_hz)
    pad = int(4 * sigma) + 1
    x = gaussian_filter1d(rng.standard_normal(n + 2 * pad), sigma)[pad : pad + n]
    sd = float(np.std(x))
    return x / sd if sd > 0 else x  # type: ignore[no-any-return]


def _rotate(v: FloatArray, rotvec: FloatArray) -> FloatArray:
    """Rodrigues: vectors (T, k, 3) rotated by per-frame rotation vectors (T, 3)."""
    ang = np.linalg.norm(rotvec, axis=-1, keepdims=True)  # (T, 1)
    axis = rotvec / np.maximum(ang, 1e-12)
    c, s = np.cos(ang)[:, None], np.sin(ang)[:, None]  # (T, 1, 1)
    a = axis[:, None, :]
    cross = np.cross(a, v)
    dot = np.sum(a * v, axis=-1, keepdims=True)
    return v * c + cross * s + a * dot * (1.0 - c)  # type: ignore[no-any-return]


def _gestures(rest: FloatArray, n: int, fps: float, rng: np.random.Generator) -> FloatArray:
    """Free-motion-like None data (T, 15, 3) in root coordinates from a rest pose (15, 3).

    Decision (the paper has no None motion beyond rest): a real designer session can record
    some free motion, but a designer may not; so the designer's own rest pose is moved by
    random smooth rotations of the body's chains, piecewise in segments of 1.5-4 s with
    half-second fades: each arm swings about its shoulder (one arm, both, or neither) with the
    forearm bending about the elbow, at 0.3-1.2 Hz, the head turns and nods, and the upper
    body leans slowly (a weight shift). The legs stay put: stepping in place is too close to
    the gait cycles to be safely None (measured: with stepping stretches added, real walking
    in CMU 131_02 fell from 100 % to 85 % recognised, the synthetic panel gained nothing).
    """
    x = np.repeat(rest[None], n, axis=0)
    ramp = max(1, round(0.5 * fps))
    start = 0
    while start < n:
        length = round(float(rng.uniform(1.5, 4.0)) * fps)
        stop = min(n, start + length + ramp)
        seg = stop - start
        w = np.ones(seg)
        r = min(ramp, seg // 2)
        if r > 0:
            e = 0.5 - 0.5 * np.cos(np.pi * np.arange(r) / r)
            w[:r], w[seg - r :] = e, e[::-1]
        sl = slice(start, stop)
        mode = int(rng.integers(4))  # 0: left arm, 1: right arm, 2: both, 3: head and lean
        for side, (pivot, chain, hand) in enumerate(_ARM_CHAINS):
            if mode == 3 or (mode < 2 and mode != side):
                continue
            amp = float(rng.uniform(0.3, 1.0))
            rv = np.stack([amp * a * _smooth(seg, fps, rng, float(rng.uniform(0.3, 1.2)))
                           for a in (0.9, 0.5, 0.6)], axis=-1) * w[:, None]
            idx = list(chain)
            x[sl, idx] = x[sl, pivot : pivot + 1] + _rotate(x[sl, idx] - x[sl, pivot : pivot + 1], rv)
            elbow = chain[0]
            bend = np.zeros((seg, 3))
            bend[:, 0] = 0.8 * amp * np.abs(_smooth(seg, fps, rng, float(rng.uniform(0.3, 1.2)))) * w
            hj = list(hand)
            x[sl, hj] = x[sl, elbow : elbow + 1] + _rotate(x[sl, hj] - x[sl, elbow : elbow + 1], bend)
        head = [INDEX["head"]]
        neck = INDEX["neck"]
        rv = np.stack([a * _smooth(seg, fps, rng, 0.5) for a in (0.15, 0.3, 0.05)], -1) * w[:, None]
        x[sl, head] = x[sl, neck : neck + 1] + _rotate(x[sl, head] - x[sl, neck : neck + 1], rv)
        if mode == 3 or rng.uniform() < 0.3:
            lean = np.stack([a * _smooth(seg, fps, rng, 0.25) for a in (0.08, 0.1, 0.08)], -1)
            up = list(_UPPER)
            x[sl, up] = _rotate(x[sl, up], lean * w[:, None])  # about the torso (the origin)
        start += length
    return x




def _noise_feature_std(
    ext: FeatureExtractor, rest: FloatArray, jitter_m: float, rng: np.random.Generator
) -> FloatArray:
    """Per-dimension std of the features of a still pose under AR(1) jitter of ``jitter_m``."""
    fps = ext.settings.fps
    n = round(20.0 * fps)
    x = rest[None] + jitter_m * _ar1_noise((n, NUM_JOINTS, 3), math.exp(-1.0 / (0.1 * fps)), rng)
    f = ext.features_of_body(x)[ext.warmup :]
    return f.std(axis=0)  # type: ignore[no-any-return]


def _wander(dev: FloatArray, fps: float, rng: np.random.Generator) -> FloatArray:
    """``dev`` (T, ...) replayed along a random smooth timeline that drifts back and forth."""
    from scipy.ndimage import gaussian_filter1d

    n = dev.shape[0]
    speed = gaussian_filter1d(rng.standard_normal(n), sigma=0.3 * fps)
    speed *= 1.5 / max(float(np.std(speed)), 1e-9)  # frames per frame: forwards, backwards
    phase = float(rng.uniform(0, n)) + np.cumsum(speed)
    i0 = np.floor(phase).astype(np.int64)
    w = (phase - i0).reshape((-1,) + (1,) * (dev.ndim - 1))
    amp = float(rng.uniform(0.5, 1.5))
    return amp * ((1.0 - w) * dev[i0 % n] + w * dev[(i0 + 1) % n])  # type: ignore[no-any-return]


def _nn_distance(a: FloatArray, b: FloatArray) -> FloatArray:
    """For each row of a, the Euclidean distance to its nearest row of b."""
    d2 = np.einsum("id,id->i", a, a)[:, None] + np.einsum("jd,jd->j", b, b)[None, :] - 2 * a @ b.T
    return np.sqrt(np.maximum(d2.min(axis=1), 0.0))  # type: ignore[no-any-return]


def _balanced_accuracy(y: IntArray, pred: IntArray) -> float:
    labels = np.unique(y)
    return float(np.mean([np.mean(pred[y == c] == c) for c in labels]))


def _usable_cpus() -> int:
    """The CPUs this process may run on (its affinity where the OS has one)."""
    affinity = getattr(os, "sched_getaffinity", None)
    return len(affinity(0)) if affinity is not None else max(1, os.cpu_count() or 1)


def _grid_fold_scores(grid: Sequence[tuple[float, float]], z: FloatArray, y: NDArray[np.int64],
                      blocks: NDArray[np.int64], folds: int, class_weight: str | None,
                      workers: int | None) -> list[list[float]]:
    """Per grid point (C, gamma per dimension), the balanced accuracy of each held-out fold.

    The fits are independent and libsvm releases the GIL while it trains, so they run on a
    thread pool: on 2 cores the grid search takes about half the time. Each fold's score
    does not depend on the order they finish in, so any ``workers`` gives the same scores."""
    from concurrent.futures import ThreadPoolExecutor

    from sklearn.svm import SVC

    dim = z.shape[1]
    # A fold counts if it holds samples out and leaves at least two classes to train on.
    valid = [k for k in range(folds) if np.any(blocks == k) and len(np.unique(y[blocks != k])) >= 2]
    jobs = [(i, k) for i in range(len(grid)) for k in valid]

    def score(job: tuple[int, int]) -> float:
        (c_val, g_val), k = grid[job[0]], job[1]
        tr, te = blocks != k, blocks == k
        m = SVC(C=c_val, gamma=g_val / dim, kernel="rbf", class_weight=class_weight).fit(z[tr], y[tr])
        # The held-out fold through the numpy decision (the runtime's, one kernel matmul):
        # libsvm's per-sample predict cost as much as the fits.
        fold = arrays_from_sklearn(m)
        dec = SvmDecision(fold["support_vectors"], fold["dual_coef"], fold["intercept"],
                          fold["n_support"], float(fold["gamma"]), fold["classes"])
        return _balanced_accuracy(y[te], dec.predict(z[te]))

    n = workers if workers is not None else _usable_cpus()
    if n == 1 or len(jobs) < 2:
        results = [score(j) for j in jobs]
    else:
        with ThreadPoolExecutor(max_workers=min(n, len(jobs))) as pool:
            results = list(pool.map(score, jobs))
    out: list[list[float]] = [[] for _ in grid]
    for (i, _), r in zip(jobs, results, strict=True):
        out[i].append(r)
    return out


def train_classifier(
    cycle_takes: Mapping[str, Any],
    rest_take: Any,
    fps: float,
    config: ClassifierConfig | None = None,
    rng: np.random.Generator | None = None,
    none_takes: list[Any] | None = None,
    performer_takes: Sequence[tuple[Mapping[str, Any], Any] | tuple[Mapping[str, Any], Any, Sequence[Any]]]
    | None = None,
    cycle_repetitions: Mapping[str, Sequence[int]] | None = None,
    none_repetitions: Sequence[Sequence[int] | None] | None = None,
    workers: int | None = None,
) -> MotionClassifier:
    """Train the motion classifier from the designer's takes.

    Args:
        cycle_takes: class name -> the designer's mimic of that cycle, (T, 15, 3) positions (or
            a :class:`~puppetry.performance.Performance`); class i is the i-th key.
        rest_take: the designer standing at rest (T, 15, 3): None data and the reference body
            scale and rest pose.
        fps: frame rate of the takes.
        config: the recipe (default: robust).
        rng: randomness for background points and augmentation (default: seed 0).
        none_takes: optional extra takes of the designer doing anything but the cycles
            (labelled None).
        performer_takes: optional enrolment (:mod:`puppetry.design.enrol`): per performer,
            ``(cycles, rest)`` or ``(cycles, rest, none_takes)``: their own short take of some
            cycles (class name -> (T, 15, 3)), their rest take, and optionally takes of them
            doing anything but the cycles (None data, as ``none_takes`` are the designer's).
            Each is seen through the performer's own calibration, as the live classifier sees
            them once calibrated on that rest take. The fitted classifier
            then sits at ``config.enrolled_none_bias`` instead of ``config.none_bias`` (when
            a performer gave a cycle take).
        cycle_repetitions: optional, per class name, the frame counts of the repetitions the
            cycle take joins, in order (they must add up to the take's frames): the template
            gate's references and leave-one-out (:func:`gate_repetitions`). A class without
            them is cut into equal chunks.
        none_repetitions: optional, per none take (in order), the frame counts of the separate
            recordings it joins: the template gate's none windows stay inside each.
        workers: threads for the grid search's SVM fits (default: the CPUs this process may
            use); the fitted classifier is the same for any value.

    Returns:
        the classifier; ``info`` holds the chosen C and gamma, the CV scores, sample counts and
        the training time.
    """
    from sklearn.preprocessing import StandardScaler
    from sklearn.svm import SVC

    t_start = time.perf_counter()
    if workers is not None and workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    cfg = config if config is not None else ClassifierConfig()
    gen = rng if rng is not None else np.random.default_rng(0)
    if not cycle_takes:
        raise ValueError("need at least one cycle take")
    names = [str(k) for k in cycle_takes]
    settings = FeatureSettings.from_config(cfg, fps)
    rest_pos = _positions(rest_take)
    ref_scale = body_scale(rest_pos)
    probe = FeatureExtractor(settings, ref_scale)
    ref_rest = probe.rest_pose(rest_pos, ref_scale)
    ext = FeatureExtractor(settings, ref_scale, ref_rest)
    folds = max(1, cfg.cv_folds)
    warm = ext.warmup
    # Rest-relative body coordinates put the rest pose at 0; otherwise it is ref_rest.
    rest_body = np.zeros((NUM_JOINTS, 3)) if settings.subtract_rest else ref_rest

    samples = _Samples()
    generated = _Samples()  # robust None motions, filtered against the classes below

    def add(dst: _Samples, body: FloatArray, src: FloatArray, n_src: int, label: int) -> None:
        feats = ext.features_of_body(body)
        keep = _keep(body.shape[0], warm, int(cfg.max_frames_per_take))  # type: ignore[arg-type]
        dst.add(feats[keep], label, _blocks(src[keep], n_src, folds))

    bodies: dict[int, FloatArray] = {}
    for c, name in enumerate(names):
        body = ext.body_coordinates(_positions(cycle_takes[name]))
        bodies[c] = body
        n = body.shape[0]
        add(samples, body, np.arange(n, dtype=np.float64), n, c)
        for _ in range(int(cfg.augment_copies or 0)):
            x, src = _augment(body, rest_body, cfg, fps, gen)
            add(samples, x, src, n, c)
        if cfg.perturbed_none:
            hold = max(settings.summary_frames, settings.derivative_window)
            for x, src in _perturbed(body, rest_body, fps, hold, gen, cfg.scrambled_none):
                add(generated, x, src, n, NONE)
    performer_bodies: list[list[FloatArray]] = [[] for _ in names]  # the template gate's extra windows
    performer_none: list[FloatArray] = []  # their free motion, in the designer's body coordinates
    for entry in performer_takes or []:
        p_cycles, p_rest = entry[0], entry[1]
        # The performer calibrated on their own rest take: their cycles in the designer's body
        # coordinates, exactly what the live extractor computes for them after calibration.
        other = ext.clone()
        other.calibrate(_positions(p_rest))
        for extra in (entry[2] if len(entry) > 2 else None) or []:
            performer_none.append(other.body_coordinates(_positions(extra)))
        for name, take in p_cycles.items():
            if name not in names:
                raise ValueError(f"enrolment take {name!r} is not a cycle ({', '.join(names)})")
            c = names.index(name)
            body = other.body_coordinates(_positions(take))
            performer_bodies[c].append(body)
            n = body.shape[0]
            add(samples, body, np.arange(n, dtype=np.float64), n, c)
            for _ in range(int(cfg.augment_copies or 0)):
                x, src = _augment(body, rest_body, cfg, fps, gen)
                add(samples, x, src, n, c)
        p_body = other.body_coordinates(_positions(p_rest))
        n = p_body.shape[0]
        add(samples, p_body, np.arange(n, dtype=np.float64), n, NONE)
    rest_body_take = ext.body_coordinates(rest_pos)
    n = rest_body_take.shape[0]
    add(samples, rest_body_take, np.arange(n, dtype=np.float64), n, NONE)
    for _ in range(int(cfg.augment_copies or 0)):
        x, src = _augment(rest_body_take, rest_body, cfg, fps, gen, tempo=False)
        add(samples, x, src, n, NONE)
    gesture_bodies: list[FloatArray] = []
    for _ in range(int(cfg.gesture_takes or 0)):
        n = round(8.0 * fps)
        x = _gestures(ref_rest, n, fps, gen)
        x = x - ref_rest if settings.subtract_rest else x
        x, src = _augment(x, rest_body, cfg, fps, gen, tempo=False)
        add(generated if cfg.gesture_filter else samples, x, src, n, NONE)
        gesture_bodies.append(x)
    def add_chunks(body: FloatArray, src: FloatArray, n_src: int, cap: int) -> None:
        # Features over the whole take (no warm-up per chunk), kept per 3 s chunk: the frame
        # cap is per source take, and a long free-motion take is worth more than 90 frames.
        # Filtered like the generated motions: a stretch of it may well look like a cycle.
        feats = ext.features_of_body(body)
        chunk = max(1, round(3.0 * fps))
        m = body.shape[0]
        dst = generated if cfg.none_filter else samples
        for a in range(0, m, chunk):
            idx = a + _keep(min(chunk, m - a), warm if a == 0 else 0, cap)
            dst.add(feats[idx], NONE, _blocks(src[idx], n_src, folds))

    none_bodies = [ext.body_coordinates(_positions(extra)) for extra in none_takes or []]
    # The template gate's none windows (not the near misses), inside each recording; without
    # any none take of the designer, the generated gesture takes stand in for them.
    designer_none = [piece for k, b in enumerate(none_bodies)
                     for piece in gate_repetitions(b, (none_repetitions or [None] * len(none_bodies))[k]
                                                   or [b.shape[0]], 1, f"none take {k}")] or gesture_bodies
    # Other people's free motion (performer none takes) is None data as the designer's is; the
    # gate's none windows above stay the designer's own.
    none_bodies += performer_none
    # Near misses: the same limbs at the same place, moving another way (a knock for a wave).
    none_bodies += [near_miss(b, plane) for plane in cfg.near_miss_none or () for b in bodies.values()]
    for body in none_bodies:
        n = body.shape[0]
        cap = int(cfg.max_frames_per_take)  # type: ignore[arg-type]
        add_chunks(body, np.arange(n, dtype=np.float64), n, cap)
        # A naive user's other motions vary in tempo and size as their cycles do: the none
        # takes' variants, together as many frames as the take itself.
        copies = int(cfg.augment_copies or 0) if cfg.none_augment else 0
        for _ in range(copies):
            x, src = _augment(body, rest_body, cfg, fps, gen)
            add_chunks(x, src, n, max(1, cap // copies))
    if cfg.none_prior:
        from puppetry.design.priors import none_prior

        takes = none_prior(fps)
        total = sum(t.shape[0] for t in takes)
        stride = max(1, total // max(1, cfg.prior_frames))
        for take in takes:
            # Each person calibrated on their own first second (as a naive user is), then in
            # the designer's body coordinates: how a real other body stands and fidgets.
            other = ext.clone()
            other.calibrate(take[: max(2, round(fps))])
            feats = other.transform(take)
            idx = np.arange(warm, take.shape[0], stride)
            generated.add(feats[idx], NONE, _blocks(idx.astype(np.float64), take.shape[0], folds))

    x_all, y_all, b_all = samples.arrays()
    scaler = StandardScaler().fit(x_all)
    mean = np.asarray(scaler.mean_, dtype=np.float64)
    scale = np.asarray(scaler.scale_, dtype=np.float64)
    if cfg.noise_floor_m:
        # Noise-floored standardization: a dimension nearly constant in the designer's data
        # (a still joint's window std, say) must not become a hair trigger for sensor jitter.
        floor = _noise_feature_std(ext, rest_body, float(cfg.noise_floor_m), gen)
        scale = np.sqrt(scale * scale + floor * floor)
    # Least spreads by feature block: performers differ from the designer by centimetres in
    # where their joints sit and how far they move (position-like blocks; log-std blocks are
    # unitless), and move a joint in roughly the designer's direction, not exactly (shares).
    kinds = np.array([n.split(":")[0] for n in settings.names()])
    joint_of = np.array([INDEX[n.split(":")[1]] for n in settings.names()])  # each feature's joint
    for blocks, least in ((("pos", "mean", "std"), cfg.pose_floor_m), (("share",), cfg.share_floor)):
        if least:
            sel = np.isin(kinds, blocks)
            scale[sel] = np.sqrt(scale[sel] ** 2 + float(least) ** 2)
    still = _still_joints(bodies.values())
    if cfg.still_pose_scale != 1.0:
        # Another performer stands and holds their still limbs elsewhere than the designer
        # (measured on UTD-MHAD: posture offsets of the feet in the augmentation kept other
        # people's arm cycles out of None); motion features (std, velocity, ...) keep full weight.
        sel = np.isin(kinds, ("pos", "mean")) & still[joint_of]
        scale[sel] *= float(cfg.still_pose_scale or 1.0)
    ignored = ignored_joint_mask(cfg.ignore_joints or ())
    if ignored.any():
        scale[ignored[joint_of]] *= IGNORE_SCALE

    z = (x_all - mean) / scale

    n_dropped = n_generated = 0
    if generated.x:
        gx, gy, gb = generated.arrays()
        gz = (gx - mean) / scale
        keep = np.ones(gz.shape[0], dtype=bool)
        for c in range(len(names)):
            zc = z[y_all == c]
            # A class's typical spacing: median distance of its samples to their nearest other.
            d2 = np.einsum("id,id->i", zc, zc)[:, None] + np.einsum("jd,jd->j", zc, zc)[None, :]
            d2 -= 2 * zc @ zc.T
            np.fill_diagonal(d2, np.inf)
            d_self = np.sqrt(np.maximum(d2.min(axis=1), 0.0))
            keep &= _nn_distance(gz, zc) > cfg.conflict_factor * float(np.median(d_self))
        n_dropped = int((~keep).sum())
        n_generated = int(keep.size)
        idx = np.flatnonzero(keep)
        budget = round(cfg.generated_ratio * int(np.sum(y_all >= 0)))
        if idx.size > budget:
            idx = np.sort(gen.choice(idx, size=budget, replace=False))
        z = np.concatenate([z, gz[idx]])
        y_all = np.concatenate([y_all, gy[idx]])
        b_all = np.concatenate([b_all, gb[idx]])

    # Background points (paper Fig. 4): cycle samples plus noise on every standardized dim.
    cyc = np.flatnonzero(y_all >= 0)
    n_bg = round(float(cfg.background_ratio or 0.0) * cyc.size)
    if n_bg > 0:
        pick = gen.choice(cyc, size=n_bg, replace=n_bg > cyc.size)
        bg = z[pick] + float(cfg.background_sigma or 0.0) * gen.standard_normal((n_bg, z.shape[1]))
        z = np.concatenate([z, bg])
        y_all = np.concatenate([y_all, np.full(n_bg, NONE, dtype=np.int64)])
        b_all = np.concatenate([b_all, b_all[pick]])

    dim = z.shape[1]
    # Balanced class weights: the None class has several times the frames of a cycle class
    # and would otherwise win every doubtful frame.
    cw = "balanced" if cfg.balanced else None
    grid = [(c, g) for c in cfg.c_grid for g in cfg.gamma_grid]
    scores: dict[str, float] = {}
    best = grid[0]
    if len(grid) > 1:
        best_score = -1.0
        fold_scores = _grid_fold_scores(grid, z, y_all, b_all, folds, cw, workers)
        for (c_val, g_val), accs in zip(grid, fold_scores, strict=True):
            score = float(np.mean(accs)) if accs else 0.0
            scores[f"C={c_val:g},gamma={g_val:g}/D"] = round(score, 4)
            if score > best_score + 1e-9:
                best, best_score = (c_val, g_val), score
    svc = SVC(C=best[0], gamma=best[1] / dim, kernel="rbf", class_weight=cw).fit(z, y_all)
    # An enrolled performer's classifier sits at its own operating point (ClassifierConfig):
    # their cycle takes lift the recall; free motion alone (a crew's none takes) does not.
    enrolled = any(entry[0] for entry in performer_takes or [])
    bias = float((cfg.enrolled_none_bias if enrolled else cfg.none_bias) or 0.0)
    arrays = arrays_from_sklearn(svc)
    svm = SvmDecision(
        support_vectors=arrays["support_vectors"],
        dual_coef=arrays["dual_coef"],
        intercept=biased_intercepts(arrays["intercept"], arrays["classes"], bias),
        n_support=arrays["n_support"],
        gamma=float(arrays["gamma"]),
        classes=arrays["classes"],
        mean=mean,
        scale=scale,
    )
    gate_joints, gate_min = _motion_gate(ext, bodies, names, float(cfg.motion_gate or 0.0))
    template = None
    template_info: dict[str, Any] | None = None
    if cfg.template_gate:
        if cfg.template_window > ext.history_frames:
            raise ValueError(f"template_window {cfg.template_window} exceeds the feature history of "
                             f"this recipe ({ext.history_frames} frames)")
        reps = [gate_repetitions(bodies[c], (cycle_repetitions or {}).get(name), cfg.template_window, name)
                for c, name in enumerate(names)]
        template, template_info = build_gate(
            reps, designer_none, cfg.template_window, float(cfg.template_joint_fraction),
            float(cfg.template_quantile), float(cfg.template_factor), float(cfg.template_none_quantile),
            ignored=ignored, extra=performer_bodies,
            rescue_quantile=float(cfg.template_rescue_quantile) if cfg.template_rescue else None,
            rescue_motion=float(cfg.template_rescue_motion), rescue_noise=float(cfg.template_rescue_noise),
            rest=rest_body_take)
        template_info["repetitions"] = [[int(r.shape[0]) for r in rs] for rs in reps]
    info = {
        "C": best[0],
        "gamma_per_dim": best[1],
        "cv_scores": scores,
        "n_samples": int(z.shape[0]),
        "n_none": int(np.sum(y_all == NONE)),
        "n_generated_dropped": n_dropped,
        "n_generated": n_generated,
        "n_support": int(svm.support_vectors.shape[0]),
        "still_joints": [JOINTS[j] for j in np.flatnonzero(still)],
        "ignored_joints": [JOINTS[j] for j in np.flatnonzero(ignored)],
        **({} if template_info is None else {"template_gate": template_info}),
        "train_s": round(time.perf_counter() - t_start, 3),
        "none_bias": bias,
        "config": {k: (list(v) if isinstance(v, tuple) else v)
                   for k, v in dataclasses.asdict(cfg).items()},
    }
    return MotionClassifier(
        classes=names,
        settings=settings,
        recipe=cfg.recipe,
        reference_scale=ref_scale,
        reference_rest=ref_rest,
        svm=svm,
        info=info,
        sklearn_model=svc,
        gate_joints=gate_joints,
        gate_min=gate_min,
        template_gate=template,
    )


def gate_repetitions(body: FloatArray, lengths: Sequence[int] | None, window: int,
                     name: str = "") -> list[FloatArray]:
    """The repetitions (body coordinates) of one cycle take for the template gate.

    ``lengths``: the frame counts of the repetitions the take joins (the real-people designer
    takes know them: one clip's core each; ``puppet design fit`` knows them for a take aligned
    to whole clip cycles). Without them the take is cut into equal chunks, as many as fit two
    windows each, between 2 and 4: a take holds a few repetitions of the cycle, so a chunk
    holds about one, and leaving one out measures how the designer's motion varies over the
    take. Windows never straddle a boundary (joined repetitions are separate recordings).
    """
    n = body.shape[0]
    if lengths is None:
        k = max(2, min(4, n // (2 * window)))
        edges = np.linspace(0, n, k + 1).round().astype(np.int64)
    else:
        lens = [int(v) for v in lengths]
        if any(v < 0 for v in lens) or sum(lens) != n:
            raise ValueError(f"cycle_repetitions of {name!r}: {lens} do not add up to the take's {n} frames")
        edges = np.concatenate([[0], np.cumsum(lens)]).astype(np.int64)
    return [body[a:b] for a, b in itertools.pairwise(edges.tolist()) if b > a]


def _motion_gate(ext: FeatureExtractor, bodies: Mapping[int, FloatArray], names: Sequence[str],
                 ratio: float) -> tuple[NDArray[np.bool_] | None, FloatArray | None]:
    """The motion gate's arrays from the designer's cycle takes (body coordinates), or None."""
    idx = std_block_index(ext.settings)
    if ratio <= 0.0 or idx is None:
        return None, None
    joints = np.zeros((len(names), NUM_JOINTS), dtype=bool)
    least = np.zeros(len(names))
    for c in range(len(names)):
        feats = ext.features_of_body(bodies[c])
        # After the warm-up where the take is long enough (an HDM05 repetition left alone by a
        # held-out fold can be shorter); a class without frames gets no gate (least 0).
        rows = feats[ext.warmup:] if feats.shape[0] > ext.warmup else feats
        if rows.shape[0] == 0:
            continue
        amp = window_amplitude(rows, idx)
        med = np.median(amp, axis=0)
        joints[c] = med >= 0.5 * float(med.max())
        least[c] = ratio * float(np.median(amp[:, joints[c]].sum(axis=1)))
    return joints, least
