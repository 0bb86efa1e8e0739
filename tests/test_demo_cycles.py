"""The demo shows every cycle of its take (issue 16 item 2), and live and evaluate calibrate alike.

The demo's profile and take are built into a temporary folder exactly as ``make demo`` builds
``build/demo/mammoth/`` (``puppet design example mammoth --seed 0``, ``puppet design fit
--no-cv``); ``launch/demo.toml``'s mapping and classify configs are taken as ``make demo CREATURE=...`` runs
them (the profile set), and its take is driven through the mapping and classify cores with the
file's own configs, frame by frame (process replay, tests/process_replay.py).
"""

from __future__ import annotations

import csv
import json
import tomllib
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pytest

from protocol import frames as f
from puppetry.classify.calibration import (
    AutoCalibration,
    StillnessSettings,
    auto_calibrated_decisions,
    window_motion,
)
from puppetry.human import INDEX, NUM_JOINTS
from puppetry.performer import save_performer
from puppetry.profile import load_profile
from services.classify.node import ClassifyConfig, ClassifyCore
from services.cli.main import main as puppet
from services.mapping.node import MappingConfig, MappingCore
from tests import process_replay as pr

REPO = Path(__file__).resolve().parent.parent
DEMO = REPO / "launch" / "demo.toml"
FPS = 30.0


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """build/demo/mammoth/ as the Makefile makes it, in a temporary folder."""
    d = tmp_path_factory.mktemp("demo") / "mammoth"
    assert puppet(["design", "example", "mammoth", "-o", str(d), "--seed", "0"]) == 0
    assert puppet(["design", "fit", str(d / "DESIGN.toml"), "-o", str(d / "profile.puppet"), "--no-cv", "-q"]) == 0
    return d


def _launch_configs(demo: Path) -> dict[str, dict[str, Any]]:
    """The demo file's service configs with the profile set as ``--set
    'services.*.config.profile=...'`` sets it (the take is read from ``demo`` directly)."""
    raw = tomllib.loads(DEMO.read_text())["services"]
    out = {}
    for name, svc in raw.items():
        cfg = dict(svc.get("config", {}))
        if "profile" in cfg:
            cfg["profile"] = str(demo / "profile.puppet")
        out[name] = cfg
    return out


def _labels(path: Path) -> list[tuple[float, float, str]]:
    rows = [r for r in csv.reader(line for line in path.open() if not line.startswith("#"))][1:]
    return [(float(a), float(b), lab) for a, b, lab in rows]


# -- the detector -----------------------------------------------------------------------------


def _standing(n: int, rng: np.random.Generator, jitter: float = 0.01) -> np.ndarray:
    rest = np.asarray(load_profile(pr.PROFILE).rest_pose, dtype=np.float64)
    return rest[None] + rng.normal(0.0, jitter, (n, NUM_JOINTS, 3))


def test_still_second_is_found_once_and_moving_frames_never_count() -> None:
    rng = np.random.default_rng(0)
    auto = AutoCalibration(FPS)
    assert auto.frames == 30 and auto.calibrating
    moving = _standing(60, rng)
    moving[:, INDEX["right_hand"], 1] += 0.3 * np.sin(np.arange(60) / 3.0)  # an arm swinging
    assert all(auto.step(p) is None for p in moving)
    still = _standing(40, rng)
    got = [auto.step(p) for p in still]
    hits = [i for i, w in enumerate(got) if w is not None]
    # Once, within a second of the motion stopping (a few frames of it may end the window).
    assert len(hits) == 1 and hits[0] <= 29 and not auto.calibrating and auto.count == 1
    window = got[hits[0]]
    assert window is not None and window.shape == (30, NUM_JOINTS, 3)
    np.testing.assert_array_equal(window[-1 - hits[0]:], still[: hits[0] + 1])  # oldest first
    torso, limb, _ = window_motion(window)
    assert torso < 0.05 and limb < 0.10


def test_a_lost_or_new_performer_starts_over_and_missing_joints_are_tolerated() -> None:
    rng = np.random.default_rng(1)
    auto = AutoCalibration(FPS, StillnessSettings(window_s=0.5))
    frames = _standing(15, rng)
    frames[3:6, INDEX["left_foot"]] = np.nan  # dropped for 3 of 15 frames: still enough
    assert [auto.step(p) is not None for p in frames].count(True) == 1
    assert all(auto.step(p) is None for p in _standing(20, rng))  # calibrated: no more
    assert auto.step(frames[0], lost=True) is None and auto.calibrating
    assert [auto.step(p) is not None for p in _standing(15, rng)].count(True) == 1
    assert auto.step(frames[0], performer=2) is None and auto.calibrating  # another performer
    # A joint observed in fewer than half the window's frames: not a rest pose to trust.
    low = _standing(30, rng)
    conf = np.ones((30, NUM_JOINTS))
    conf[:25, INDEX["head"]] = 0.0  # the last window (15-29) sees it in 5 of 15 frames
    assert all(auto.step(p, c, performer=2) is None for p, c in zip(low, conf))


def test_a_stored_performer_wins_over_auto_calibration(tmp_path: Path) -> None:
    rest = np.asarray(load_profile(pr.PROFILE).rest_pose) * 0.9
    path = save_performer(tmp_path / "kid.json", "kid", rest)
    core = ClassifyCore(ClassifyConfig(profile=str(pr.PROFILE), performer=str(path)))  # crashed before
    assert core.auto is None and core.calibrated_as == "kid"
    _, state = core.step(pr.load_input()[0])  # type: ignore[misc]
    assert state.calibrated_as == "kid" and not state.calibrating
    mapping = MappingCore(MappingConfig(profile=str(pr.PROFILE), performer=str(path)))
    assert mapping.auto is None


def test_state_frame_fields_are_appended_with_defaults() -> None:
    old = msgspec.msgpack.encode({"kind": "classifier_state", "seq": 1, "classes": ["walk"], "fill": [0.5]})
    st = msgspec.msgpack.decode(old, type=f.ClassifierState)
    assert isinstance(st, f.ClassifierState) and st.calibrating is False and st.calibrated_as == ""


# -- the demo ----------------------------------------------------------------------------------


def test_the_demo_shows_every_cycle_of_its_take(demo: Path) -> None:
    """Every cycle of the take is active for at least half of its labelled segment (plus the
    queue's 1 s onset), classify and mapping calibrate on the same second, and the state says so.

    Uncalibrated (before issue 16) the ear flap was active 0.2-0.4 s of its 5 s here and never
    in the recorded live demo."""
    cfg = _launch_configs(demo)
    classify = ClassifyCore(msgspec.convert(cfg["classify"], ClassifyConfig))
    mapping = MappingCore(msgspec.convert(cfg["mapping"], MappingConfig))
    assert classify.auto is not None and mapping.auto is not None  # the demo sets no performer
    frames = pr.load_input(demo / "test-user.mcap")
    states = []
    for sk in frames:
        out = classify.step(sk)
        assert out is not None
        states.append(out[1])
        mapping.step(sk)
    # Calibrated once, on the take's opening rest (labelled none, 0-3 s), both services alike.
    cal = [i for i, s in enumerate(states) if not s.calibrating]
    assert cal and cal[0] < 3 * FPS and states[cal[0]].calibrated_as == "auto"
    assert all(s.calibrating for s in states[: cal[0]]) and all(s.calibrated_as == "" for s in states[: cal[0]])
    assert classify.auto.found_after_s == mapping.auto.found_after_s == (cal[0] + 1) / FPS
    classes = classify.classes
    active = np.array([s.active for s in states])
    t = np.arange(len(frames)) / FPS
    shown = {}
    for t0, t1, label in _labels(demo / "test-user.labels.csv"):
        if label not in classes:
            continue
        seg = (t >= t0) & (t < t1 + 1.0)
        shown[label] = float((active[seg] == classes.index(label)).sum() / FPS)
    assert set(shown) == set(classes), (shown, classes)  # the take has every cycle
    assert all(s >= 0.5 * 5.0 for s in shown.values()), shown


def test_evaluate_without_rest_calibrates_as_the_live_stack(demo: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = ["design", "evaluate", str(demo / "profile.puppet"), "--performance", str(demo / "test-user.mcap"),
            "--labels", str(demo / "test-user.labels.csv"), "--json"]
    assert puppet(args) == 0
    meta = json.loads(capsys.readouterr().out)["meta"]
    assert meta["rest"] == "auto: still from 0.00 to 1.00 s", meta
    # The same second as the live cores above, and the same decisions as calibrating on it.
    from puppetry.classify.model import MotionClassifier

    prof = load_profile(demo / "profile.puppet")
    frames = pr.load_input(demo / "test-user.mcap")
    pos = np.array([fr.pos for fr in frames]).reshape(-1, NUM_JOINTS, 3)
    dec, auto = auto_calibrated_decisions(MotionClassifier.from_arrays(prof.classifier), pos)
    assert auto.found_after_s == 1.0
    clf = MotionClassifier.from_arrays(prof.classifier)
    clf.calibrate(pos[:30])
    np.testing.assert_array_equal(dec[29:], clf.predict(pos[29:]))  # history restarts at 29
    with pytest.raises(SystemExit):
        puppet(["design", "evaluate", "--help"])
    assert "as the live classify service calibrates" in " ".join(capsys.readouterr().out.split())
