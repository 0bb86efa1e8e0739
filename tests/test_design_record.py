"""``puppet design record``: a design session end to end on a private stack.

A scripted performer thread plays the synthetic designer (``puppetry.synth.designer_takes``): it
follows the session's ``sys.log`` take markers and answers every ``creature.pose`` frame with
the designer's frame for that clip frame, stamped with the pose's own time (a performer with no
lag), and publishes its rest pose at 30 Hz between takes. Every wait is bounded.
"""

from __future__ import annotations

import io
import re
import threading
import time
import tomllib
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zmq

from protocol import frames as f
from protocol.codec import FrameDecoder
from protocol.recording import RecordingReader
from puppetry.creatures import load_creature
from puppetry.design.fit import fit_profile, load_take
from puppetry.design.session import (
    DesignFileError,
    Samples,
    SessionError,
    edit_design,
    plan_takes,
    resample_onto_clip,
    take_entry,
    to_clip_time,
)
from puppetry.design.spec import load_design
from puppetry.performance import write_performance
from puppetry.rig.model import Creature
from puppetry.synth import designer_takes, preset, rest_take
from services.cli import design_cmd
from services.runtime.bus import Bus
from tests.helpers import short_run_dir

CREATURE = "spider"
SPEED = 8.0


class Performer(threading.Thread):
    """A synthetic designer following the session's clips on the bus."""

    def __init__(self, run_dir: Path, takes: dict[str, np.ndarray], rest: np.ndarray,
                 lag_ns: int = 0) -> None:
        super().__init__(daemon=True)
        self.run_dir = run_dir
        self.takes = takes  # mimics -> (F, 15, 3) designer frames for clip frames 0..F-1
        self.rest = rest
        self.lag_ns = lag_ns
        self.stop = threading.Event()
        self.ready = threading.Event()
        self.poses: list[tuple[str, list[np.ndarray]]] = []  # per take-start: poses seen, in order
        self.replayed: list[int] = []  # per replay: skeleton frames from the session
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            self._run()
        except BaseException as exc:  # noqa: BLE001 - re-raised by the test thread
            self.error = exc

    def _frame(self, seq: int, pos: np.ndarray, t_ns: int) -> f.Skeleton:
        return f.Skeleton(seq=seq, t_ns=t_ns, src_t_ns=t_ns, source="test-performer",
                          pos=pos.reshape(-1).tolist(), conf=[1.0] * 15, flags=f.SKEL_TRACKED)

    def _run(self) -> None:
        bus = Bus("performer", self.run_dir, ["creature.pose", "sys.log", "capture.skeleton"])
        dec = FrameDecoder()
        seq, k, idle = 0, 0, 0
        active: str | None = None
        source: np.ndarray | None = None
        replaying = False
        next_idle = time.monotonic()
        due: list[tuple[int, np.ndarray]] = []
        self.ready.set()
        try:
            while not self.stop.is_set():
                if active is None and time.monotonic() >= next_idle:
                    now = time.monotonic_ns()
                    bus.publish("capture.skeleton", self._frame(seq, self.rest[idle % len(self.rest)], now))
                    seq, idle = seq + 1, idle + 1
                    next_idle += 1 / 30
                wait_ms = 1 if due else 2
                if not bus.sub.poll(wait_ms, zmq.POLLIN):
                    bus.refresh_peers()
                for topic, payload in bus.recv_all():  # empty after a poll timeout
                    fr = dec.decode(topic, payload)
                    if isinstance(fr, f.Log):
                        word, *rest = fr.message.split()
                        fields = dict(x.split("=", 1) for x in rest if "=" in x)
                        if word == "take-start":
                            active, k = fields["mimics"], 0
                            # a partial ROM take has its own source (keyed by its frame count)
                            source = self.takes.get(f"{active}/{fields['frames']}", self.takes.get(active))
                            self.poses.append((active, []))
                        elif word == "take-end":
                            active, next_idle = None, time.monotonic()
                        elif word == "replay-start":
                            replaying = True
                            self.replayed.append(0)
                        elif word == "replay-end":
                            replaying = False
                    elif isinstance(fr, f.CreaturePose) and active is not None:
                        self.poses[-1][1].append(np.array(fr.values))
                        src = source
                        assert src is not None, active
                        # The designer's pose for this clip frame, from the time it was shown
                        # (plus the performer's lag): published when due, stamped with that time.
                        due.append((fr.t_ns + self.lag_ns, src[k % len(src)]))
                        k += 1
                    elif isinstance(fr, f.Skeleton) and replaying and fr.source == "design-replay":
                        self.replayed[-1] += 1
                now = time.monotonic_ns()
                while due and due[0][0] <= now:
                    t, pos = due.pop(0)
                    bus.publish("capture.skeleton", self._frame(seq, pos, t))
                    seq += 1
        finally:
            bus.close()


@pytest.fixture(scope="module")
def creature() -> Creature:
    return load_creature(CREATURE)


@pytest.fixture(scope="module")
def designer(creature: Creature) -> dict[str, object]:
    rng = np.random.default_rng(5)
    body = preset("designer")
    takes = designer_takes(creature, body, rng, repetitions=4)
    rest = rest_take(body, 2.0, rng, fps=30.0)
    return {"takes": takes, "rest": rest}


@pytest.fixture
def stack(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    with short_run_dir() as base:
        monkeypatch.setenv("PUPPET_RUN_BASE", str(base))
        d = base / "s"
        d.mkdir()
        yield d


def _start_performer(run_dir: Path, creature: Creature, designer: dict[str, object],
                     lag_ns: int = 0) -> Performer:
    takes = designer["takes"]
    assert isinstance(takes, dict)
    rest = designer["rest"].positions  # type: ignore[attr-defined]
    src = {"rest": rest, "rom": takes["rom"].positions,
           **{f"cycle:{c.name}": takes[c.name].positions for c in creature.cycles}}
    p = Performer(run_dir, src, rest, lag_ns)
    p.start()
    assert p.ready.wait(5.0)
    return p


def _run_session(argv: list[str], performer: Performer) -> int:
    try:
        return design_cmd.main(["record", *argv])
    finally:
        performer.stop.set()
        performer.join(5.0)
        assert not performer.is_alive()
        if performer.error is not None:
            raise performer.error


USER_DESIGN = """\
# my spider design (hand written)
creature = "spider"
designer = "alice"

[[take]]
file = "old-rest.mcap"
mimics = "rest"

[[take]]
file = "wave-by-hand.mcap"
mimics = "cycle:wave"

# the user's classifier choice
[classifier]
recipe = "robust"
"""


def test_session_end_to_end(stack: Path, tmp_path: Path, creature: Creature,
                            designer: dict[str, object], capsys: pytest.CaptureFixture[str]) -> None:
    takes = designer["takes"]
    assert isinstance(takes, dict)
    folder = tmp_path / "design"
    folder.mkdir()
    write_performance(folder / "old-rest.mcap", designer["rest"], {})  # type: ignore[arg-type]
    write_performance(folder / "wave-by-hand.mcap", takes["wave"], {})
    design = folder / "DESIGN.toml"
    design.write_text(USER_DESIGN)
    script = tmp_path / "answers.txt"
    # rest: keep; rom: keep; walk: replay, redo, then keep; wave: delete; bob: keep
    script.write_text("k\n# the ROM\nkeep\np\nr\nk\nd\nk\n")
    perf = _start_performer(stack, creature, designer)
    t0 = time.monotonic()
    rc = _run_session([str(design), "--run", "s", "--countdown", "0", "--speed", str(SPEED),
                       "--takes", "rest,rom,cycle:walk,cycle:wave,cycle:bob", "--script", str(script),
                       "--timeout", "10", "--wait", "5"], perf)
    out = capsys.readouterr()
    assert rc == 0, out.err
    assert time.monotonic() - t0 < 40

    # The poses published during each take are the clip's frames, in order (walk twice: redo).
    plans = {p.mimics: p for p in plan_takes(creature, "rest,rom,cycle:walk,cycle:wave,cycle:bob")}
    seen = [m for m, _ in perf.poses]
    assert seen == ["rest", "rom", "cycle:walk", "cycle:walk", "cycle:wave", "cycle:bob"]
    for mimics, poses in perf.poses:
        want = plans[mimics].values
        assert len(poses) == want.shape[0], mimics
        np.testing.assert_array_equal(np.array(poses), want)
    np.testing.assert_array_equal(plans["cycle:walk"].values, np.tile(creature.clip("walk").values, (4, 1)))
    # The replay published the recorded skeleton beside the clip: one skeleton per clip frame.
    assert perf.replayed == [plans["cycle:walk"].frames]

    # DESIGN.toml: rest replaced in place, wave (deleted in the session) left as the user had it,
    # the new takes appended after the last take; the user's other content kept.
    text = design.read_text()
    assert text.startswith("# my spider design (hand written)\n")
    assert "# the user's classifier choice\n[classifier]\nrecipe = \"robust\"" in text
    doc = tomllib.loads(text)
    assert doc["designer"] == "alice" and doc["classifier"] == {"recipe": "robust"}
    assert [(t["mimics"], t["file"]) for t in doc["take"]] == [
        ("rest", "rest.mcap"), ("cycle:wave", "wave-by-hand.mcap"), ("rom", "rom.mcap"),
        ("cycle:walk", "cycle-walk.mcap"), ("cycle:bob", "cycle-bob.mcap")]
    assert (folder / "old-rest.mcap").exists()  # never deleted
    assert not (folder / "cycle-wave.mcap").exists()
    spec = load_design(design)
    assert [t.mimics for t in spec.takes] == ["rest", "cycle:wave", "rom", "cycle:walk", "cycle:bob"]

    # The take files are readable recordings, frame-aligned with their clips.
    for name, mimics in [("rest.mcap", "rest"), ("rom.mcap", "rom"), ("cycle-walk.mcap", "cycle:walk"),
                         ("cycle-bob.mcap", "cycle:bob")]:
        plan = plans[mimics]
        p = load_take(folder / name)
        assert len(p) == plan.frames and abs(p.fps - plan.fps) < 1e-6, name
        with RecordingReader(folder / name) as r:
            info = r.info()
            counts = {t.topic: t.count for t in info.topics}
            assert counts["creature.pose"] == plan.frames
            assert counts["raw/capture.skeleton"] >= plan.frames - 1  # never exactly M (docstring)
            file_poses = [fr.values for _, _, fr in r.frames(["creature.pose"])
                          if isinstance(fr, f.CreaturePose)]
            assert info.metadata["design_take"] == mimics
        np.testing.assert_array_equal(np.array(file_poses), plan.values)
        # A lag-free performer: the recorded take is the designer's take, frame for frame.
        if mimics != "rest":
            src = takes["rom" if mimics == "rom" else mimics[6:]]
            ok = src.conf[: plan.frames] > 0
            err = np.abs(p.positions - src.positions[: plan.frames])[ok]
            assert err.max() < 1e-6, name
            np.testing.assert_allclose(p.conf, src.conf[: plan.frames], atol=1e-9)

    # puppet design fit reads it: the recorded takes are used as they are.
    profile, report = fit_profile(spec, cv=False)
    methods = {t.mimics: t.method for t in report.takes}
    assert methods["rom"] == "as-is" and methods["cycle:walk"] == "as-is" and methods["cycle:bob"] == "as-is"
    assert report.median_rom_correlation() > 0.9
    assert profile.cycle_names() == ["wave", "walk", "bob"]
    assert re.search(r"is ready: \S*puppet design fit", out.out), out.out  # the command as it can be typed


def test_new_design_partial_rom_lag_and_dtw(stack: Path, tmp_path: Path, creature: Creature,
                                             designer: dict[str, object], monkeypatch: pytest.MonkeyPatch,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    """A new DESIGN.toml (--creature), a partial ROM take replaced by the whole ROM, a late
    performer: --lag takes the delay out of the frame-aligned stream, --align dtw makes fit warp
    the real-timing one."""
    takes = designer["takes"]
    assert isinstance(takes, dict)
    design = tmp_path / "new" / "DESIGN.toml"
    design.parent.mkdir()
    part = plan_takes(creature, "rom:each")[0]
    assert part.dofs is not None
    lag_s = 0.1  # wall seconds behind the clip
    perf = _start_performer(stack, creature, designer, lag_ns=round(lag_s * 1e9))
    perf.takes[f"rom/{part.frames}"] = takes["rom"].positions[: part.frames]
    # Answers on stdin this time, with a typo that is asked again.
    monkeypatch.setattr("sys.stdin", io.StringIO("keep\nkepe\nk\nkeep\nquit\n"))
    rc = _run_session([str(design), "--creature", CREATURE, "--run", "s", "--countdown", "0",
                       "--speed", str(SPEED), "--lag", str(lag_s), "--align", "dtw", "--takes",
                       f"rom:{part.dofs[0]},rom,cycle:walk:3,cycle:bob"], perf)
    out = capsys.readouterr()
    assert rc == 0, out.err
    assert "unknown answer 'kepe'" in out.out
    assert [m for m, _ in perf.poses] == ["rom", "rom", "cycle:walk", "cycle:bob"]
    doc = tomllib.loads(design.read_text())
    assert doc["creature"] == CREATURE
    # the whole ROM replaced the partial take's entry; quit discarded the bob take
    assert doc["take"] == [
        {"file": "rom.mcap", "mimics": "rom", "topic": "raw/capture.skeleton"},
        {"file": "cycle-walk.mcap", "mimics": "cycle:walk", "topic": "raw/capture.skeleton"},
    ]
    assert (design.parent / f"rom-{part.dofs[0]}.mcap").exists()
    assert not (design.parent / "cycle-bob.mcap").exists()
    # With --lag the frame-aligned stream is the designer's again, despite the late performer.
    walk = load_take(design.parent / "cycle-walk.mcap")
    m = creature.clip("walk").num_frames
    assert len(walk) == 3 * m
    src = takes["walk"].positions[: 3 * m]
    ok = takes["walk"].conf[: 3 * m] > 0
    # Publishing jitter of the clip (about a millisecond of wall time) is all that is left.
    err = np.abs(walk.positions - src)[ok].mean()
    shifted = np.abs(walk.positions[: 3 * m - 24] - src[24:])[ok[24:]].mean()
    print(f"lag-compensated error {err:.4f} m; a 24-frame shift: {shifted:.4f} m")
    assert err < 0.01 and err < 0.2 * shifted, (err, shifted)
    # The raw stream (the entries' topic) keeps the real timing: the performer 0.8 clip s late.
    raw = load_take(design.parent / "cycle-walk.mcap", "raw/capture.skeleton")
    first = int(np.flatnonzero(np.all(np.abs(raw.positions - src[0]) < 1e-9, axis=(1, 2)))[0])
    with RecordingReader(design.parent / "cycle-walk.mcap") as r:
        t_first = [t for _, t, _ in r.frames(["raw/capture.skeleton"])][first] / 1e9
    assert t_first == pytest.approx(lag_s * SPEED, abs=0.05)
    # fit warps the raw streams onto the clips (the cycle with a whole number of repetitions).
    spec = load_design(design)
    assert all(t.topic == "raw/capture.skeleton" for t in spec.takes)
    _, report = fit_profile(spec, cv=False)
    methods = {t.mimics: t for t in report.takes}
    assert methods["rom"].method == "dtw" or methods["rom"].method.startswith("dtw")
    assert methods["cycle:walk"].method.startswith("dtw")
    assert methods["cycle:walk"].aligned_frames % m == 0
    # The same takes frame-aligned (with --lag): the entries without their topic.
    design.write_text(design.read_text().replace('topic = "raw/capture.skeleton"\n', ""))
    _, framed = fit_profile(load_design(design), cv=False)
    assert {t.method for t in framed.takes} == {"as-is"}
    dtw_r, framed_r = report.median_rom_correlation(), framed.median_rom_correlation()
    print(f"median ROM correlation: DTW on the raw stream {dtw_r:.3f}, frame-aligned {framed_r:.3f}")
    assert dtw_r > 0.8 and framed_r > 0.95


def test_no_skeleton_frames_is_an_error(stack: Path, tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    rc = design_cmd.main(["record", str(tmp_path / "D.toml"), "--creature", CREATURE, "--run", "s",
                          "--subscribers", "0", "--timeout", "0.3", "--takes", "rest"])
    assert rc == 2
    assert "no skeleton frames on capture.skeleton" in capsys.readouterr().err
    assert not (tmp_path / "D.toml").exists()


# -- pure parts ----------------------------------------------------------------------------------


def test_plan_takes(creature: Creature) -> None:
    plans = plan_takes(creature, None)
    assert [p.mimics for p in plans] == ["rest", "rom"] + [f"cycle:{c.name}" for c in creature.cycles]
    assert plans[0].frames == 60 and plans[1].frames == creature.rom.num_frames  # type: ignore[union-attr]
    each = plan_takes(creature, "rom:each")
    assert sum(p.frames for p in each) == creature.rom.num_frames  # type: ignore[union-attr]
    np.testing.assert_array_equal(np.concatenate([p.values for p in each]), creature.rom.values)  # type: ignore[union-attr]
    assert plan_takes(creature, "cycle:walk:6")[0].repetitions == 6
    assert plan_takes(creature, "none:3")[0].frames == 90
    for bad, msg in [("cycle:fly", "no cycle 'fly'"), ("rom:tail", "unknown DOF"), ("jump", "unknown take"),
                     ("rest:-1", "seconds must be > 0")]:
        with pytest.raises(SessionError, match=msg):
            plan_takes(creature, bad)


def test_resample_and_gaps() -> None:
    fps = 30.0
    t = np.arange(0, 40) / 25.0 - 0.1  # 25 Hz samples, from before the clip start
    pos = np.zeros((40, 15, 3))
    pos[:, :, 0] = t[:, None]  # x = time: interpolation is exact
    conf = np.ones((40, 15))
    conf[10:20, 3] = 0.0  # joint 3 missing for 0.4 s
    p, c = resample_onto_clip(Samples(t, pos, conf), 40, fps, lag_s=0.0, max_gap_s=0.1)
    grid = np.arange(40) / fps
    np.testing.assert_allclose(p[:, 0, 0], np.minimum(grid, t[-1]), atol=1e-12)
    assert c[:, 0].min() == 1.0
    hole = (grid > t[9] + 0.1) & (grid < t[20] - 0.1)
    assert hole.any() and np.all(c[hole, 3] == 0.0) and np.all(c[~hole & (grid <= t[-1]), 3] > 0.0)
    assert np.all(c[grid > t[-1] + 0.1, 0] == 0.0)  # past the last sample
    # lag: frame k takes the stream at k/fps + lag
    p2, _ = resample_onto_clip(Samples(t, pos, conf), 10, fps, lag_s=0.05)
    np.testing.assert_allclose(p2[:, 0, 0], np.arange(10) / fps + 0.05, atol=1e-12)
    # wall time -> clip time through the publish times (late frames stretch, outside: nominal)
    pub = np.array([0, 10, 30, 40]) * 1_000_000 + 5_000_000_000
    ts = np.array([-10, 0, 15, 40, 60]) * 1_000_000 + 5_000_000_000
    ct = to_clip_time(ts, pub, 100.0, 2.0)  # clip frames at 0, 10, 20, 30 ms; speed 2 outside
    np.testing.assert_allclose(ct, [-0.02, 0.0, 0.0125, 0.03, 0.03 + 0.04], atol=1e-12)


def test_edit_design_replaces_in_place(creature: Creature) -> None:
    plans = {p.stem: p for p in plan_takes(creature, "rom:each")}
    first, second = list(plans.values())[:2]
    assert first.dofs is not None
    text = ('creature = "spider"  # mine\n\n[[take]]\nfile = "a.mcap"\nmimics = "rom"\n'
            f'dofs = ["{first.dofs[0]}"]\n\n[[take]]\nfile = "w.mcap"\nmimics = "cycle:walk"\n'
            '# note about the next table\n\n[mapping]\nepsilon = 0.2\n')
    entry = take_entry(second, "b.mcap", None, "new")
    new, replaced = edit_design(text, creature, second, entry)
    assert replaced == []
    doc = tomllib.loads(new)
    assert [t["file"] for t in doc["take"]] == ["a.mcap", "w.mcap", "b.mcap"]
    assert new.index("b.mcap") < new.index("# note about the next table") < new.index("[mapping]")
    # the whole ROM replaces every ROM entry, in the first one's place
    whole = plan_takes(creature, "rom")[0]
    new2, replaced2 = edit_design(new, creature, whole, take_entry(whole, "rom.mcap", None, "x"))
    assert [t["file"] for t in replaced2] == ["a.mcap", "b.mcap"]
    doc2 = tomllib.loads(new2)
    assert [t["file"] for t in doc2["take"]] == ["rom.mcap", "w.mcap"]
    assert doc2["mapping"] == {"epsilon": 0.2} and "# mine" in new2
    with pytest.raises(DesignFileError, match="own \\[\\[take\\]\\] table"):
        edit_design('creature = "spider"\ntake = [{file = "a.mcap", mimics = "rom"}]\n', creature,
                    whole, take_entry(whole, "r.mcap", None, ""))
