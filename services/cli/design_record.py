"""``puppet design record``: a design session (paper section 4.1) against a running stack.

    puppet design record DESIGN.toml [--creature NAME] [--run STACK] [--countdown 3]
                         [--takes rest,rom,cycle:walk,...] [--script FILE] [--speed 1]

The session walks the designer through each take of ``--takes``: it announces the take (which
ROM segments' DOFs and when, or which cycle and how many repetitions, and how long), counts
down while holding the clip's first pose, then plays the creature clip to mimic on
``creature.pose`` at the clip's frame rate while it records the performer's
``capture.skeleton`` stream. Any capture source publishing ``capture.skeleton`` works (a sensor,
``puppet replay``, a synthetic publisher); the browser stage shows whatever arrives on
``creature.pose`` beside the performer, so the session needs nothing of the stage but the bus.
After each take it asks ``[k]eep, [r]edo, re[p]lay, [d]elete, [q]uit`` on stdin, or reads the
answers from ``--script`` (one per line, ``#`` comments) for automation and tests.

Take specs (``--takes``, comma separated; default ``rest,rom`` and every cycle of the creature):

- ``rest`` / ``rest:S``: stand still for S seconds (default 2), the creature shown at rest;
- ``rom``: the whole ROM clip; ``rom:DOF+DOF``: only the segments of those DOFs' groups (a
  ``dofs = [...]`` entry); ``rom:each``: one take per DOF group;
- ``cycle:NAME`` / ``cycle:NAME:N``: the cycle repeated N times (default ``--repetitions``);
- ``none:S``: S seconds of free motion mimicking nothing (a ``mimics = "none"`` take).

Decisions:

- **Time alignment: resampled onto the clip's frames.** Every pose sent is stamped with its real
  publish time; each skeleton frame's time (its ``src_t_ns``, the capture time, when that is
  within 2 s of its arrival, else the arrival time) is mapped to clip time through those publish
  times, and the stream is linearly interpolated at the clip frame times ``k / fps`` (plus
  ``--lag``, the designer's reaction and display delay). The take recording then holds exactly
  the clip's frame count (a whole number of repetitions for a cycle) at the clip's rate, so
  ``puppet design fit`` takes it *as is* (frame k = clip frame k): the paper's "pair of
  synchronized creature and designer motions", deterministic and with no DTW failure modes.
  ``--align dtw`` instead points the DESIGN.toml entry at the real-timing stream (below), and
  ``fit`` aligns it by dynamic time warping; the choice can be changed later by editing the
  entry's ``topic``.
- **Take recording** (``<stem>.mcap`` beside the DESIGN.toml): ``capture.skeleton`` = the
  resampled take, times relative to the clip start (frame k at ``k / fps``); ``creature.pose`` =
  the clip frames at the same times (so ``puppet replay``/``render`` show the pair side by side);
  ``raw/capture.skeleton`` = the skeleton frames as received, times relative to the clip start in
  clip seconds, from the clip start to 0.5 s (wall) after its end (its last frame dropped if
  its count equals the clip's, or a multiple of a cycle's, so fit never takes it for
  frame-aligned). Metadata: ``design_take``,
  ``creature``, ``clip_frames``, ``repetitions``, ``fps``, ``speed``, ``lag_s``, ``coverage``.
- **Missing data**: a joint with no valid sample within ``0.25 s x speed`` of clip time of a
  frame gets confidence 0 there (fit fills it by interpolation in time); frames with the
  ``SKEL_LOST`` flag count as missing. A take with no skeleton frame at all cannot be kept.
- **Answers**: ``keep`` writes the take file and the DESIGN.toml entry at once (a crash later
  loses nothing); ``redo`` records the same take again; ``replay`` publishes the recorded
  skeleton (``source = "design-replay"``) and the clip poses together again, then asks again;
  ``delete`` discards this recording and moves on (an entry for the same take from an earlier
  session is left as it was); ``quit`` discards this recording and ends the session. End of
  input counts as ``quit``.
- **DESIGN.toml editing** keeps the user's text: a new take replaces, in place, the entry it
  supersedes (same rest/cycle; for ROM takes every entry covering one of its DOF groups), other
  superseded entries are removed, otherwise it is appended after the last ``[[take]]``. The file
  is re-read after each edit and the edit is refused if anything but the takes changed. A take
  file is overwritten only if the replaced entry named it; otherwise a free name is chosen.
- **Speed** (``--speed F``, for tests and rehearsal): the clip plays F times faster; clip times
  are the wall times times F. The countdown is not sped up (it is for the person).
- The session waits (``--wait``) for ``--subscribers`` subscribers to ``creature.pose`` (the
  stage) and for the first skeleton frame before the first take; a session without a
  subscriber warns and goes on, one without skeleton frames fails.

Progress lines go to stdout; a ``sys.log`` frame (service ``design-record``) marks each step
(``take-start mimics=... frames=... fps=...``, ``take-end``, ``countdown N``, ``replay-start``)
for a stage HUD or a scripted performer. Errors print ``puppet design: error: ...``, exit 2.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import re
import sys
import time
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
import zmq

from protocol import frames as f
from protocol.codec import FrameDecoder, encode
from protocol.recording import RecordingWriter
from protocol.topics import with_namespace
from puppetry.human import INDEX, NUM_JOINTS
from puppetry.rig.model import Creature
from puppetry.rig.rom import dof_groups

EXIT_ERROR = 2
SERVICE = "design-record"
#: Default seconds of the rest take (standing still at the start of a session).
REST_S = 2.0
#: Default repetitions of a cycle take.
REPETITIONS = 4
#: A joint sample farther than this (wall seconds, times the speed in clip time) from a clip
#: frame does not count for it: that frame's joint gets confidence 0.
MAX_GAP_S = 0.25
#: Wall seconds the recording goes on after the clip's last frame (the last frames' skeletons
#: arrive a little later; the raw stream keeps them for DTW).
TAIL_S = 0.5
#: A skeleton's ``src_t_ns`` is trusted as its capture time when it lies this close before its
#: arrival; else (another machine's clock, an unrestamped replay) the arrival time is used.
SRC_TRUST_NS = 2_000_000_000
RAW_PREFIX = "raw"
ANSWERS = {"k": "keep", "keep": "keep", "r": "redo", "redo": "redo", "p": "replay",
           "replay": "replay", "d": "delete", "delete": "delete", "q": "quit", "quit": "quit"}


class SessionError(Exception):
    """A design session that cannot go on; the message says why and what to do."""


def dof_set_id(creature: Creature) -> str:
    """The pose DOF-set id for a creature without a profile (as :attr:`Profile.dof_set`)."""
    h = hashlib.sha256("\n".join(creature.dof_names).encode()).hexdigest()[:8]
    return f"{creature.name}-{h}"


# -- planning ----------------------------------------------------------------------------------


@dataclass
class TakePlan:
    """One take of the session: what the designer mimics and the clip frames to play."""

    mimics: str  # the DESIGN.toml mimics value
    values: np.ndarray  # (F, N) creature DOF values played, one row per clip frame
    fps: float
    stem: str  # take file name without suffix
    dofs: tuple[str, ...] | None = None  # ROM takes covering only some groups
    groups: tuple[int, ...] = ()  # ROM takes: the DOF groups covered
    repetitions: int = 1
    cycle_frames: int = 0  # cycles: frames of one repetition
    segments: tuple[tuple[int, str], ...] = ()  # (first frame, what moves) for announcements

    @property
    def frames(self) -> int:
        return int(self.values.shape[0])

    @property
    def duration_s(self) -> float:
        return self.frames / self.fps

    def describe(self) -> str:
        """The announcement: what to mimic and for how long."""
        if self.mimics == "rest":
            return f"REST: stand still, arms relaxed, for {self.duration_s:.1f} s"
        if self.mimics == "none":
            return f"FREE MOTION: move freely (mimic nothing) for {self.duration_s:.1f} s"
        if self.mimics.startswith("cycle:"):
            return (f"CYCLE {self.mimics[6:]!r}: mimic it {self.repetitions} times "
                    f"({self.cycle_frames} frames each), {self.duration_s:.1f} s")
        lines = [f"ROM: mimic each DOF group in turn (up, back, down, back), {self.duration_s:.1f} s"]
        lines += [f"   {k / self.fps:6.1f} s  {what}" for k, what in self.segments]
        return "\n".join(lines)


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("._") or "take"


def plan_takes(creature: Creature, spec: str | None, repetitions: int = REPETITIONS) -> list[TakePlan]:
    """The session's takes from a ``--takes`` string (see the module docstring).

    Raises :class:`SessionError` naming a bad item.
    """
    from puppetry.design.fit import group_spans

    rom = creature.rom
    if spec is None:
        items = ["rest", "rom"] + [f"cycle:{c.name}" for c in creature.cycles]
    else:
        items = [s.strip() for s in spec.split(",") if s.strip()]
    if not items:
        raise SessionError("--takes lists no take")
    rest_fps = float(rom.fps) if rom is not None else 30.0
    rest_row = np.asarray(creature.rest_values(), dtype=np.float64)
    groups = dof_groups(creature.dofs)
    names = creature.dof_names
    out: list[TakePlan] = []
    free = 0

    def seconds(item: str, arg: str, default: float) -> float:
        if not arg:
            return default
        try:
            s = float(arg)
        except ValueError:
            raise SessionError(f"--takes {item!r}: {arg!r} is not a number of seconds") from None
        if not (math.isfinite(s) and s > 0):
            raise SessionError(f"--takes {item!r}: seconds must be > 0")
        return s

    def rom_take(gs: list[int], dofs: tuple[str, ...] | None, stem: str) -> TakePlan:
        assert rom is not None
        spans = group_spans(creature, rom)
        idx = np.concatenate([np.arange(*spans[g]) for g in gs])
        segs, at = [], 0
        for g in gs:
            segs.append((at, " + ".join(names[i] for i in groups[g])))
            at += spans[g][1] - spans[g][0]
        return TakePlan("rom", rom.values[idx].astype(np.float64), float(rom.fps), stem, dofs,
                        tuple(gs), 1, 0, tuple(segs))

    for item in items:
        kind, _, arg = item.partition(":")
        if kind == "rest":
            n = max(2, round(seconds(item, arg, REST_S) * rest_fps))
            out.append(TakePlan("rest", np.tile(rest_row, (n, 1)), rest_fps, "rest"))
        elif kind == "none":
            n = max(2, round(seconds(item, arg, 30.0) * rest_fps))
            free += 1
            out.append(TakePlan("none", np.tile(rest_row, (n, 1)), rest_fps, f"free-{free}"))
        elif kind == "rom":
            if rom is None:
                raise SessionError(f"creature {creature.name!r} has no ROM clip")
            if not arg:
                out.append(rom_take(list(range(len(groups))), None, "rom"))
            elif arg == "each":
                for g, grp in enumerate(groups):
                    out.append(rom_take([g], tuple(names[i] for i in grp), f"rom-{_safe(names[grp[0]])}"))
            else:
                wanted = [d for d in arg.split("+") if d]
                bad = [d for d in wanted if d not in names]
                if bad:
                    raise SessionError(f"--takes {item!r}: unknown DOF(s) {', '.join(bad)}; "
                                       f"DOFs: {', '.join(names)}")
                gs = [g for g, grp in enumerate(groups) if any(names[i] in wanted for i in grp)]
                out.append(rom_take(gs, tuple(wanted), f"rom-{_safe(wanted[0])}"))
        elif kind == "cycle":
            name, reps = arg, repetitions
            head, sep, tail = arg.rpartition(":")
            if sep and tail.isdigit():
                name, reps = head, int(tail)
            cycles = [c.name for c in creature.cycles]
            if name not in cycles:
                raise SessionError(f"--takes {item!r}: creature {creature.name!r} has no cycle "
                                   f"{name!r} (cycles: {', '.join(cycles) or 'none'})")
            if reps < 1:
                raise SessionError(f"--takes {item!r}: repetitions must be >= 1")
            clip = creature.clip(name)
            out.append(TakePlan(f"cycle:{name}", np.tile(clip.values, (reps, 1)).astype(np.float64),
                                float(clip.fps), f"cycle-{_safe(name)}", None, (), reps,
                                clip.num_frames))
        else:
            raise SessionError(f"--takes: unknown take {item!r} (use rest[:S], rom, rom:each, "
                               "rom:DOF+DOF, cycle:NAME[:N] or none:S)")
    return out


# -- time alignment (pure) ---------------------------------------------------------------------


@dataclass
class Samples:
    """Skeleton frames received during a take, times in clip seconds (0 = first clip frame)."""

    t: np.ndarray  # (S,) clip seconds, increasing
    pos: np.ndarray  # (S, 15, 3)
    conf: np.ndarray  # (S, 15), 0 where missing or the performer was lost
    performer: int = 0


def to_clip_time(ts_ns: np.ndarray, pub_ns: np.ndarray, fps: float, speed: float) -> np.ndarray:
    """Clip seconds of wall times ``ts_ns``: through the poses' publish times ``pub_ns`` (pose k
    shown from ``pub_ns[k]``, clip time ``k / fps``), linear at the nominal rate outside them."""
    ts = np.asarray(ts_ns, dtype=np.float64)
    pub = np.asarray(pub_ns, dtype=np.float64)
    clip_t = np.arange(pub.size) / fps
    out = np.interp(ts, pub, clip_t)
    before = ts < pub[0]
    after = ts > pub[-1]
    out[before] = (ts[before] - pub[0]) / 1e9 * speed
    out[after] = clip_t[-1] + (ts[after] - pub[-1]) / 1e9 * speed
    return out


def resample_onto_clip(s: Samples, frames: int, fps: float, lag_s: float = 0.0,
                       max_gap_s: float = MAX_GAP_S) -> tuple[np.ndarray, np.ndarray]:
    """(positions (frames, 15, 3), conf (frames, 15)): the stream at clip times ``k/fps + lag_s``.

    Linear interpolation per joint over its valid samples; a frame with no valid sample of a joint
    within ``max_gap_s`` (clip seconds) gets conf 0 for it and the interpolated position of all
    samples (the source's estimate), never NaN.
    """
    if s.t.size == 0:
        raise ValueError("no skeleton samples")
    grid = np.arange(frames) / fps + lag_s
    pos = np.zeros((frames, NUM_JOINTS, 3))
    conf = np.zeros((frames, NUM_JOINTS))
    for j in range(NUM_JOINTS):
        ok = s.conf[:, j] > 0.0
        src = ok if ok.any() else np.ones_like(ok)
        tj = s.t[src]
        for a in range(3):
            pos[:, j, a] = np.interp(grid, tj, s.pos[src, j, a])
        if not ok.any():
            continue
        conf[:, j] = np.interp(grid, tj, s.conf[src, j])
        # Distance to the nearest valid sample, for the gap rule.
        k = np.searchsorted(tj, grid).clip(1, tj.size - 1) if tj.size > 1 else np.zeros(frames, int)
        near = np.minimum(np.abs(grid - tj[k]), np.abs(grid - tj[k - 1])) if tj.size > 1 else np.abs(grid - tj[0])
        conf[near > max_gap_s, j] = 0.0
    return pos, np.clip(conf, 0.0, 1.0)


# -- DESIGN.toml editing (pure text) -----------------------------------------------------------

_HEADER = re.compile(r"""^\s*(\[\[?)\s*([A-Za-z0-9_\-."' ]+?)\s*\]\]?\s*(#.*)?$""")


class DesignFileError(SessionError):
    """The DESIGN.toml cannot be edited safely."""


def _take_spans(lines: list[str]) -> list[tuple[int, int]]:
    """[first, end) line spans of the ``[[take]]`` tables; trailing blank and comment lines are
    left out (they usually introduce the next table)."""
    heads = [(i, m.group(1) == "[[" and m.group(2).strip() == "take")
             for i, line in enumerate(lines) if (m := _HEADER.match(line))]
    spans = []
    for n, (i, is_take) in enumerate(heads):
        if not is_take:
            continue
        end = heads[n + 1][0] if n + 1 < len(heads) else len(lines)
        while end > i + 1 and (not lines[end - 1].strip() or lines[end - 1].lstrip().startswith("#")):
            end -= 1
        spans.append((i, end))
    return spans


def take_entry(plan: TakePlan, file: str, topic: str | None, note: str) -> dict[str, Any]:
    """The ``[[take]]`` table for a recorded take (as TOML values)."""
    entry: dict[str, Any] = {"file": file, "mimics": plan.mimics}
    if plan.dofs is not None:
        entry["dofs"] = list(plan.dofs)
    if topic is not None:
        entry["topic"] = topic
    entry["_note"] = note
    return entry


def _entry_text(entry: dict[str, Any]) -> str:
    lines = ["[[take]]"]
    if entry.get("_note"):
        lines.append(f"# {entry['_note']}")
    for k, v in entry.items():
        if not k.startswith("_"):
            lines.append(f"{k} = {json.dumps(v)}")  # JSON strings/lists of strings are TOML
    return "\n".join(lines) + "\n"


def supersedes(creature: Creature, plan: TakePlan, old: dict[str, Any]) -> bool:
    """Whether the new take ``plan`` replaces the existing entry ``old``."""
    m = old.get("mimics")
    if plan.mimics == "none":
        return False
    if plan.mimics != "rom":
        return m == plan.mimics
    if m != "rom":
        return False
    if plan.dofs is None or old.get("dofs") is None:
        return True
    names = creature.dof_names
    old_groups = {g for g, grp in enumerate(dof_groups(creature.dofs))
                  if any(names[i] in old["dofs"] for i in grp)}
    return bool(old_groups & set(plan.groups))


def edit_design(text: str, creature: Creature, plan: TakePlan, entry: dict[str, Any],
                where: str = "DESIGN.toml") -> tuple[str, list[dict[str, Any]]]:
    """``text`` with ``entry`` put in (module docstring), and the entries it replaced.

    Raises :class:`DesignFileError` when the file's takes are not plain ``[[take]]`` tables or
    the edit would change anything but the takes.
    """
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise DesignFileError(f"{where}: not valid TOML ({exc})") from None
    takes = doc.get("take", [])
    if not isinstance(takes, list) or not all(isinstance(t, dict) for t in takes):
        raise DesignFileError(f"{where}: 'take' must be [[take]] tables")
    lines = text.splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):
        lines[-1] += "\n"
    spans = _take_spans(lines)
    if len(spans) != len(takes):
        raise DesignFileError(
            f"{where}: found {len(spans)} [[take]] headers but {len(takes)} takes; write every take "
            "as its own [[take]] table so the session can edit the file")
    hit = [i for i, t in enumerate(takes) if supersedes(creature, plan, t)]
    new_text = _entry_text(entry)
    clean = {k: v for k, v in entry.items() if not k.startswith("_")}
    if hit:
        expected = [clean if i == hit[0] else t for i, t in enumerate(takes) if i == hit[0] or i not in hit]
        out: list[str] = []
        cur = 0
        for i, (a, b) in enumerate(spans):
            if i not in hit:
                continue
            out.extend(lines[cur:a])
            cur = b
            if i == hit[0]:
                out.append(new_text)
            else:  # a removed table: its following blank lines go too
                while cur < len(lines) and not lines[cur].strip():
                    cur += 1
        out.extend(lines[cur:])
    else:
        expected = [*takes, clean]
        at = spans[-1][1] if spans else len(lines)
        before = lines[:at]
        sep = ["\n"] if before and before[-1].strip() else []
        after = lines[at:]
        out = [*before, *sep, new_text, *(["\n"] if after and after[0].strip() else []), *after]
    result = "".join(out)
    check = tomllib.loads(result)
    if check.get("take", []) != expected or {k: v for k, v in check.items() if k != "take"} != {
        k: v for k, v in doc.items() if k != "take"
    }:
        raise DesignFileError(f"{where}: editing the takes would change other content; "
                              "edit the file by hand")
    return result, [takes[i] for i in hit]


# -- the session -------------------------------------------------------------------------------


class Answers:
    """The designer's answers: lines of a script file, or stdin (prompting)."""

    def __init__(self, script: str | None, out: IO[str]) -> None:
        self.out = out
        self._lines: Iterator[str] | None = None
        if script is not None:
            try:
                text = Path(script).read_text(encoding="utf-8")
            except OSError as exc:
                raise SessionError(f"cannot read --script {script}: {exc}") from None
            self._lines = iter(
                ln.split("#", 1)[0].strip() for ln in text.splitlines() if ln.split("#", 1)[0].strip()
            )

    def ask(self, prompt: str) -> str:
        """One answer among keep/redo/replay/delete/quit (end of input: quit)."""
        while True:
            print(prompt, end="", file=self.out, flush=True)
            if self._lines is not None:
                raw = next(self._lines, None)
                if raw is not None:
                    print(raw, file=self.out, flush=True)
            else:
                line = sys.stdin.readline()
                raw = line.strip() if line else None
            if raw is None:
                print("(end of input: quit)", file=self.out, flush=True)
                return "quit"
            ans = ANSWERS.get(raw.lower())
            if ans is not None:
                return ans
            print(f"  unknown answer {raw!r}", file=self.out, flush=True)


@dataclass
class Recorded:
    """One recorded take: the resampled pair and the raw stream."""

    plan: TakePlan
    positions: np.ndarray  # (F, 15, 3) at the clip frames
    conf: np.ndarray  # (F, 15)
    raw: Samples  # clip-time samples from the clip start
    performer: int
    coverage: float  # fraction of frames with the torso observed
    clip_start_ns: int


class Session:
    """A design session on a running stack's bus (see the module docstring)."""

    def __init__(self, args: argparse.Namespace, creature: Creature, run_dir: Path,
                 out: IO[str] = sys.stdout) -> None:
        from services.cli.stack import tool_name
        from services.runtime.bus import Bus

        self.args = args
        self.creature = creature
        self.out = out
        self.speed = float(args.speed)
        self.dof_set = dof_set_id(creature)
        self.skel_topic = with_namespace(args.namespace, "capture.skeleton")
        self.pose_topic = with_namespace(args.namespace, "creature.pose")
        self.bus = Bus(tool_name("design-record"), run_dir, [self.skel_topic], recv_hwm=10_000)
        self.dec = FrameDecoder()
        self.pose_seq = 0
        self.skel_seq = 0
        self.log_seq = 0
        self._last_refresh = 0.0

    def close(self) -> None:
        self.bus.close()

    def say(self, msg: str) -> None:
        print(msg, file=self.out, flush=True)

    def log(self, msg: str) -> None:
        now = time.monotonic_ns()
        self.bus.publish("sys.log", f.Log(seq=self.log_seq, t_ns=now, src_t_ns=now, service=SERVICE,
                                          level="info", message=msg))
        self.log_seq += 1

    # -- bus helpers

    def _receive(self, until_ns: int, sink: list[tuple[int, f.Skeleton]] | None) -> None:
        """Receive skeleton frames until ``until_ns`` (monotonic), appending (time, frame)."""
        while True:
            now = time.monotonic_ns()
            if time.monotonic() - self._last_refresh > 0.5:
                self.bus.refresh_peers()  # a capture started or restarted
                self._last_refresh = time.monotonic()
            wait_ms = (until_ns - now) / 1e6
            if wait_ms <= 0:
                return
            if not self.bus.sub.poll(max(1, math.ceil(wait_ms)), zmq.POLLIN):
                continue
            rx = time.monotonic_ns()
            for topic, payload in self.bus.recv_all():
                fr = self.dec.decode(topic, payload)
                if not isinstance(fr, f.Skeleton):
                    continue
                if self.args.performer_id >= 0 and fr.performer != self.args.performer_id:
                    continue
                if sink is not None:
                    ts = fr.src_t_ns if 0 <= rx - fr.src_t_ns <= SRC_TRUST_NS else rx
                    sink.append((ts, fr))

    def _drain(self) -> None:
        while self.bus.recv_all():
            pass

    def wait_ready(self) -> None:
        """Wait for the stage's subscription and the first skeleton frame (bounded)."""
        want = int(self.args.subscribers)
        if want > 0:
            missing = self.bus.wait_for_subscribers({self.pose_topic: want}, float(self.args.wait))
            if missing:
                self.say(f"warning: {missing[self.pose_topic]} of {want} subscriber(s) to "
                         f"{self.pose_topic} missing after {self.args.wait:g} s (is the stage running?); "
                         "going on")
        got: list[tuple[int, f.Skeleton]] = []
        deadline = time.monotonic_ns() + int(float(self.args.timeout) * 1e9)
        while not got and time.monotonic_ns() < deadline:
            self._receive(min(deadline, time.monotonic_ns() + 50_000_000), got)
        if not got:
            raise SessionError(f"no skeleton frames on {self.skel_topic} within {self.args.timeout:g} s: "
                               "is a capture (or replay) running on this stack?")

    def _pose(self, values: np.ndarray) -> int:
        now = time.monotonic_ns()
        self.bus.publish(self.pose_topic, f.CreaturePose(
            seq=self.pose_seq, t_ns=now, src_t_ns=now, dof_set=self.dof_set,
            values=[float(v) for v in values]))
        self.pose_seq += 1
        return now

    def _play(self, plan: TakePlan, sink: list[tuple[int, f.Skeleton]] | None,
              replay: Recorded | None = None) -> np.ndarray:
        """Publish the clip frames at ``fps x speed``; returns their publish times (ns)."""
        period = 1e9 / (plan.fps * self.speed)
        start = time.monotonic_ns()
        pub = np.zeros(plan.frames, dtype=np.int64)
        seg = dict(plan.segments)
        for k in range(plan.frames):
            self._receive(start + round(k * period), sink)
            pub[k] = self._pose(plan.values[k])
            if replay is not None:
                self._skeleton(replay, k, int(pub[k]))
            if k in seg and replay is None and len(plan.segments) > 1:
                self.say(f"   now: {seg[k]}")
        self._receive(time.monotonic_ns() + round(TAIL_S * 1e9), sink)
        return pub

    def _skeleton(self, rec: Recorded, k: int, now: int) -> None:
        self.bus.publish(self.skel_topic, f.Skeleton(
            seq=self.skel_seq, t_ns=now, src_t_ns=now, performer=rec.performer, source="design-replay",
            pos=rec.positions[k].reshape(-1).tolist(), conf=rec.conf[k].tolist()))
        self.skel_seq += 1

    # -- one take

    def record(self, plan: TakePlan, number: str) -> Recorded | None:
        """Announce, count down, play and record one take; None when nothing was received."""
        self.say(f"\n=== take {number}: {plan.describe()}")
        self._drain()  # frames that queued up while the designer was answering
        self.log(f"take-announce mimics={plan.mimics} frames={plan.frames} fps={plan.fps:g} take={number}")
        sink: list[tuple[int, f.Skeleton]] = []
        for c in range(int(self.args.countdown), 0, -1):
            self.say(f"   {c}...")
            self.log(f"countdown {c}")
            end = time.monotonic_ns() + 1_000_000_000
            while time.monotonic_ns() < end:
                self._pose(plan.values[0])  # hold the start pose so the stage shows it
                self._receive(min(end, time.monotonic_ns() + round(1e9 / plan.fps)), sink)
        self.say("   go!")
        self.log(f"take-start mimics={plan.mimics} frames={plan.frames} fps={plan.fps:g} take={number}")
        pub = self._play(plan, sink)
        self.log(f"take-end mimics={plan.mimics}")
        if not sink:
            self.say("   no skeleton frames arrived during the take")
            return None
        counts: dict[int, int] = {}
        for _, fr in sink:
            counts[fr.performer] = counts.get(fr.performer, 0) + 1
        who = max(counts, key=lambda p: counts[p])
        rows = [(ts, fr) for ts, fr in sink if fr.performer == who]
        ts = np.array([r[0] for r in rows], dtype=np.int64)
        t = to_clip_time(ts, pub, plan.fps, self.speed)
        order = np.argsort(t, kind="stable")
        pos = np.array([r[1].pos for r in rows]).reshape(-1, NUM_JOINTS, 3)[order]
        conf = np.array([r[1].conf for r in rows])[order]
        lost = np.array([bool(r[1].flags & f.SKEL_LOST) for r in rows])[order]
        conf[lost] = 0.0
        samples = Samples(t[order], pos, conf, who)
        rp, rc = resample_onto_clip(samples, plan.frames, plan.fps,
                                    lag_s=float(self.args.lag) * self.speed,
                                    max_gap_s=MAX_GAP_S * self.speed)
        coverage = float(np.mean(rc[:, INDEX["torso"]] > 0))
        keep_raw = np.flatnonzero(samples.t >= 0.0)
        # The raw stream has real timing: a frame count that happens to equal the clip's (a
        # multiple of a cycle's) would make fit take it for frame-aligned, so one frame goes.
        m = plan.cycle_frames or plan.frames
        n = keep_raw.size
        if plan.mimics in ("rest", "none"):
            pass
        elif n > 1 and (n % m == 0 if plan.cycle_frames else n == m):
            keep_raw = keep_raw[:-1]
        raw = Samples(samples.t[keep_raw], samples.pos[keep_raw], samples.conf[keep_raw], who)
        self.say(f"   recorded {len(rows)} skeleton frames; {coverage:.0%} of the {plan.frames} clip "
                 "frames observed")
        return Recorded(plan, rp, rc, raw, who, coverage, int(pub[0]))

    def replay(self, rec: Recorded) -> None:
        self.say("   replaying the take beside the clip")
        self.log(f"replay-start mimics={rec.plan.mimics}")
        self._play(rec.plan, None, replay=rec)
        self.log(f"replay-end mimics={rec.plan.mimics}")


# -- writing a kept take -----------------------------------------------------------------------


def write_take(path: Path, rec: Recorded, creature: Creature, dof_set: str, speed: float,
               lag_s: float) -> None:
    """The take recording (module docstring), written to a temporary name and moved."""
    plan = rec.plan
    meta = {"design_take": plan.mimics, "creature": creature.name, "clip_frames": str(plan.frames),
            "repetitions": str(plan.repetitions), "fps": f"{plan.fps:g}", "speed": f"{speed:g}",
            "lag_s": f"{lag_s:g}", "coverage": f"{rec.coverage:.4f}", "source": SERVICE,
            "clip_start_monotonic_ns": str(rec.clip_start_ns)}
    if plan.dofs is not None:
        meta["dofs"] = ",".join(plan.dofs)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    raw_topic = f"{RAW_PREFIX}/capture.skeleton"
    try:
        with RecordingWriter(tmp, meta) as w:
            skel: list[tuple[int, bytes]] = []
            for k in range(plan.frames):
                t = round(k * 1e9 / plan.fps)
                skel.append((t, encode(f.Skeleton(
                    seq=k, t_ns=t, src_t_ns=t, performer=rec.performer, source=f"{SERVICE}:{plan.mimics}",
                    pos=rec.positions[k].reshape(-1).tolist(), conf=rec.conf[k].tolist()))))
            poses = [(round(k * 1e9 / plan.fps), encode(f.CreaturePose(
                seq=k, t_ns=round(k * 1e9 / plan.fps), src_t_ns=round(k * 1e9 / plan.fps),
                dof_set=dof_set, values=plan.values[k].tolist()))) for k in range(plan.frames)]
            raw = [(max(0, round(float(rec.raw.t[i]) * 1e9)), encode(f.Skeleton(
                seq=i, t_ns=max(0, round(float(rec.raw.t[i]) * 1e9)),
                src_t_ns=max(0, round(float(rec.raw.t[i]) * 1e9)), performer=rec.performer,
                source=f"{SERVICE}:raw", pos=rec.raw.pos[i].reshape(-1).tolist(),
                conf=rec.raw.conf[i].tolist()))) for i in range(rec.raw.t.size)]
            # Time order across topics, as a recorder would write them.
            merged = sorted([(t, 0, "capture.skeleton", p, n) for n, (t, p) in enumerate(skel)]
                            + [(t, 1, "creature.pose", p, n) for n, (t, p) in enumerate(poses)]
                            + [(t, 2, raw_topic, p, n) for n, (t, p) in enumerate(raw)])
            for t, _, topic, payload, n in merged:
                w.write(topic, payload, t, sequence=n)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _free_name(folder: Path, stem: str, claimed: set[str]) -> str:
    name, n = f"{stem}.mcap", 1
    while name not in claimed and (folder / name).exists():
        n += 1
        name = f"{stem}-{n}.mcap"
    return name


def keep_take(design: Path, creature: Creature, creature_ref: str, rec: Recorded, *,
              align: str, speed: float, lag_s: float) -> Path:
    """Write the take file and put its entry into the DESIGN.toml; returns the take file."""
    folder = design.parent
    text = design.read_text(encoding="utf-8") if design.is_file() else (
        f"# Design session (puppet design record); format: docs/design-toml.md\n"
        f"creature = {json.dumps(creature_ref)}\n")
    try:
        old = tomllib.loads(text).get("take", [])
    except tomllib.TOMLDecodeError as exc:
        raise DesignFileError(f"{design}: not valid TOML ({exc})") from None
    claimed = {str(t.get("file")) for t in old if isinstance(t, dict) and supersedes(creature, rec.plan, t)}
    name = _free_name(folder, rec.plan.stem, claimed)
    stamp = time.strftime("%Y-%m-%d %H:%M:%S")
    note = (f"recorded {stamp} by puppet design record: {rec.plan.frames} frames at "
            f"{rec.plan.fps:g} fps, {rec.coverage:.0%} observed"
            + (", aligned by fit (DTW)" if align == "dtw" else ", frame-aligned with the clip"))
    entry = take_entry(rec.plan, name, f"{RAW_PREFIX}/capture.skeleton" if align == "dtw" else None, note)
    new_text, _ = edit_design(text, creature, rec.plan, entry, str(design))
    write_take(folder / name, rec, creature, dof_set_id(creature), speed, lag_s)
    tmp = design.with_name(f".{design.name}.{os.getpid()}.tmp")
    tmp.write_text(new_text, encoding="utf-8")
    os.replace(tmp, design)
    return folder / name


# -- command -----------------------------------------------------------------------------------


def _creature_for(design: Path, name: str | None) -> tuple[Creature, str]:
    """The session's creature (from ``--creature`` or the existing file) and its reference."""
    ref: str | None = None
    sidecar = None
    if design.is_file():
        try:
            doc = tomllib.loads(design.read_text(encoding="utf-8"))
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise SessionError(f"{design}: not valid TOML ({exc})") from None
        ref = doc.get("creature")
        sidecar = doc.get("sidecar")
        if name is not None and ref is not None and name != ref:
            raise SessionError(f"{design} is for creature {ref!r}, not {name!r}")
    ref = ref or name
    if not ref:
        raise SessionError(f"{design} does not exist yet: pass --creature NAME to create it")
    from puppetry.design.spec import DesignSpecError, load_design_creature

    try:
        return load_design_creature(str(design), design.parent, ref, sidecar), ref
    except DesignSpecError as exc:
        raise SessionError(str(exc)) from None


def cmd_record(args: argparse.Namespace, out: IO[str] | None = None) -> int:
    """``puppet design record``: run a design session (module docstring)."""
    from services.cli.stack import NoStack, find_stack

    out = out or sys.stdout
    design = Path(args.design)
    session: Session | None = None
    try:
        if not (math.isfinite(args.speed) and args.speed > 0):
            raise SessionError("--speed must be > 0")
        if args.countdown < 0:
            raise SessionError("--countdown must be >= 0")
        if not design.parent.is_dir():
            raise SessionError(f"folder {design.parent} does not exist")
        creature, ref = _creature_for(design, args.creature)
        plans = plan_takes(creature, args.takes, args.repetitions)
        answers = Answers(args.script, out)
        session = Session(args, creature, find_stack(args.run), out)
        total = sum(p.duration_s for p in plans) / args.speed
        print(f"design session: {creature.name}, {len(plans)} takes ({total:.0f} s of clips), "
              f"poses on {session.pose_topic} (dof_set {session.dof_set}), recording {session.skel_topic}",
              file=out, flush=True)
        session.wait_ready()
        kept: list[str] = []
        i = 0
        quit_ = False
        while i < len(plans) and not quit_:
            plan = plans[i]
            rec = session.record(plan, f"{i + 1}/{len(plans)}")
            while True:
                prompt = ("   [k]eep, [r]edo, re[p]lay, [d]elete, [q]uit? " if rec is not None
                          else "   nothing recorded: [r]edo, [d]elete, [q]uit? ")
                ans = answers.ask(prompt)
                if rec is None and ans in ("keep", "replay"):
                    print("   nothing to keep or replay", file=out, flush=True)
                    continue
                if ans == "replay":
                    assert rec is not None
                    session.replay(rec)
                    continue
                break
            if ans == "keep":
                assert rec is not None
                path = keep_take(design, creature, ref, rec, align=args.align, speed=args.speed,
                                 lag_s=args.lag)
                kept.append(f"{plan.mimics} -> {path.name}")
                print(f"   kept: {path}", file=out, flush=True)
                i += 1
            elif ans == "redo":
                continue
            elif ans == "delete":
                print("   deleted", file=out, flush=True)
                i += 1
            else:
                quit_ = True
        print(f"\nsession over: {len(kept)} take(s) kept" + "".join(f"\n   {k}" for k in kept),
              file=out, flush=True)
        _report_ready(design, out)
    except (SessionError, NoStack, OSError, ValueError) as exc:
        print(f"puppet design: error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    finally:
        if session is not None:
            session.close()
    return 0


def _report_ready(design: Path, out: IO[str]) -> None:
    from puppetry.design.spec import DesignSpecError, load_design

    if not design.is_file():
        print(f"{design} was not written (no take kept)", file=out, flush=True)
        return
    try:
        load_design(design)
    except DesignSpecError as exc:
        print(f"{design} is not complete yet: {exc}", file=out, flush=True)
        return
    from services.cli.hints import puppet_command

    print(f"{design} is ready: {puppet_command()} design fit {design} -o profile.puppet", file=out, flush=True)


def register_record(sub: Any) -> None:
    """Add ``puppet design record`` to the ``puppet design`` subparsers."""
    r = sub.add_parser("record", help="record the design takes with a running capture stack",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    r.add_argument("design", help="DESIGN.toml to create or extend (takes are written beside it)")
    r.add_argument("--creature", default=None, help="creature (needed when DESIGN.toml is new)")
    r.add_argument("--run", default=None, help="stack name (default: the only running one)")
    r.add_argument("--namespace", default="", help="pipeline namespace of the topics")
    r.add_argument("--takes", default=None,
                   help="comma-separated takes: rest[:S], rom, rom:each, rom:DOF+DOF, cycle:NAME[:N], "
                        "none:S (default: rest, rom and every cycle)")
    r.add_argument("--repetitions", type=int, default=REPETITIONS, help="cycle repetitions (default 4)")
    r.add_argument("--countdown", type=int, default=3, help="seconds of countdown before each take")
    r.add_argument("--script", default=None, help="read the answers from this file, one per line")
    r.add_argument("--align", choices=("frames", "dtw"), default="frames",
                   help="frames: resample the take onto the clip frames (default); dtw: let fit warp "
                        "the real-timing stream")
    r.add_argument("--lag", type=float, default=0.0, metavar="S",
                   help="designer's delay behind the shown clip, seconds (frames alignment)")
    r.add_argument("--speed", type=float, default=1.0, help="play the clips this many times faster")
    r.add_argument("--performer-id", type=int, default=-1, help="tracker user id (-1: any)")
    r.add_argument("--subscribers", type=int, default=1,
                   help="wait for this many creature.pose subscribers (the stage) before starting")
    r.add_argument("--wait", type=float, default=5.0, help="seconds to wait for them")
    r.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for skeleton frames")
    r.set_defaults(func=cmd_record)


__all__ = ["Answers", "Recorded", "Samples", "Session", "SessionError", "TakePlan", "cmd_record",
           "dof_set_id", "edit_design", "keep_take", "plan_takes", "register_record",
           "resample_onto_clip", "supersedes", "take_entry", "to_clip_time", "write_take"]
