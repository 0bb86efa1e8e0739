"""A design session's domain logic (paper section 4.1): take planning, clip-time resampling, the
take recording and DESIGN.toml editing, for ``puppet design record``
(:mod:`services.cli.design_record`, which runs the session on the bus and talks to the designer).

Pure: no sockets and no clock. What needs a time gets it as an argument (the skeleton arrival
and pose publish times, the date in a take's note). The decisions (why a take is resampled onto
the clip's frames, what its recording holds, how the DESIGN.toml text is edited) are written in
:mod:`services.cli.design_record`'s docstring, the user's description of the session.
"""

from __future__ import annotations

import json
import math
import os
import re
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from protocol import frames as f
from protocol.codec import encode
from protocol.recording import RecordingWriter
from puppetry.human import INDEX, NUM_JOINTS
from puppetry.rig.model import Creature
from puppetry.rig.rom import dof_groups

#: The ``source`` of a take recording's frames and metadata (the session's service name).
SOURCE = "design-record"
#: Default seconds of the rest take (standing still at the start of a session).
REST_S = 2.0
#: Default repetitions of a cycle take.
REPETITIONS = 4
#: A joint sample farther than this (wall seconds, times the speed in clip time) from a clip
#: frame does not count for it: that frame's joint gets confidence 0.
MAX_GAP_S = 0.25
RAW_PREFIX = "raw"


class SessionError(Exception):
    """A design session that cannot go on; the message says why and what to do."""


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
    """The session's takes from a ``--takes`` string (:mod:`services.cli.design_record`).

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


def _parsed_takes(text: str, where: str) -> tuple[dict[str, Any], list[dict[str, Any]], list[str],
                                                 list[tuple[int, int]]]:
    """The document, its takes, its lines and each take's line span; :class:`DesignFileError`
    when the takes are not plain ``[[take]]`` tables (the edit could not be placed)."""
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
            "as its own [[take]] table so the file can be edited")
    return doc, takes, lines, spans


def _check_edit(result: str, doc: dict[str, Any], expected: list[dict[str, Any]], where: str) -> None:
    """Refuse an edit that changed anything but the takes (read back, compared)."""
    check = tomllib.loads(result)
    if check.get("take", []) != expected or {k: v for k, v in check.items() if k != "take"} != {
        k: v for k, v in doc.items() if k != "take"
    }:
        raise DesignFileError(f"{where}: editing the takes would change other content; "
                              "edit the file by hand")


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
    if plan.mimics == "none" or old.get("performer") is not None:  # a performer's enrolment stays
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
    """``text`` with ``entry`` put in (as :mod:`services.cli.design_record` says), and the
    entries it replaced.

    Raises :class:`DesignFileError` when the file's takes are not plain ``[[take]]`` tables or
    the edit would change anything but the takes.
    """
    doc, takes, lines, spans = _parsed_takes(text, where)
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
    _check_edit(result, doc, expected, where)
    return result, [takes[i] for i in hit]


def enrol_design(text: str, performer: str, entries: Sequence[dict[str, Any]],
                 where: str = "DESIGN.toml") -> tuple[str, int]:
    """``text`` with the performer's enrolment ``entries`` (``[[take]]`` tables with
    ``performer = performer``) in place of the ones it had, and how many it replaced.

    Raises :class:`DesignFileError` as :func:`edit_design` does.
    """
    doc, takes, lines, spans = _parsed_takes(text, where)
    hit = {i for i, t in enumerate(takes) if t.get("performer") == performer}
    out: list[str] = []
    cur = 0
    for i, (a, b) in enumerate(spans):
        if i in hit:
            out.extend(lines[cur:a])
            cur = b
            while cur < len(lines) and not lines[cur].strip():  # its following blank lines too
                cur += 1
    out.extend(lines[cur:])
    while out and not out[-1].strip():
        out.pop()
    new = [{**e, "performer": performer} for e in entries]
    body = "".join(out) + "".join("\n" + _entry_text(e) for e in new)
    expected = [t for i, t in enumerate(takes) if i not in hit] + [
        {k: v for k, v in e.items() if not k.startswith("_")} for e in new]
    _check_edit(body, doc, expected, where)
    return body, len(hit)


# -- a recorded take ------------------------------------------------------------------------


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
    received: int = 0  # the kept performer's skeleton frames received during the take


def recorded_take(plan: TakePlan, sink: Sequence[tuple[int, f.Skeleton]], pub_ns: np.ndarray,
                  speed: float, lag_s: float) -> Recorded:
    """One take from the skeleton frames received while it played.

    ``sink`` holds (time, frame): the frame's capture time in the wall clock of ``pub_ns``, the
    clip frames' publish times. The performer seen most is kept; the take is resampled onto the
    clip frames (``lag_s`` wall seconds later, gaps of :data:`MAX_GAP_S` scaled by ``speed``) and
    the raw stream kept from the clip start (see :class:`Recorded`).
    """
    if not sink:
        raise ValueError("no skeleton samples")
    counts: dict[int, int] = {}
    for _, fr in sink:
        counts[fr.performer] = counts.get(fr.performer, 0) + 1
    who = max(counts, key=lambda p: counts[p])
    rows = [(ts, fr) for ts, fr in sink if fr.performer == who]
    ts = np.array([r[0] for r in rows], dtype=np.int64)
    t = to_clip_time(ts, pub_ns, plan.fps, speed)
    order = np.argsort(t, kind="stable")
    pos = np.array([r[1].pos for r in rows]).reshape(-1, NUM_JOINTS, 3)[order]
    conf = np.array([r[1].conf for r in rows])[order]
    lost = np.array([bool(r[1].flags & f.SKEL_LOST) for r in rows])[order]
    conf[lost] = 0.0
    samples = Samples(t[order], pos, conf, who)
    rp, rc = resample_onto_clip(samples, plan.frames, plan.fps, lag_s=lag_s * speed,
                                max_gap_s=MAX_GAP_S * speed)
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
    return Recorded(plan, rp, rc, raw, who, coverage, int(pub_ns[0]), len(rows))


# -- writing a kept take -----------------------------------------------------------------------


def write_take(path: Path, rec: Recorded, creature: Creature, dof_set: str, speed: float,
               lag_s: float) -> None:
    """The take recording (:mod:`services.cli.design_record`), written to a temporary name and
    moved; ``dof_set`` names the creature's DOF set on its ``creature.pose`` frames."""
    plan = rec.plan
    meta = {"design_take": plan.mimics, "creature": creature.name, "clip_frames": str(plan.frames),
            "repetitions": str(plan.repetitions), "fps": f"{plan.fps:g}", "speed": f"{speed:g}",
            "lag_s": f"{lag_s:g}", "coverage": f"{rec.coverage:.4f}", "source": SOURCE,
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
                    seq=k, t_ns=t, src_t_ns=t, performer=rec.performer, source=f"{SOURCE}:{plan.mimics}",
                    pos=rec.positions[k].reshape(-1).tolist(), conf=rec.conf[k].tolist()))))
            poses = [(round(k * 1e9 / plan.fps), encode(f.CreaturePose(
                seq=k, t_ns=round(k * 1e9 / plan.fps), src_t_ns=round(k * 1e9 / plan.fps),
                dof_set=dof_set, values=plan.values[k].tolist()))) for k in range(plan.frames)]
            raw = [(max(0, round(float(rec.raw.t[i]) * 1e9)), encode(f.Skeleton(
                seq=i, t_ns=max(0, round(float(rec.raw.t[i]) * 1e9)),
                src_t_ns=max(0, round(float(rec.raw.t[i]) * 1e9)), performer=rec.performer,
                source=f"{SOURCE}:raw", pos=rec.raw.pos[i].reshape(-1).tolist(),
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
              align: str, speed: float, lag_s: float, dof_set: str, recorded_at: str) -> Path:
    """Write the take file and put its entry into the DESIGN.toml; returns the take file.

    ``recorded_at`` (the local date and time) goes into the entry's comment; ``dof_set`` onto
    the take's poses.
    """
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
    note = (f"recorded {recorded_at} by puppet design record: {rec.plan.frames} frames at "
            f"{rec.plan.fps:g} fps, {rec.coverage:.0%} observed"
            + (", aligned by fit (DTW)" if align == "dtw" else ", frame-aligned with the clip"))
    entry = take_entry(rec.plan, name, f"{RAW_PREFIX}/capture.skeleton" if align == "dtw" else None, note)
    new_text, _ = edit_design(text, creature, rec.plan, entry, str(design))
    write_take(folder / name, rec, creature, dof_set, speed, lag_s)
    tmp = design.with_name(f".{design.name}.{os.getpid()}.tmp")
    tmp.write_text(new_text, encoding="utf-8")
    os.replace(tmp, design)
    return folder / name



# -- the session's creature ---------------------------------------------------------------


def design_creature(design: Path, name: str | None) -> tuple[Creature, str]:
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


__all__ = ["MAX_GAP_S", "RAW_PREFIX", "REPETITIONS", "REST_S", "SOURCE", "DesignFileError", "Recorded",
           "Samples", "SessionError", "TakePlan", "design_creature", "edit_design", "keep_take",
           "plan_takes", "recorded_take", "resample_onto_clip", "supersedes", "take_entry",
           "to_clip_time", "write_take"]
