"""A recorded take as arrays, the creature it drives, and its sampling onto a frame clock.

:func:`read_take` pulls the three topics the renderer and the exporter use out of a recording
(``creature.pose``, ``capture.skeleton``, ``classify.state``); :func:`resolve_rig` finds the
creature those poses belong to and checks that the recorded DOF order is the creature's (or a
profile's, mapped onto the creature by name); :func:`frame_times` and :func:`latest_index` put
everything on a constant-rate clock.

Decisions:

- Time base: the recorder's log time (when the recorder received a frame), not ``t_ns``: it is
  the one clock every topic shares in a recording, so a video shows the show as it ran.
- Video sampling is sample-and-hold (each video frame shows the newest pose, skeleton and
  classifier state at or before its time), which is what a live stage displays. The glTF export
  interpolates linearly instead (keyframes at a constant rate), see :mod:`tools.render.export`.
- The clock starts at the first ``creature.pose`` and ends at the last one; frames of the other
  topics outside that span are not shown.
- Creature resolution order: ``--profile``, then ``--creature``, then a profile named in the
  recording's launch file (metadata ``launch``: any service's ``config.profile``), then the
  built-in creature named by the poses' ``dof_set`` (``<creature>-<hash of DOF names>``).
"""

from __future__ import annotations

import logging
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from protocol import frames as f
from protocol.recording import RecordingReader
from protocol.topics import split_namespace
from puppetry.creatures import NAMES as CREATURE_NAMES
from puppetry.creatures import load_creature
from puppetry.human import NUM_JOINTS
from puppetry.profile import Profile, ProfileError, load_profile
from puppetry.rig.dofs import dof_set_id
from puppetry.rig.model import Creature

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

POSE_TOPIC = "creature.pose"
SKELETON_TOPIC = "capture.skeleton"
STATE_TOPIC = "classify.state"


class TakeError(ValueError):
    """A recording that cannot be rendered or exported; the message says why and what to do."""


@dataclass
class Take:
    """The render-relevant content of one recording (one namespace, one performer)."""

    path: Path
    metadata: dict[str, str]
    namespace: str
    dof_set: str
    pose_t_ns: IntArray  # (P,) log times, increasing
    pose_values: FloatArray  # (P, N) as recorded (the producing profile's DOF order)
    pose_seq: IntArray  # (P,)
    pose_flags: IntArray  # (P,)
    skel_t_ns: IntArray  # (S,)
    skel_pos: FloatArray  # (S, 15, 3)
    skel_conf: FloatArray  # (S, 15)
    skel_flags: IntArray  # (S,)
    state_t_ns: IntArray  # (C,)
    states: list[f.ClassifierState] = field(default_factory=list)

    @property
    def num_poses(self) -> int:
        return int(self.pose_t_ns.shape[0])

    @property
    def duration_s(self) -> float:
        return float(self.pose_t_ns[-1] - self.pose_t_ns[0]) / 1e9 if self.num_poses else 0.0


def _pick_namespace(topics: set[str], namespace: str | None, path: Path) -> str:
    spaces = sorted({split_namespace(t)[0] for t in topics if split_namespace(t)[1] == POSE_TOPIC})
    if namespace is not None:
        if namespace not in spaces:
            raise TakeError(
                f"{path}: no {POSE_TOPIC!r} frames in namespace {namespace!r}; namespaces with "
                f"poses: {', '.join(repr(s) for s in spaces) or '(none)'}"
            )
        return namespace
    if not spaces:
        raise TakeError(
            f"{path}: the recording holds no {POSE_TOPIC!r} frames (only "
            f"{', '.join(sorted(topics)) or 'nothing'}); record a stack that runs the blend "
            "service, e.g. `puppet launch launch/demo.toml`"
        )
    if len(spaces) > 1:
        raise TakeError(
            f"{path}: {POSE_TOPIC!r} frames in several namespaces "
            f"({', '.join(repr(s) for s in spaces)}); choose one with --namespace"
        )
    return spaces[0]


def _qualified(namespace: str, topic: str) -> str:
    return f"{namespace}/{topic}" if namespace else topic


def read_take(path: str | Path, namespace: str | None = None) -> Take:
    """Read ``path``'s poses, skeletons and classifier states (one namespace; see module doc).

    Skeletons are kept only for the performer of the first pose. Raises :class:`TakeError` if
    there are no poses or the poses switch DOF sets or lengths mid-take.
    """
    path = Path(path)
    with RecordingReader(path) as reader:
        metadata = dict(reader.metadata)
        info = reader.info()
        topics = {t.topic for t in info.topics if t.count}
        ns = _pick_namespace(topics, namespace, path)
        pose_topic = _qualified(ns, POSE_TOPIC)
        skel_topic = _qualified(ns, SKELETON_TOPIC)
        state_topic = _qualified(ns, STATE_TOPIC)
        poses: list[tuple[int, f.CreaturePose]] = []
        skels: list[tuple[int, f.Skeleton]] = []
        states: list[tuple[int, f.ClassifierState]] = []
        for topic, t_ns, frame in reader.frames([pose_topic, skel_topic, state_topic]):
            if topic == pose_topic and isinstance(frame, f.CreaturePose):
                poses.append((t_ns, frame))
            elif topic == skel_topic and isinstance(frame, f.Skeleton):
                skels.append((t_ns, frame))
            elif topic == state_topic and isinstance(frame, f.ClassifierState):
                states.append((t_ns, frame))
    if not poses:
        raise TakeError(f"{path}: no {pose_topic!r} frames could be read")
    dof_set = poses[0][1].dof_set
    n = len(poses[0][1].values)
    for t_ns, p in poses:
        if p.dof_set != dof_set or len(p.values) != n:
            raise TakeError(
                f"{path}: {pose_topic!r} changes DOF set at log time {t_ns} ns "
                f"({dof_set!r} with {n} values -> {p.dof_set!r} with {len(p.values)}); "
                "a take must drive one rig: cut the recording at that point"
            )
    performer = poses[0][1].performer
    skels = [(t, s) for t, s in skels if s.performer == performer]
    return Take(
        path=path,
        metadata=metadata,
        namespace=ns,
        dof_set=dof_set,
        pose_t_ns=np.array([t for t, _ in poses], dtype=np.int64),
        pose_values=np.array([p.values for _, p in poses], dtype=np.float64).reshape(-1, n),
        pose_seq=np.array([p.seq for _, p in poses], dtype=np.int64),
        pose_flags=np.array([p.flags for _, p in poses], dtype=np.int64),
        skel_t_ns=np.array([t for t, _ in skels], dtype=np.int64),
        skel_pos=np.array([s.pos for _, s in skels], dtype=np.float64).reshape(-1, NUM_JOINTS, 3),
        skel_conf=np.array([s.conf for _, s in skels], dtype=np.float64).reshape(-1, NUM_JOINTS),
        skel_flags=np.array([s.flags for _, s in skels], dtype=np.int64),
        state_t_ns=np.array([t for t, _ in states], dtype=np.int64),
        states=[s for _, s in states],
    )


# ---------------------------------------------------------------------------------------------
# Which creature, which DOF order
# ---------------------------------------------------------------------------------------------


@dataclass
class RigBinding:
    """A creature and where each recorded pose value goes in its DOF vector."""

    creature: Creature
    dof_names: list[str]  # the recorded DOF order
    index: IntArray  # (N_recorded,) creature DOF index of each recorded value
    source: str  # how the creature was found, for messages

    def full_values(self, recorded: FloatArray) -> FloatArray:
        """Creature DOF vectors (..., N_creature) from recorded ones; unmapped DOFs at rest."""
        recorded = np.asarray(recorded, dtype=np.float64)
        out = np.broadcast_to(
            self.creature.rest_values(), recorded.shape[:-1] + (self.creature.num_dofs,)
        ).copy()
        out[..., self.index] = recorded
        return out


def launch_profile(metadata: dict[str, str]) -> str | None:
    """The profile path named in a recording's launch file (``launch`` metadata), if any.

    Every service naming a profile must name the same one; a launch with several different
    profiles (several pipelines) is ambiguous and gives None.
    """
    text = metadata.get("launch")
    if not text:
        return None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError:
        return None
    found: set[str] = set()
    services = doc.get("services", {})
    if isinstance(services, dict):
        for svc in services.values():
            cfg = svc.get("config", {}) if isinstance(svc, dict) else {}
            prof = cfg.get("profile") if isinstance(cfg, dict) else None
            if isinstance(prof, str) and prof:
                found.add(prof)
    return found.pop() if len(found) == 1 else None


def _bind_profile(
    profile: Profile, where: str, creature: Creature | None, take: Take
) -> RigBinding:
    if take.dof_set and take.dof_set != profile.dof_set:
        raise TakeError(
            f"{take.path}: the poses carry DOF set {take.dof_set!r} but profile {where} makes "
            f"{profile.dof_set!r}: the take was not performed with this profile; pass the "
            "profile the stack ran with (--profile)"
        )
    if take.pose_values.shape[1] != profile.num_dofs:
        raise TakeError(
            f"{take.path}: the poses have {take.pose_values.shape[1]} values but profile {where} "
            f"has {profile.num_dofs} DOFs ({', '.join(profile.dof_names)})"
        )
    if creature is None:
        try:
            creature = load_creature(profile.creature)
        except KeyError:
            raise TakeError(
                f"profile {where} is for creature {profile.creature!r}, which is not built in "
                f"({', '.join(CREATURE_NAMES)}); pass its .glb (with sidecar) as --creature"
            ) from None
    missing = [n for n in profile.dof_names if n not in creature.dof_names]
    if missing:
        raise TakeError(
            f"profile {where} drives DOFs {', '.join(missing)} that creature "
            f"{creature.name!r} does not have (its DOFs: {', '.join(creature.dof_names)})"
        )
    index = np.array([creature.dof_index(n) for n in profile.dof_names], dtype=np.int64)
    return RigBinding(creature, list(profile.dof_names), index, f"profile {where}")


def _bind_creature(creature: Creature, take: Take, how: str) -> RigBinding:
    expected = dof_set_id(creature.name, creature.dof_names)
    n = take.pose_values.shape[1]
    if take.dof_set and take.dof_set != expected:
        raise TakeError(
            f"{take.path}: the poses carry DOF set {take.dof_set!r}, but creature "
            f"{creature.name!r} with its DOFs in its own order is {expected!r}: the stack ran a "
            "profile with another DOF list or order; pass that profile with --profile"
        )
    if n != creature.num_dofs:
        raise TakeError(
            f"{take.path}: the poses have {n} values but creature {creature.name!r} has "
            f"{creature.num_dofs} DOFs; pass the profile the stack ran with (--profile)"
        )
    if not take.dof_set:
        log.warning("%s: poses carry no dof_set; assuming %s's DOF order", take.path, creature.name)
    index = np.arange(creature.num_dofs, dtype=np.int64)
    return RigBinding(creature, list(creature.dof_names), index, how)


def _load_named_creature(name: str) -> Creature:
    """A built-in creature by name, or a creature from a ``.glb``/``.gltf`` with its sidecar."""
    if name.lower().endswith((".glb", ".gltf")) or Path(name).is_file():
        from puppetry.rig.sidecar import SidecarError
        from puppetry.rig.sidecar import load_creature as load_glb_creature

        try:
            return load_glb_creature(name)
        except (SidecarError, FileNotFoundError, ValueError) as exc:
            raise TakeError(f"cannot load creature {name}: {exc}") from None
    try:
        return load_creature(name)
    except KeyError as exc:
        raise TakeError(f"{exc.args[0]}; or pass a .glb with its sidecar .toml") from None


def resolve_rig(
    take: Take,
    *,
    creature: str | Creature | None = None,
    profile: str | Path | None = None,
) -> RigBinding:
    """The creature the take drives and the recorded DOF order on it (see the module doc).

    ``creature`` is a built-in name, a ``.glb``/``.gltf`` path (loaded with its sidecar), or a
    :class:`Creature`; with ``profile`` too, the profile's DOFs are mapped onto it by name.

    Raises :class:`TakeError` with what to pass when the creature cannot be found or when the
    recorded DOF order is not the creature's/profile's.
    """
    chosen: Creature | None
    if isinstance(creature, Creature):
        chosen = creature
    elif creature is not None:
        chosen = _load_named_creature(creature)
    else:
        chosen = None
    if profile is not None:
        try:
            prof = load_profile(profile)
        except ProfileError as exc:
            raise TakeError(str(exc)) from None
        return _bind_profile(prof, str(profile), chosen, take)
    if chosen is not None:
        return _bind_creature(chosen, take, f"creature {chosen.name!r}")
    named = launch_profile(take.metadata)
    if named is not None:
        if Path(named).is_file():
            try:
                prof = load_profile(named)
            except ProfileError as exc:
                raise TakeError(f"{exc} (named by the recording's launch file)") from None
            return _bind_profile(prof, f"{named} (from the recording's launch file)", None, take)
        log.warning(
            "the recording's launch file names profile %s, which is not here (relative paths "
            "are taken from the current directory); trying the poses' DOF set",
            named,
        )
    name = take.dof_set.rsplit("-", 1)[0] if "-" in take.dof_set else ""
    if name in CREATURE_NAMES:
        return _bind_creature(load_creature(name), take, f"built-in creature {name!r} (dof_set)")
    raise TakeError(
        f"{take.path}: cannot tell which creature the poses (DOF set {take.dof_set!r}) drive: "
        "pass --creature NAME or --profile PROFILE"
    )


# ---------------------------------------------------------------------------------------------
# Constant-rate clock
# ---------------------------------------------------------------------------------------------


def frame_times(t0_ns: int, t1_ns: int, fps: float) -> FloatArray:
    """Times (ns, float) ``t0 + k / fps`` for every k with the time at most ``t1``.

    A time within 1 us after ``t1`` still counts, so a take recorded at exactly ``fps`` gives one
    frame per pose despite nanosecond rounding of the log times.
    """
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive, got {fps}")
    period = 1e9 / fps
    n = math.floor((t1_ns - t0_ns + 1e3) / period) + 1
    return t0_ns + np.arange(max(n, 1), dtype=np.float64) * period


def latest_index(times_ns: IntArray, t_ns: FloatArray) -> IntArray:
    """Index of the newest sample at or before each time (-1 before the first sample).

    A sample up to 1 us after a time counts as at it (nanosecond rounding of log times).
    """
    return np.searchsorted(times_ns, np.asarray(t_ns) + 1e3, side="right").astype(np.int64) - 1
