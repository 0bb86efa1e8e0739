"""Performer enrolment (issue 13, item 7): a new performer's own takes refit the classifier.

``puppet design enrol`` and ``[[take]] performer = NAME`` in DESIGN.toml, on the synthetic
design example; the gain on real people (UTD-MHAD) is in ``tests/test_real_people.py`` and
``bench/bench_real_people.py``.
"""

from __future__ import annotations

import tomllib
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from puppetry.classify.model import MotionClassifier
from puppetry.design.classifier import NONE, ClassifierConfig, train_classifier
from puppetry.design.example import write_example
from puppetry.design.fit import load_take
from puppetry.design.session import DesignFileError, enrol_design
from puppetry.design.spec import DesignSpecError, load_design
from puppetry.profile import load_profile
from services.cli.design_cmd import main as design_main

#: The example's naive user: its labels put walk at 3-8 s and ear_flap at 21-26 s.
WALK = "test-user.mcap@3:8"
EAR_FLAP = "test-user.mcap@21:26"


@pytest.fixture(scope="module")
def example(tmp_path_factory: pytest.TempPathFactory) -> Path:
    paths = write_example("mammoth", tmp_path_factory.mktemp("enrol"), seed=0)
    return paths["design"]


def _copy(example: Path, tmp: Path) -> Path:
    """The example's DESIGN.toml in ``tmp``, its takes by absolute path."""
    text = example.read_text()
    for name in ("rom", "cycle-walk", "cycle-trunk_swing", "cycle-ear_flap", "rest"):
        text = text.replace(f'"{name}.mcap"', f'"{example.parent / name}.mcap"')
    for name in ("test-user.mcap", "test-user-rest.mcap"):
        (tmp / name).write_bytes((example.parent / name).read_bytes())
    d = tmp / "DESIGN.toml"
    d.write_text(text)
    return d


def test_cli_enrol_fits_saves_and_replaces(example: Path, tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    design = _copy(example, tmp_path)
    before = design.read_text()
    out = tmp_path / "bob.puppet"
    args = ["enrol", str(design), "--performer", "bob", "--rest", str(tmp_path / "test-user-rest.mcap"),
            "--take", f"walk={tmp_path / WALK}", "--take", f"ear_flap={tmp_path / EAR_FLAP}",
            "-o", str(out), "-q"]
    assert design_main(args) == 0
    assert design.read_text() == before  # without --save the design file is untouched
    profile = load_profile(out)
    assert profile.info["performers"] == ["bob"]
    clf = MotionClassifier.from_arrays(profile.classifier)
    assert clf.classes == ["walk", "trunk_swing", "ear_flap"]
    assert clf.none_bias == ClassifierConfig().enrolled_none_bias  # the profile keeps its operating point
    printed = capsys.readouterr().out
    assert "enrolled 'bob': 2 cycle take(s)" in printed
    assert f"operating point none_bias {ClassifierConfig().enrolled_none_bias:g}" in printed

    assert design_main([*args, "--save"]) == 0
    doc = tomllib.loads(design.read_text())
    bob = [t for t in doc["take"] if t.get("performer") == "bob"]
    # Paths inside the design folder are stored relative to it; crops become start_s/end_s.
    assert bob == [
        {"file": "test-user-rest.mcap", "mimics": "rest", "performer": "bob"},
        {"file": "test-user.mcap", "mimics": "cycle:walk", "start_s": 3.0, "end_s": 8.0, "performer": "bob"},
        {"file": "test-user.mcap", "mimics": "cycle:ear_flap", "start_s": 21.0, "end_s": 26.0, "performer": "bob"},
    ]
    assert design.read_text().startswith(before.rstrip())  # the designer's part is kept as written
    spec = load_design(design)
    assert list(spec.performers) == ["bob"] and [t.cycle for t in spec.cycle_takes] == [
        "walk", "trunk_swing", "ear_flap"]
    # Enrolling again replaces bob's takes, it does not add to them.
    assert design_main([*args[:6], "--take", f"walk={tmp_path / WALK}", "-o", str(out), "-q", "--save"]) == 0
    assert "replacing 3 earlier take(s) of 'bob'" in capsys.readouterr().out
    bob = [t for t in tomllib.loads(design.read_text())["take"] if t.get("performer") == "bob"]
    assert [t["mimics"] for t in bob] == ["rest", "cycle:walk"]
    # A plain fit of the saved design includes the enrolment.
    assert design_main(["fit", str(design), "-o", str(tmp_path / "all.puppet"), "-q", "--no-cv"]) == 0
    assert load_profile(tmp_path / "all.puppet").info["performers"] == ["bob"]


@pytest.mark.parametrize(
    ("take", "message"),
    [
        ("fly=test-user.mcap", "no cycle 'fly'"),
        ("walk=nope.mcap", "does not exist"),
        ("walk=test-user.mcap@8:3", "must come after its start"),
        ("walk", "expected CYCLE=FILE"),
    ],
)
def test_cli_enrol_errors_exit_2(example: Path, tmp_path: Path, take: str, message: str,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    design = _copy(example, tmp_path)
    file, sep, crop = take.partition("=")
    arg = f"{file}={tmp_path / crop}" if sep else take
    code = design_main(["enrol", str(design), "--performer", "bob", "--rest",
                        str(tmp_path / "test-user-rest.mcap"), "--take", arg, "-o", str(tmp_path / "x.puppet")])
    assert code == 2
    err = capsys.readouterr().err
    assert err.startswith("puppet design: error:") and message in err
    assert not (tmp_path / "x.puppet").exists()


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ('[[take]]\nfile = "test-user.mcap"\nmimics = "cycle:walk"\nperformer = "bob"\n', "'bob' has no rest take"),
        ('[[take]]\nfile = "test-user-rest.mcap"\nmimics = "rest"\nperformer = "bob"\n', "'bob' has no cycle or none take"),
        ('[[take]]\nfile = "test-user.mcap"\nmimics = "rom"\nperformer = "bob"\n', "mimics a cycle, "),
        ('[[take]]\nfile = "test-user.mcap"\nmimics = "cycle:walk"\nperformer = ""\n', "performer must be a non-empty"),
        ('[[take]]\nfile = "test-user.mcap"\nmimics = "cycle:walk"\nperformer = "bob"\npeaks = [[0, 0]]\n',
         "not warped"),
        (('[[take]]\nfile = "test-user-rest.mcap"\nmimics = "rest"\nperformer = "bob"\n'
          '[[take]]\nfile = "test-user.mcap"\nmimics = "cycle:walk"\nperformer = "bob"\n'
          '[[take]]\nfile = "test-user.mcap"\nmimics = "cycle:walk"\nperformer = "bob"\n'),
         "already has a 'cycle:walk'"),
    ],
)
def test_performer_takes_in_design_toml_are_checked(example: Path, tmp_path: Path, extra: str, message: str) -> None:
    design = _copy(example, tmp_path)
    design.write_text(design.read_text() + "\n" + extra)
    with pytest.raises(DesignSpecError, match=message):
        load_design(design)


def test_a_performer_cycle_needs_a_designer_take(example: Path, tmp_path: Path) -> None:
    design = _copy(example, tmp_path)
    text = design.read_text().replace('mimics = "cycle:ear_flap"', 'mimics = "none"')
    design.write_text(text + '\n[[take]]\nfile = "test-user-rest.mcap"\nmimics = "rest"\nperformer = "bob"\n'
                      '[[take]]\nfile = "test-user.mcap"\nmimics = "cycle:ear_flap"\nperformer = "bob"\n')
    with pytest.raises(DesignSpecError, match="designer has no 'cycle:ear_flap' take"):
        load_design(design)


def test_enrol_design_keeps_other_content_and_other_performers() -> None:
    text = ('creature = "mammoth"  # comment kept\n\n[[take]]\nfile = "rom.mcap"\nmimics = "rom"\n\n'
            '[[take]]\nfile = "a.mcap"\nmimics = "rest"\nperformer = "ann"\n\n'
            '[[take]]\nfile = "b.mcap"\nmimics = "rest"\nperformer = "bob"\n\n[classifier]\nrecipe = "robust"\n')
    new, replaced = enrol_design(text, "bob", [{"file": "b2.mcap", "mimics": "rest"}])
    assert replaced == 1
    doc = tomllib.loads(new)
    assert [(t["file"], t.get("performer")) for t in doc["take"]] == [
        ("rom.mcap", None), ("a.mcap", "ann"), ("b2.mcap", "bob")]
    assert doc["classifier"] == {"recipe": "robust"} and "# comment kept" in new
    with pytest.raises(DesignFileError, match="not valid TOML"):
        enrol_design("creature = ", "bob", [])
    with pytest.raises(DesignFileError, match="own \\[\\[take\\]\\] table"):
        enrol_design('take = [{file = "a.mcap", mimics = "rom"}]\n', "bob", [])


def _example_positions(
    example: Path,
) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, Callable[..., np.ndarray], float]:
    d = example.parent
    spec = load_design(example)
    fps = spec.creature.rom.fps  # type: ignore[union-attr]

    def pos(name: str, start: float = 0.0, end: float | None = None) -> np.ndarray:
        perf = load_take(d / name, "capture.skeleton")
        if abs(perf.fps - fps) > 1e-6:
            perf = perf.resample(fps)
        a, b = round(start * fps), None if end is None else round(end * fps)
        return np.where(perf.valid[..., None], perf.positions, np.nan)[a:b]

    cycles = {c: pos(f"cycle-{c}.mcap") for c in ("walk", "trunk_swing", "ear_flap")}
    return cycles, pos("rest.mcap"), pos("test-user-rest.mcap"), pos, fps


def test_enrolment_moves_the_performers_own_motion_into_its_class(example: Path) -> None:
    """The performer's take, decided by the classifier before and after enrolling them."""
    cycles, rest, user_rest, pos, fps = _example_positions(example)
    own = pos("test-user.mcap", 21.0, 26.0)  # the user's ear flap
    base = train_classifier(cycles, rest, fps)
    enrolled = train_classifier(cycles, rest, fps, performer_takes=[({"ear_flap": own}, user_rest)])
    with pytest.raises(ValueError, match="not a cycle"):
        train_classifier(cycles, rest, fps, performer_takes=[({"fly": own}, user_rest)])
    hits = []
    for clf in (base, enrolled):
        clf.calibrate(user_rest)
        dec = clf.predict(own)[round(0.5 * fps):]
        hits.append(float(np.mean(dec == 2)))
        assert np.mean(clf.predict(user_rest) == NONE) > 0.9  # their rest stays None
    assert hits[1] >= 0.95 and hits[1] >= hits[0]
    # an enrolled classifier sits at the recipe's enrolled operating point, the designer's at its own
    cfg = ClassifierConfig()
    assert cfg.enrolled_none_bias != cfg.none_bias
    assert base.none_bias == cfg.none_bias and enrolled.none_bias == cfg.enrolled_none_bias
    moved = train_classifier(cycles, rest, fps, ClassifierConfig(enrolled_none_bias=0.45),
                             performer_takes=[({"ear_flap": own}, user_rest)])
    assert moved.none_bias == 0.45


def test_a_performers_free_motion_is_none_data(example: Path) -> None:
    """A performer's none takes (a crew's free motion) teach the classifier what to ignore."""
    cycles, rest, user_rest, pos, fps = _example_positions(example)
    own = pos("test-user.mcap", 21.0, 26.0)  # the user's ear flap
    free = pos("test-user.mcap", 26.0, 31.0)  # labelled none; partly taken for a cycle
    settled = slice(round(0.5 * fps), None)
    rates = []
    for takes in ([({"ear_flap": own}, user_rest)], [({"ear_flap": own}, user_rest, [free])]):
        clf = train_classifier(cycles, rest, fps, performer_takes=takes)
        clf.calibrate(user_rest)
        assert clf.none_bias == ClassifierConfig().enrolled_none_bias  # both enrolled a cycle
        rates.append((float(np.mean(clf.predict(free)[settled] != NONE)),
                      float(np.mean(clf.predict(own)[settled] == 2))))
    (ft_without, flap_without), (ft_with, flap_with) = rates
    # measured: 6.7 % of the free motion taken for a cycle without it, 0 % with it
    assert ft_without > 0.03 and ft_with < 0.5 * ft_without, rates
    assert flap_with >= 0.9 and flap_with >= flap_without - 0.05  # the cycle is kept
    # free motion alone enrols no cycle: the classifier keeps the zero-shot operating point
    crew = train_classifier(cycles, rest, fps, performer_takes=[({}, user_rest, [free])])
    assert crew.none_bias == ClassifierConfig().none_bias


def test_cli_enrol_a_crew_members_free_motion(example: Path, tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    design = _copy(example, tmp_path)
    out = tmp_path / "crew.puppet"
    args = ["enrol", str(design), "--performer", "cat", "--rest", str(tmp_path / "test-user-rest.mcap"),
            "--none", f"{tmp_path / 'test-user.mcap'}@26:31", "--none", f"{tmp_path / 'test-user.mcap'}@8:13",
            "-o", str(out), "-q", "--save"]
    assert design_main(args) == 0
    assert "enrolled 'cat': 0 cycle take(s), 2 none take(s) and a rest take" in capsys.readouterr().out
    profile = load_profile(out)
    assert profile.info["performers"] == ["cat"]
    assert MotionClassifier.from_arrays(profile.classifier).none_bias == ClassifierConfig().none_bias
    cat = [t for t in tomllib.loads(design.read_text())["take"] if t.get("performer") == "cat"]
    assert cat == [
        {"file": "test-user-rest.mcap", "mimics": "rest", "performer": "cat"},
        {"file": "test-user.mcap", "mimics": "none", "start_s": 26.0, "end_s": 31.0, "performer": "cat"},
        {"file": "test-user.mcap", "mimics": "none", "start_s": 8.0, "end_s": 13.0, "performer": "cat"},
    ]
    assert [t.kind for t in load_design(design).performers["cat"]] == ["rest", "none", "none"]
    # neither a cycle nor free motion: nothing to enrol
    code = design_main(["enrol", str(design), "--performer", "dan", "--rest", str(tmp_path / "test-user-rest.mcap"),
                        "-o", str(tmp_path / "x.puppet")])
    assert code == 2 and "--none FILE" in capsys.readouterr().err
    code = design_main(["enrol", str(design), "--performer", "dan", "--rest", str(tmp_path / "test-user-rest.mcap"),
                        "--none", "@1:2", "-o", str(tmp_path / "x.puppet")])
    assert code == 2 and "expected FILE[@START:END]" in capsys.readouterr().err
