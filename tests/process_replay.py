"""Process replay of the puppetry services (as openpilot's process_replay does for its daemons).

A recorded input stream (``capture.skeleton``) is driven through each service's pure core, in
order and in lockstep (one input frame at a time, no sockets, no clocks): first the capture
core, as the demo replays a take through the capture service (``source = "replay"``, the one
place a frame is conditioned, issue 15), then mapping, classify and blend, and the outputs are
compared with reference recordings stored in ``tests/data/puppetry/``. A change that alters what
a service computes therefore shows up as a test failure naming the first differing frame, topic
and field; a change that is meant to alter it is accepted by regenerating the references
explicitly:

    .venv/bin/python tests/process_replay.py --update-refs        # references only
    .venv/bin/python tests/process_replay.py --regenerate-inputs  # profile + input, then refs

Normal test runs never write these files.

Fixtures (``tests/data/puppetry/``):

- ``mammoth.puppet``: ``puppet design example mammoth --seed 0`` then ``puppet design fit``;
- ``input.mcap``: that example's naive-user take (body "slim", 31 s at 30 Hz: rest, walk, free
  motion, ear flap, trunk swing, with sensor noise and dropped joints), ``capture.skeleton``;
  ``input.labels.csv`` its labels;
- ``ref-mapping.mcap`` (``mapping.direct``), ``ref-classify.mcap`` (``classify.coupled`` and
  ``classify.state``), ``ref-blend.mcap`` (``creature.pose``).

Lockstep conventions (decided here, used by the references): the capture core runs with
``now_ns`` = the input frame's ``t_ns`` (:func:`condition`); every output frame gets the
``t_ns`` of the input frame it derives from (the services would stamp their publish time), and
the blend core runs with ``now_ns`` = that input ``t_ns``, receiving the direct pose first and
then the coupled one, so every frame joins at once and none is partial.
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:  # runnable as a script from any directory
    sys.path.insert(0, str(REPO))

from protocol import frames as f
from protocol.recording import RecordingReader, write_frames

DATA = REPO / "tests" / "data" / "puppetry"
PROFILE = DATA / "mammoth.puppet"
INPUT = DATA / "input.mcap"
LABELS = DATA / "input.labels.csv"
SEED = 0
CREATURE = "mammoth"

#: Reference file -> the topics it holds.
REFS: dict[str, tuple[str, ...]] = {
    "ref-mapping.mcap": ("mapping.direct",),
    "ref-classify.mcap": ("classify.coupled", "classify.state"),
    "ref-blend.mcap": ("creature.pose",),
}
OUTPUT_TOPICS: tuple[str, ...] = tuple(t for ts in REFS.values() for t in ts)

#: Absolute tolerance on every float (values, weights, queue fills).
TOL = 1e-9


# -- running the cores ------------------------------------------------------------------------


def load_input(path: Path = INPUT) -> list[f.Skeleton]:
    """The input recording's skeleton frames, in log-time order."""
    with RecordingReader(path) as reader:
        return [fr for _, _, fr in reader.frames(["capture.skeleton"])]  # type: ignore[misc]


def condition(frames: Iterable[f.Skeleton]) -> list[f.Skeleton]:
    """Lockstep: what the capture service publishes for a replayed take (``source = "replay"``,
    its default config), with ``now_ns`` = each input frame's ``t_ns``."""
    from hw.sources.replay import raw_from_frame
    from services.capture.node import CaptureConfig, CaptureCore

    core = CaptureCore(CaptureConfig(source="replay"))
    out: list[f.Skeleton] = []
    for sk in frames:
        for _topic, fr in core.step(sk.t_ns, [raw_from_frame(sk, sk.t_ns, "replay")]):
            assert isinstance(fr, f.Skeleton)
            out.append(fr)
    return out


def make_cores(profile: Path = PROFILE) -> tuple[Any, Any, Any]:
    """Fresh (mapping, classify, blend) cores for ``profile`` with their default configs (the
    auto-calibration off)."""
    from puppetry.profile import load_profile
    from services.blend.node import BlendConfig, BlendCore
    from services.classify.node import ClassifyConfig, ClassifyCore
    from services.mapping.node import MappingConfig, MappingCore

    prof = load_profile(profile)
    # The references pin the rest-pose auto-calibration off (a service default since issue 16):
    # they check what the cores compute per frame; tests/test_demo_cycles.py tests the calibration.
    mapping = MappingCore(MappingConfig(profile=str(profile), auto_calibrate=False))
    classify = ClassifyCore(ClassifyConfig(profile=str(profile), auto_calibrate=False))
    blend = BlendCore(prof.dof_set, prof.dof_lower, prof.dof_upper, BlendConfig(profile=str(profile)))
    return mapping, classify, blend


def run_mapping(frames: Iterable[f.Skeleton], profile: Path = PROFILE) -> list[f.DirectPose]:
    """Lockstep: ``mapping.direct`` for each input frame."""
    core = make_cores(profile)[0]
    out = []
    for sk in frames:
        d = core.step(sk)
        if d is not None:
            d.t_ns = sk.t_ns
            out.append(d)
    return out


def run_classify(
    frames: Iterable[f.Skeleton], profile: Path = PROFILE
) -> tuple[list[f.CoupledPose], list[f.ClassifierState]]:
    """Lockstep: ``classify.coupled`` and ``classify.state`` for each input frame."""
    core = make_cores(profile)[1]
    coupled, states = [], []
    for sk in frames:
        r = core.step(sk)
        if r is not None:
            r[0].t_ns = r[1].t_ns = sk.t_ns
            coupled.append(r[0])
            states.append(r[1])
    return coupled, states


def run_blend(
    direct: Sequence[f.DirectPose], coupled: Sequence[f.CoupledPose], profile: Path = PROFILE
) -> list[f.CreaturePose]:
    """Lockstep: ``creature.pose`` from matching direct and coupled streams (joined by seq)."""
    core = make_cores(profile)[2]
    by_seq = {c.seq: c for c in coupled}
    out: list[f.CreaturePose] = []
    for d in direct:
        now = d.t_ns
        got = core.add_direct(d, now)
        c = by_seq.get(d.seq)
        if c is not None:
            got += core.add_coupled(c, now)
        got += core.flush(now + core.timeout_ns)  # a frame without a partner leaves now
        for p in got:
            p.t_ns = now
        out += got
    return out


def run_all(frames: Sequence[f.Skeleton], profile: Path = PROFILE) -> dict[str, list[Any]]:
    """Every service's outputs for ``frames``, by topic."""
    direct = run_mapping(frames, profile)
    coupled, states = run_classify(frames, profile)
    return {
        "mapping.direct": direct,
        "classify.coupled": coupled,
        "classify.state": states,
        "creature.pose": run_blend(direct, coupled, profile),
    }


# -- comparing --------------------------------------------------------------------------------


@dataclass
class Mismatch:
    """The first difference between two frame streams of one topic."""

    topic: str
    index: int
    seq: int
    field: str
    expected: Any
    got: Any
    total: int  # frames that differ in all

    def __str__(self) -> str:
        return (
            f"{self.topic}: frame {self.index} (seq {self.seq}) differs in {self.field}: "
            f"expected {self.expected!r}, got {self.got!r}; {self.total} differing frame(s) in all"
        )


def _field_diff(name: str, a: Any, b: Any, tol: float) -> tuple[str, Any, Any] | None:
    """The first differing element of one field, or None; floats within ``tol``."""
    if isinstance(a, float) or isinstance(b, float):
        if not (math.isfinite(a) and math.isfinite(b)) or abs(a - b) > tol:
            return name, a, b
        return None
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return f"{name} (length)", len(a), len(b)
        for i, (x, y) in enumerate(zip(a, b)):
            d = _field_diff(f"{name}[{i}]", x, y, tol)
            if d is not None:
                return d
        return None
    return None if a == b else (name, a, b)


def frame_diff(a: f.Frame, b: f.Frame, tol: float = TOL, skip: Iterable[str] = ()) -> tuple[str, Any, Any] | None:
    """The first differing field of two frames (type, then fields in declaration order)."""
    if type(a) is not type(b):
        return "type", type(a).__name__, type(b).__name__
    skipped = set(skip)
    for name in a.__struct_fields__:
        if name in skipped:
            continue
        d = _field_diff(name, getattr(a, name), getattr(b, name), tol)
        if d is not None:
            return d
    return None


def compare_streams(
    topic: str,
    expected: Sequence[f.Frame],
    got: Sequence[f.Frame],
    tol: float = TOL,
    skip: Iterable[str] = (),
) -> Mismatch | None:
    """The first mismatch between two streams of ``topic`` (frame counts included), or None."""
    skip = tuple(skip)
    first: Mismatch | None = None
    total = 0
    for i, (e, g) in enumerate(zip(expected, got)):
        d = frame_diff(e, g, tol, skip)
        if d is not None:
            total += 1
            if first is None:
                first = Mismatch(topic, i, e.seq, d[0], d[1], d[2], 0)
    if len(expected) != len(got):
        total += abs(len(expected) - len(got))
        if first is None:
            n = min(len(expected), len(got))
            seq = expected[n].seq if n < len(expected) else got[n].seq
            first = Mismatch(topic, n, seq, "frame count", len(expected), len(got), 0)
    if first is not None:
        first.total = total
    return first


def load_refs(data: Path = DATA) -> dict[str, list[Any]]:
    """The stored reference outputs, by topic."""
    out: dict[str, list[Any]] = {t: [] for t in OUTPUT_TOPICS}
    for fname, topics in REFS.items():
        with RecordingReader(data / fname) as reader:
            for topic, _, fr in reader.frames(list(topics)):
                out[topic].append(fr)
    return out


# -- regenerating -----------------------------------------------------------------------------


def write_refs(outputs: dict[str, list[Any]], data: Path = DATA) -> list[Path]:
    """Write the reference recordings from ``outputs`` (log time = the frame's ``t_ns``)."""
    paths = []
    for fname, topics in REFS.items():
        pairs = sorted(
            ((t, fr) for t in topics for fr in outputs[t]), key=lambda p: (p[1].t_ns, topics.index(p[0]))
        )
        path = data / fname
        write_frames(path, pairs, {"source": "tests/process_replay.py", "input": INPUT.name,
                                   "profile": PROFILE.name})
        paths.append(path)
    return paths


def regenerate_inputs(data: Path = DATA) -> None:
    """Rebuild the profile and the input with the documented ``puppet design`` commands."""
    puppet = [sys.executable, "-c", "import sys, services.cli.main as m; sys.exit(m.main())"]
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    tmp = Path(tempfile.mkdtemp(prefix="pr-example-"))
    try:
        subprocess.run([*puppet, "design", "example", CREATURE, "-o", str(tmp), "--seed", str(SEED)],
                       check=True, cwd=REPO, env=env)
        subprocess.run([*puppet, "design", "fit", str(tmp / "DESIGN.toml"), "-o",
                        str(tmp / "profile.puppet"), "-q"], check=True, cwd=REPO, env=env)
        data.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(tmp / "profile.puppet", data / PROFILE.name)
        shutil.copyfile(tmp / "test-user.mcap", data / INPUT.name)
        shutil.copyfile(tmp / "test-user.labels.csv", data / LABELS.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    """Regenerate fixtures (explicit flags only), or just check the stored references."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--update-refs", action="store_true", help="rewrite the reference outputs")
    ap.add_argument("--regenerate-inputs", action="store_true",
                    help="rebuild the profile and input recording first (implies --update-refs)")
    args = ap.parse_args(argv)
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    if args.regenerate_inputs:
        regenerate_inputs()
    frames = condition(load_input())
    outputs = run_all(frames)
    if args.update_refs or args.regenerate_inputs:
        for p in write_refs(outputs):
            print(f"wrote {p.relative_to(REPO)} ({p.stat().st_size / 1024:.0f} KiB)")
        return 0
    refs = load_refs()
    bad = [m for t in OUTPUT_TOPICS if (m := compare_streams(t, refs[t], outputs[t])) is not None]
    for m in bad:
        print(m)
    print("references match" if not bad else f"{len(bad)} topic(s) differ (--update-refs to accept)")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
