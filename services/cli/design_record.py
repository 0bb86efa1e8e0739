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

The planning, resampling, take file and DESIGN.toml editing are
:mod:`puppetry.design.session` (pure); this module runs the session on the bus and talks to
the designer.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np

from protocol import frames as f
from protocol.topics import with_namespace
from puppetry.design.session import (
    REPETITIONS,
    SOURCE,
    Recorded,
    SessionError,
    TakePlan,
    design_creature,
    keep_take,
    plan_takes,
    recorded_take,
)
from puppetry.rig import dofs
from puppetry.rig.model import Creature

EXIT_ERROR = 2
SERVICE = SOURCE
#: Wall seconds the recording goes on after the clip's last frame (the last frames' skeletons
#: arrive a little later; the raw stream keeps them for DTW).
TAIL_S = 0.5
#: A skeleton's ``src_t_ns`` is trusted as its capture time when it lies this close before its
#: arrival; else (another machine's clock, an unrestamped replay) the arrival time is used.
SRC_TRUST_NS = 2_000_000_000
RAW_PREFIX = "raw"
ANSWERS = {"k": "keep", "keep": "keep", "r": "redo", "redo": "redo", "p": "replay",
           "replay": "replay", "d": "delete", "delete": "delete", "q": "quit", "quit": "quit"}


def dof_set_id(creature: Creature) -> str:
    """The pose DOF-set id for a creature without a profile (as :attr:`Profile.dof_set`)."""
    return dofs.dof_set_id(creature.name, creature.dof_names)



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


class Session:
    """A design session on a running stack's bus (see the module docstring)."""

    def __init__(self, args: argparse.Namespace, creature: Creature, run_dir: Path,
                 out: IO[str] = sys.stdout) -> None:
        from services.cli.stack import tool_name
        from services.runtime.submaster import SubMaster

        self.args = args
        self.creature = creature
        self.out = out
        self.speed = float(args.speed)
        self.dof_set = dof_set_id(creature)
        self.skel_topic = with_namespace(args.namespace, "capture.skeleton")
        self.pose_topic = with_namespace(args.namespace, "creature.pose")
        # Peers are read again every 0.5 s: a capture started or restarted.
        self.sm = SubMaster(tool_name("design-record"), run_dir, [self.skel_topic], publish=True,
                            recv_hwm=10_000, refresh_s=0.5)
        self.bus = self.sm.bus  # poses and log lines go out on it
        self.pose_seq = 0
        self.skel_seq = 0
        self.log_seq = 0

    def close(self) -> None:
        self.sm.close()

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
        for got in self.sm.collect(until_ns):
            fr, rx = got.frame, got.rx_ns
            if not isinstance(fr, f.Skeleton):
                continue
            if self.args.performer_id >= 0 and fr.performer != self.args.performer_id:
                continue
            if sink is not None:
                ts = fr.src_t_ns if 0 <= rx - fr.src_t_ns <= SRC_TRUST_NS else rx
                sink.append((ts, fr))

    def _drain(self) -> None:
        self.sm.drain()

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
        rec = recorded_take(plan, sink, pub, self.speed, float(self.args.lag))
        self.say(f"   recorded {rec.received} skeleton frames; {rec.coverage:.0%} of the {plan.frames} "
                 "clip frames observed")
        return rec

    def replay(self, rec: Recorded) -> None:
        self.say("   replaying the take beside the clip")
        self.log(f"replay-start mimics={rec.plan.mimics}")
        self._play(rec.plan, None, replay=rec)
        self.log(f"replay-end mimics={rec.plan.mimics}")


# -- command -----------------------------------------------------------------------------------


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
        creature, ref = design_creature(design, args.creature)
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
                                 lag_s=args.lag, dof_set=session.dof_set,
                                 recorded_at=time.strftime("%Y-%m-%d %H:%M:%S"))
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


__all__ = ["Answers", "Session", "cmd_record", "dof_set_id", "register_record"]
