"""The design phase end to end: DESIGN.toml -> fit -> profile file -> runtime services, the CLI.

Heavy pieces (the example recordings and one robust fit) are module fixtures, so the file stays
well under a minute on two cores.
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from puppetry.classify.model import MotionClassifier
from puppetry.coupling import Coupler
from puppetry.design.evaluate import evaluate, naive_session
from puppetry.design.example import write_example
from puppetry.design.fit import DesignError, FitReport, condition_positions, fit_profile
from puppetry.design.spec import DesignSpecError, load_design
from puppetry.direct_mapper import DirectMapper
from puppetry.features.pool import FeaturePool
from puppetry.performance import Performance, write_performance
from puppetry.profile import Profile, ProfileError, load_profile
from puppetry.rig.rom import dof_groups
from services.cli.design_cmd import main as design_main

CREATURE = "dinosaur"


@pytest.fixture(scope="module")
def example(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return write_example(CREATURE, tmp_path_factory.mktemp("example"), seed=0)


@pytest.fixture(scope="module")
def fitted(example: dict[str, Path]) -> tuple[Profile, FitReport, Path]:
    spec = load_design(example["design"])
    stages: list[tuple[str, float]] = []
    profile, report = fit_profile(spec, progress=lambda s, f: stages.append((s, f)))
    # Progress: every stage reported, fractions non-decreasing, ending at 1.
    fr = [f for _, f in stages]
    assert fr == sorted(fr) and fr[-1] == pytest.approx(1.0)
    assert {s for s, _ in stages} >= {"load", "warp", "features", "mapping", "classifier", "cv", "profile"}
    path = profile.save(example["design"].parent / "fixture.puppet")
    return profile, report, path


# -- the fit -------------------------------------------------------------------------------------


def test_fit_quality_and_report_data(fitted: tuple[Profile, FitReport, Path]) -> None:
    profile, report, _ = fitted
    # Direct mapping: on the designer's own ROM take, y_D follows the clip for every DOF.
    assert report.median_rom_correlation() > 0.95
    assert min(report.rom_correlation.values()) > 0.7
    assert profile.cycle_names() == report.classes == ["walk", "run", "roar"]
    # Cross-validated confusion: rows = true class, dominated by the diagonal.
    cm = report.cv_confusion
    assert cm is not None and cm.shape == (4, 4)
    assert np.all(np.diag(cm) > 0.8 * cm.sum(axis=1))
    # Paired clips: the designer's features beside the creature's clip, frame for frame.
    for c in profile.cycles:
        assert c.human_features.shape[0] == c.creature_values.shape[0]
        assert c.human_features.shape[1] == profile.classifier["scaler_mean"].shape[0]
    assert set(report.timings) >= {"classifier", "mapping", "features"}
    summary = profile.info["report"]
    json.dumps(summary)  # JSON-clean (no NaN/numpy left)
    assert summary["classes"] == report.classes


def test_runtime_services_reproduce_the_fit(fitted: tuple[Profile, FitReport, Path]) -> None:
    profile, report, path = fitted
    loaded = load_profile(path)
    # Direct mapping: the runtime mapper (compiled sparse features, per frame) on a designer
    # take gives the in-memory mapping of the batch pool features.
    rom = report.aligned_cycles["walk"]
    spec = loaded.feature_spec
    pool = FeaturePool(fps=spec["fps"], window=spec["window"], floor_y=spec["floor_y"])
    want = report.mapping.apply(pool.evaluate(rom))
    mapper = DirectMapper(loaded)
    got = np.array([mapper.step(p) for p in rom])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
    # Classifier: the runtime Coupler's per-frame decisions equal the in-memory classifier's.
    clf = MotionClassifier.from_arrays(profile.classifier)
    sess = naive_session(_creature(), "tall", np.random.default_rng(5),
                         cycle_s=3.0, rest_s=1.5, free_s=2.0)
    clf.calibrate(sess.rest)
    batch = clf.predict(sess.positions)
    coupler = Coupler(loaded, rest_pose=sess.rest)
    online = np.array([coupler.step(p).decision for p in sess.positions])
    np.testing.assert_array_equal(online, batch)
    assert np.mean(batch >= 0) > 0.2  # it does recognise cycles, not a constant None
    # The template gate (robust default) is in the file and the same after loading.
    gate = MotionClassifier.from_arrays(loaded.classifier).template_gate
    assert gate is not None and clf.template_gate is not None and gate.gated.any()
    np.testing.assert_array_equal(gate.threshold, clf.template_gate.threshold)
    for a, b in zip(gate.refs, clf.template_gate.refs):
        np.testing.assert_array_equal(a, b)
    assert coupler.classifier.template_gate is not None
    live = coupler.classifier.template_gate
    assert live.checked == int(np.sum(np.isin(batch, np.flatnonzero(live.gated)))) + live.vetoed
    # Repetitions: the aligned take's clip cycles (walk, run, roar of the example).
    info = profile.classifier["info_json"]
    reps = json.loads(info)["template_gate"]["repetitions"]
    assert len(reps) == 3 and all(len(r) >= 2 for r in reps)


def _creature():  # type: ignore[no-untyped-def]
    from puppetry.creatures import load_creature

    return load_creature(CREATURE)


def test_naive_users_are_recognised(fitted: tuple[Profile, FitReport, Path]) -> None:
    profile, _, _ = fitted
    creature = _creature()
    ev = None
    for seed, body in ((11, "child"), (12, "broad")):
        clf = MotionClassifier.from_arrays(profile.classifier)
        sess = naive_session(creature, body, np.random.default_rng(seed))
        clf.calibrate(sess.rest)
        e = evaluate(clf, sess.positions, sess.segments, fps=sess.fps, settle_s=1.0)
        ev = e if ev is None else ev.merged(e)
    assert ev is not None
    # Held-out bodies, tempos, angles and full sensor noise: far above chance (25 %).
    assert ev.class_accuracy("raw") > 60.0


# -- time warping, partial ROM takes, conditioning -----------------------------------------------


def test_partial_rom_takes_warped_cycles_and_missing_joints(tmp_path: Path) -> None:
    from puppetry.creatures import load_creature
    from puppetry.synth import designer_takes, preset

    c = load_creature("spider")
    takes = designer_takes(c, preset("designer"), np.random.default_rng(3))
    rom = takes["rom"]
    groups = dof_groups(c.dofs)
    n = c.rom.num_frames // len(groups)
    half = len(groups) // 2

    def perf(pos: np.ndarray, conf: np.ndarray, dt: float) -> Performance:
        return Performance(np.arange(len(pos)) * dt, pos, conf, "test", 1.0 / dt)

    # ROM in two takes; the second has a dropped joint for half a second.
    conf2 = rom.conf[half * n :].copy()
    conf2[30:45, 7] = 0.0
    write_performance(tmp_path / "rom1.mcap", perf(rom.positions[: half * n], rom.conf[: half * n], 1 / 30), {})
    write_performance(tmp_path / "rom2.mcap", perf(rom.positions[half * n :], conf2, 1 / 30), {})
    walk, wave, bob = (cl.name for cl in c.cycles)
    # walk: a 0.4 s lead-in and recorded at 25 fps -> automatic DTW
    w = takes[walk]
    pos = np.concatenate([np.repeat(w.positions[:1], 12, axis=0), w.positions])
    conf = np.concatenate([np.repeat(w.conf[:1], 12, axis=0), w.conf])
    write_performance(tmp_path / "walk.mcap", perf(pos, conf, 1 / 30).resample(25.0), {})
    # wave: 1.25x slower, with marked peaks at each repetition's start
    v = takes[wave]
    m = c.clip(wave).num_frames
    write_performance(tmp_path / "wave.mcap", perf(v.positions, v.conf, 1.25 / 30), {})
    peaks = [[k * m / 30 * 1.25, k * m / 30] for k in range(len(v) // m)]
    write_performance(tmp_path / "bob.mcap", takes[bob], {})
    first = [c.dofs[i].name for g in groups[:half] for i in g]
    second = [c.dofs[groups[g][0]].name for g in range(half, len(groups))]
    (tmp_path / "DESIGN.toml").write_text(
        f'creature = "spider"\n'
        f'[[take]]\nfile = "rom1.mcap"\nmimics = "rom"\ndofs = {json.dumps(first)}\n'
        f'[[take]]\nfile = "rom2.mcap"\nmimics = "rom"\ndofs = {json.dumps(second)}\n'
        f'[[take]]\nfile = "walk.mcap"\nmimics = "cycle:{walk}"\n'
        f'[[take]]\nfile = "wave.mcap"\nmimics = "cycle:{wave}"\npeaks = {json.dumps(peaks)}\n'
        f'[[take]]\nfile = "bob.mcap"\nmimics = "cycle:{bob}"\n'
        '[classifier]\nrecipe = "paper"\n'
    )
    spec = load_design(tmp_path / "DESIGN.toml")
    profile, report = fit_profile(spec, cv=False)
    methods = {t.mimics: t.method for t in report.takes}
    assert methods == {"rom": "as-is", f"cycle:{walk}": "dtw-prior", f"cycle:{wave}": "peaks",
                       f"cycle:{bob}": "as-is"}
    assert report.rom_values.shape[0] == c.rom.num_frames
    assert report.median_rom_correlation() > 0.95
    assert report.takes[1].missing_pct > 0.0
    # The warped takes land on the clip's phase: their mean cycle matches the original's.
    for name in (walk, wave):
        mm = c.clip(name).num_frames
        orig = takes[name].filled_positions()
        al = report.aligned_cycles[name]
        mean_o = orig.reshape(-1, mm, 15, 3).mean(axis=0)
        mean_a = al.reshape(-1, mm, 15, 3).mean(axis=0)
        assert np.sqrt(np.mean((mean_o - mean_a) ** 2)) < 0.03, name
    assert profile.cycle_names() == [walk, wave, bob]


def test_condition_positions_interpolates_gaps() -> None:
    t = np.arange(10) / 30.0
    pos = np.zeros((10, 15, 3))
    pos[:, :, 0] = np.arange(10)[:, None]
    conf = np.ones((10, 15))
    conf[3:6, 4] = 0.0
    pos[3:6, 4] = np.nan
    conf[:, 9] = 0.0  # never observed: takes its parent's trajectory
    out, missing = condition_positions(Performance(t, pos, conf, "t", 30.0))
    np.testing.assert_allclose(out[3:6, 4, 0], [3.0, 4.0, 5.0])
    from puppetry.human import PARENT_INDEX

    np.testing.assert_allclose(out[:, 9], out[:, PARENT_INDEX[9]])
    assert missing == pytest.approx(100.0 * (3 + 10) / 150)


# -- profile files ----------------------------------------------------------------------------------


def _rewrite(src: Path, dst: Path, edit) -> None:  # type: ignore[no-untyped-def]
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            zout.writestr(item.filename, edit(item.filename, zin.read(item.filename)))


def test_tampered_profiles_are_refused(fitted: tuple[Profile, FitReport, Path], tmp_path: Path) -> None:
    _, _, path = fitted

    def flip(name: str, data: bytes) -> bytes:
        if name == "arrays/b.npy":
            b = bytearray(data)
            b[-3] ^= 0x10
            return bytes(b)
        return data

    _rewrite(path, tmp_path / "flip.puppet", flip)
    with pytest.raises(ProfileError, match="checksum"):
        load_profile(tmp_path / "flip.puppet")

    def shape(name: str, data: bytes) -> bytes:
        if name == "profile.json":
            h = json.loads(data)
            h["arrays"]["b"]["shape"] = [h["arrays"]["b"]["shape"][0] + 1]
            return json.dumps(h).encode()
        return data

    _rewrite(path, tmp_path / "shape.puppet", shape)
    with pytest.raises(ProfileError, match="array b has shape"):
        load_profile(tmp_path / "shape.puppet")

    # A consistent but wrong array (its digest and header updated too): the cross-checks catch it.
    def short_b(name: str, data: bytes) -> bytes:
        if name == "arrays/b.npy":
            buf = io.BytesIO()
            np.save(buf, np.zeros(3), allow_pickle=False)
            return buf.getvalue()
        if name == "profile.json":
            h = json.loads(data)
            buf = io.BytesIO()
            np.save(buf, np.zeros(3), allow_pickle=False)
            h["arrays"]["b"].update(shape=[3], sha256=hashlib.sha256(buf.getvalue()).hexdigest())
            return json.dumps(h).encode()
        return data

    _rewrite(path, tmp_path / "short.puppet", short_b)
    with pytest.raises(ProfileError, match=r"b has shape \(3,\)"):
        load_profile(tmp_path / "short.puppet")

    data = path.read_bytes()
    (tmp_path / "cut.puppet").write_bytes(data[: len(data) // 2])
    with pytest.raises(ProfileError, match="cut.puppet"):
        load_profile(tmp_path / "cut.puppet")


# -- DESIGN.toml errors -------------------------------------------------------------------------------


def _design(tmp: Path, example: dict[str, Path], body: str) -> Path:
    p = tmp / "DESIGN.toml"
    text = body.replace("@", str(example["design"].parent) + "/")
    p.write_text(text)
    return p


BASE = """creature = "dinosaur"
[[take]]
file = "@rom.mcap"
mimics = "rom"
[[take]]
file = "@cycle-walk.mcap"
mimics = "cycle:walk"
"""


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ('[[take]]\nfile = "@nope.mcap"\nmimics = "cycle:run"\n', "does not exist"),
        ('[[take]]\nfile = "@cycle-run.mcap"\nmimics = "cycle:gallop"\n', "no cycle 'gallop'.*walk, run, roar"),
        ('[[take]]\nfile = "@cycle-run.mcap"\nmimics = "dance"\n', "mimics must be"),
        ("[mapping]\nepsilon = 0.2\nepsilom = 1\n", r"\[mapping\]: unknown key 'epsilom'"),
        ('[classifier]\nrecipe = "fancy"\n', r"\[classifier\]: recipe must be one of"),
        ("[classifier]\nc_grid = 3\n", "c_grid must be a list"),
        ('[classifier]\nignore_joints = ["legz"]\n', r"\[classifier\]: ignore_joints: unknown joint or group 'legz'"),
        ('[classifier]\nignore_joints = "legs"\n', "ignore_joints must be a list"),
        ('[classifier]\nnear_miss_none = ["xw"]\n', r"\[classifier\]: near_miss_none: unknown plane 'xw'"),
        ('[classifier]\ntemplate_gate = "yes"\n', r"\[classifier\]: template_gate must be true or false"),
        ("[classifier]\ntemplate_window = 1\n", r"\[classifier\]: template_window must be an integer of at least 2"),
        ("[classifier]\ntemplate_window = 15.5\n", "template_window must be an integer"),
        ("[classifier]\ntemplate_quantile = 1.5\n", r"\[classifier\]: template_quantile must be in \[0, 1\]"),
        ("[classifier]\ntemplate_none_quantile = -0.1\n", "template_none_quantile must be in"),
        ("[classifier]\ntemplate_joint_fraction = 0\n", "template_joint_fraction must be in"),
        ("[classifier]\ntemplate_factor = 0\n", "template_factor must be finite and greater than 0"),
        ("[classifier]\ntemplate_gates = true\n", r"\[classifier\]: unknown key 'template_gates'"),
        ("[mapping]\nsolver = \"cvx\"\n", "solver must be one of"),
        ("colour = 1\n", "unknown key 'colour'"),
        ('[[take]]\nfile = "@cycle-walk.mcap"\nmimics = "cycle:walk"\n', "'cycle:walk' already has a take"),
        ('[[take]]\nfile = "@rom.mcap"\nmimics = "rom"\ndofs = ["jaw_open"]\n', "unknown DOF|already covered"),
        ('[[take]]\nfile = "@rest.mcap"\nmimics = "rest"\npeaks = [[0, 0]]\n', "peaks make no sense"),
        ('[[take]]\nfile = "@cycle-run.mcap"\nmimics = "cycle:run"\nstart_s = 2\nend_s = 1\n', "must exceed start_s"),
        ('[[take]]\nfile = "@cycle-run.mcap"\nmimics = "cycle:run"\npeaks = [[1, 2, 3]]\n', "pair"),
        ('[[take]]\nfile = "@rest.mcap"\nmimics = "none"\npeaks = [[0, 0]]\n', "peaks make no sense for a free-motion"),
        ('[[take]]\nfile = "@rest.mcap"\nmimics = "none"\ndofs = ["jaw"]\n', "dofs is only for a ROM take"),
        ('[[take]]\nfile = "@nope.mcap"\nmimics = "none"\n', "does not exist"),
    ],
)
def test_design_errors(tmp_path: Path, example: dict[str, Path], extra: str, message: str) -> None:
    # A table header must follow the [[take]] entries: keys go at the top level first.
    top, rest = (extra, "") if not extra.startswith("[") else ("", extra)
    path = _design(tmp_path, example, top + BASE + rest)
    with pytest.raises(DesignSpecError, match=message):
        load_design(path)


def test_design_coverage_and_creature_errors(tmp_path: Path, example: dict[str, Path]) -> None:
    c = _creature()
    g0 = c.dofs[dof_groups(c.dofs)[0][0]].name
    partial = BASE.replace('mimics = "rom"', f'mimics = "rom"\ndofs = ["{g0}"]')
    with pytest.raises(DesignSpecError, match="not covered by any ROM take"):
        load_design(_design(tmp_path, example, partial))
    with pytest.raises(DesignSpecError, match="neither a built-in creature"):
        load_design(_design(tmp_path, example, BASE.replace('"dinosaur"', '"unicorn"')))
    no_cycle = BASE.split("[[take]]\nfile = \"@cycle-walk")[0]
    with pytest.raises(DesignSpecError, match="no cycle take"):
        load_design(_design(tmp_path, example, no_cycle))
    with pytest.raises(DesignSpecError, match="no such design file"):
        load_design(tmp_path / "missing.toml")
    (tmp_path / "bad.toml").write_text("creature = ")
    with pytest.raises(DesignSpecError, match="not valid TOML"):
        load_design(tmp_path / "bad.toml")
    # A recipe switch keeps the file's explicit overrides and resets the rest to the recipe's.
    spec = load_design(_design(tmp_path, example, BASE + "[classifier]\nc_grid = [5.0]\n"))
    assert spec.classifier.recipe == "robust" and spec.classifier.c_grid == (5.0,)
    legs = load_design(_design(tmp_path, example, BASE + '[classifier]\nignore_joints = ["legs", "head"]\n'))
    assert legs.classifier.ignore_joints == ("legs", "head")
    turned = load_design(_design(tmp_path, example, BASE + '[classifier]\nnear_miss_none = ["xz", "xy"]\n'))
    assert turned.classifier.near_miss_none == ("xz", "xy")
    assert spec.classifier.template_gate is True  # the robust default
    gate = load_design(_design(tmp_path, example, BASE + "[classifier]\ntemplate_gate = false\n"
                                                          "template_window = 12\ntemplate_joint_fraction = 0.5\n"
                                                          "template_quantile = 0.9\ntemplate_factor = 2\n"
                                                          "template_none_quantile = 0.2\n"))
    c = gate.classifier
    assert (c.template_gate, c.template_window, c.template_joint_fraction, c.template_quantile,
            c.template_factor, c.template_none_quantile) == (False, 12, 0.5, 0.9, 2.0, 0.2)
    assert gate.with_recipe("paper").classifier.template_window == 12
    paper = spec.with_recipe("paper")
    assert paper.classifier.recipe == "paper" and paper.classifier.c_grid == (5.0,)
    assert paper.classifier.summary_s == 0.0 and spec.classifier.summary_s > 0


class _StopAtClassifier(Exception):
    pass


def test_free_motion_takes_reach_the_classifier(
    tmp_path: Path, example: dict[str, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    from puppetry.synth import NoiseConfig, free_motion_take, preset

    # Two free-motion takes (several are allowed), one at another frame rate and one cropped.
    rng = np.random.default_rng(5)
    write_performance(tmp_path / "free-a.mcap",
                      free_motion_take(preset("designer"), 4.0, rng, fps=30.0, noise=NoiseConfig.light()), {})
    write_performance(tmp_path / "free-b.mcap",
                      free_motion_take(preset("designer"), 3.0, rng, fps=60.0, noise=NoiseConfig.light()), {})
    body = (BASE + f'[[take]]\nfile = "{tmp_path}/free-a.mcap"\nmimics = "none"\n'
            f'[[take]]\nfile = "{tmp_path}/free-b.mcap"\nmimics = "none"\nend_s = 2.0\n')
    spec = load_design(_design(tmp_path, example, body))
    assert [t.file.name for t in spec.none_takes] == ["free-a.mcap", "free-b.mcap"]
    assert [t.kind for t in spec.none_takes] == ["none", "none"] and spec.none_takes[1].end_s == 2.0
    assert [t.cycle for t in spec.cycle_takes] == ["walk"]  # not mistaken for a cycle

    seen: dict[str, object] = {}

    def fake_train(cycle_takes, rest_take, fps, config=None, rng=None, none_takes=None,  # type: ignore[no-untyped-def]
                   performer_takes=None, cycle_repetitions=None):
        seen["cycles"] = list(cycle_takes)
        seen["reps"] = cycle_repetitions
        seen["none"] = none_takes
        seen["performers"] = performer_takes
        raise _StopAtClassifier

    monkeypatch.setattr("puppetry.design.fit.train_classifier", fake_train)
    with pytest.raises(_StopAtClassifier):
        fit_profile(spec, cv=False)
    assert seen["cycles"] == ["walk"]
    # the template gate's repetitions: whole clip cycles of the aligned take, or none given
    reps = seen["reps"]
    assert reps is None or (isinstance(reps, dict) and list(reps) == ["walk"] and len(set(reps["walk"])) == 1)
    none = seen["none"]
    assert isinstance(none, list) and len(none) == 2
    # At the clip rate (30 fps): 4 s -> 120 frames; the 60 fps take cropped to 2 s -> 61 frames.
    assert [p.shape for p in none] == [(120, 15, 3), (61, 15, 3)]
    assert all(np.isfinite(p).all() for p in none)

    # Without free-motion takes the classifier gets none_takes=None (the data it had before).
    seen.clear()
    with pytest.raises(_StopAtClassifier):
        fit_profile(load_design(_design(tmp_path, example, BASE)), cv=False)
    assert seen["none"] is None and seen["performers"] is None


def test_example_free_motion_take(tmp_path: Path, example: dict[str, Path]) -> None:
    from puppetry.design.fit import load_take

    paths = write_example(CREATURE, tmp_path, seed=0, free_s=3.0)
    spec = load_design(paths["design"])
    assert [t.file for t in spec.none_takes] == [paths["none"].resolve()]
    free = load_take(paths["none"])
    assert len(free) == 90 and np.ptp(free.positions[:, :, 1], axis=0).max() > 0.05  # it moves
    # Its own random stream: the test user's session is the one written without it.
    assert np.array_equal(load_take(paths["user"]).positions, load_take(example["user"]).positions)
    assert "none" not in example and not (example["design"].parent / "free.mcap").exists()


def test_unreadable_take_is_a_design_error(tmp_path: Path, example: dict[str, Path]) -> None:
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    body = BASE + '[[take]]\nfile = "' + str(tmp_path / "junk.mcap") + '"\nmimics = "cycle:run"\n'
    spec = load_design(_design(tmp_path, example, body))
    with pytest.raises(DesignError, match="junk.mcap"):
        fit_profile(spec, cv=False)


# -- the CLI --------------------------------------------------------------------------------------


def test_cli_fit_report_and_evaluate(
    example: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    prof = tmp_path / "p.puppet"
    rep = tmp_path / "report"
    assert design_main(["fit", str(example["design"]), "-o", str(prof), "--report", str(rep),
                        "--recipe", "paper", "-q"]) == 0
    out = capsys.readouterr().out
    assert "wrote profile" in out and "recipe paper" in out
    assert load_profile(prof).classifier["recipe"] == "paper"
    md = (rep / "report.md").read_text()
    for piece in ("Table 4", "Table 3", "confusion.png", "table3.png", "E_MM", "E_AO", "E_SD", "E_ST"):
        assert piece in md
    pngs = sorted(p.name for p in (rep / "rom").glob("*.png"))
    assert len(pngs) == _creature().num_dofs
    for png in [rep / "confusion.png", rep / "table3.png", rep / "rom" / pngs[0]]:
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"]({png.relative_to(rep)})" in md
    args = ["evaluate", str(prof), "--performance", str(example["user"]), "--labels",
            str(example["labels"]), "--rest", str(example["user_rest"])]
    assert design_main(args) == 0
    text = capsys.readouterr().out
    assert "true \\ predicted" in text and "walk (" in text and "onset" in text
    assert design_main([*args, "--json", "--rule", "fast"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["classes"] == ["walk", "run", "roar", "none"]
    assert set(doc["frame_accuracy_pct"]) == {"raw", "fast"}
    assert set(doc["latency"]["fast"]) == {"walk", "run", "roar"}
    assert 0 <= doc["frame_accuracy_pct"]["raw"] <= 100


def test_cli_errors_exit_2(example: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert design_main(["fit", str(tmp_path / "none.toml"), "-o", str(tmp_path / "x")]) == 2
    assert "puppet design: error:" in capsys.readouterr().err
    (tmp_path / "broken.puppet").write_bytes(b"PK\x03\x04 nope")
    assert design_main(["evaluate", str(tmp_path / "broken.puppet"), "--performance",
                        str(example["user"]), "--labels", str(example["labels"])]) == 2
    assert "puppet design: error:" in capsys.readouterr().err
    assert design_main(["example", "unicorn", "-o", str(tmp_path / "u")]) == 2
    assert "unknown creature" in capsys.readouterr().err


def test_none_bias_is_a_dial_in_evaluate_coupler_and_classify_service(
    fitted: tuple[Profile, FitReport, Path], example: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    from services.classify.node import ClassifyConfig, ClassifyCore

    profile, _, path = fitted
    assert MotionClassifier.from_arrays(profile.classifier).none_bias == 0.3  # the robust recipe's
    args = ["evaluate", str(path), "--performance", str(example["user"]), "--labels", str(example["labels"]),
            "--rest", str(example["user_rest"]), "--json"]
    decided_none = {}
    for bias in (-1.0, 0.3, 1.5):
        assert design_main([*args, "--none-bias", str(bias)]) == 0
        counts = np.array(json.loads(capsys.readouterr().out)["counts"]["raw"])
        decided_none[bias] = counts[:, -1].sum() / counts.sum()
    assert design_main(args) == 0  # the profile's own operating point is 0.3
    counts = np.array(json.loads(capsys.readouterr().out)["counts"]["raw"])
    assert counts[:, -1].sum() / counts.sum() == decided_none[0.3]
    assert decided_none[-1.0] > decided_none[0.3] > decided_none[1.5]
    assert design_main([*args, "--none-bias", "nan"]) == 2
    assert "none_bias must be finite" in capsys.readouterr().err
    # the live path takes the same dial, and keeps its fast paths
    coupler = Coupler(profile, none_bias=1.5)
    assert coupler.classifier.none_bias == 1.5 and coupler.fast
    core = ClassifyCore(ClassifyConfig(profile=str(path), none_bias=-1.0))
    assert core.coupler.classifier.none_bias == -1.0
    # The template gate's counters, as the service reports them at close.
    assert core.template_counts() == (0, 0, 0)
    tg = core.coupler.classifier.template_gate
    assert tg is not None
    tg.checked, tg.vetoed, tg.rescued = 7, 3, 2
    assert core.template_counts() == (7, 3, 2)
    with pytest.raises(ValueError, match="none_bias"):
        ClassifyCore(ClassifyConfig(profile=str(path), none_bias=50.0))


def test_none_bias_sweep_scores_each_point_as_evaluate_does_and_chooses_within_the_bound(
    fitted: tuple[Profile, FitReport, Path], example: dict[str, Path], tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    _, _, path = fitted
    base = ["evaluate", str(path), "--performance", str(example["user"]), "--labels", str(example["labels"])]
    rest = ["--rest", str(example["user_rest"])]
    png = tmp_path / "sweep.png"
    assert design_main([*base, *rest, "--sweep-none-bias=-1:1.5:0.5", "--rule", "fast", "--json",
                        "--max-false-triggers", "10", "--plot", str(png)]) == 0
    doc = json.loads(capsys.readouterr().out)
    biases = [p["none_bias"] for p in doc["points"]]
    # The grid, plus the profile's own point (0.3), in order.
    assert biases == [-1.0, -0.5, 0.0, 0.3, 0.5, 1.0, 1.5] and doc["profile_none_bias"] == 0.3
    ft = [p["false_trigger_pct"] for p in doc["points"]]
    recall = [p["cycle_recall"] for p in doc["points"]]
    assert ft[-1] > ft[0] and recall[-1] > recall[0]  # the dial trades one for the other
    # Each point is what `evaluate --none-bias B` reports for that bias.
    for b in (-1.0, 0.3, 1.5):
        assert design_main([*base, *rest, "--none-bias", str(b), "--rule", "fast", "--json"]) == 0
        ev = json.loads(capsys.readouterr().out)
        point = doc["points"][biases.index(b)]
        assert point["class_accuracy"] == pytest.approx(ev["class_accuracy_pct"]["raw"], abs=1e-3)
        assert point["rule_class_accuracy"] == pytest.approx(ev["class_accuracy_pct"]["fast"], abs=1e-3)
        assert point["false_trigger_pct"] == pytest.approx(100.0 - ev["tables_pct"]["raw"][-1][-1], abs=1e-3)
    # The choice: the best cycle recall among the points within the bound.
    within = [p for p in doc["points"] if p["false_trigger_pct"] <= 10.0]
    assert within and doc["chosen"]["cycle_recall"] == max(p["cycle_recall"] for p in within)
    assert doc["chosen"]["false_trigger_pct"] <= 10.0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and doc["plot"] == str(png)
    # Text: a row per point, the profile's marked, the chosen bias named with where to set it.
    assert design_main([*base, *rest, "--sweep-none-bias", "0,0.6"]) == 0
    text = capsys.readouterr().out
    assert "*   0.3" in text and "chosen: none_bias" in text and "[services.classify.config]" in text
    # Without --rest, calibrated as the live service does, like evaluate.
    assert design_main([*base, "--sweep-none-bias", "0.6", "--json"]) == 0
    auto = json.loads(capsys.readouterr().out)
    assert auto["rest"].startswith("auto")
    assert design_main([*base, "--none-bias", "0.6", "--json"]) == 0
    ev = json.loads(capsys.readouterr().out)
    point = next(p for p in auto["points"] if p["none_bias"] == 0.6)
    assert point["class_accuracy"] == pytest.approx(ev["class_accuracy_pct"]["raw"], abs=1e-3)


@pytest.mark.parametrize(("extra", "message"), [
    (["--sweep-none-bias", "1:0:0.1"], "START <= STOP"),
    (["--sweep-none-bias", "0:1:0"], "STEP > 0"),
    (["--sweep-none-bias", "a,b"], "START:STOP:STEP"),
    (["--sweep-none-bias", "0:100:0.1"], "at most 201"),
    (["--sweep-none-bias", "0,9"], "outside +-5"),
    (["--sweep-none-bias", "0,1", "--none-bias", "0.5"], "do not go together"),
    (["--sweep-none-bias", "0,1", "--max-false-triggers", "150"], "percentage from 0 to 100"),
    (["--sweep-none-bias", "0,1", "--plot", "x.jpg"], "ending in .png"),
    (["--plot", "x.png"], "goes with --sweep-none-bias"),
    (["--max-false-triggers", "3"], "goes with --sweep-none-bias"),
])
def test_none_bias_sweep_errors_exit_2(
    fitted: tuple[Profile, FitReport, Path], example: dict[str, Path], extra: list[str], message: str,
    capsys: pytest.CaptureFixture[str],
) -> None:
    _, _, path = fitted
    args = ["evaluate", str(path), "--performance", str(example["user"]), "--labels", str(example["labels"]),
            "--rest", str(example["user_rest"]), *extra]
    assert design_main(args) == 2
    err = capsys.readouterr().err
    assert "puppet design: error:" in err and message in err
