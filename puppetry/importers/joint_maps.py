"""Maps from a motion file's joint names to the 15 stack joints of :mod:`puppetry.human`.

A map gives, for each of the 15 joints, a list of alternatives tried in order; an alternative
is one node name or several whose mean position is used (e.g. a torso between two spine
joints). The first alternative whose names all exist in the file wins. Names match exactly
first, then ignoring case and any namespace prefix (``mixamorig:Hips`` matches ``Hips``).
BVH end sites are named ``<parent>_end`` (see :mod:`puppetry.importers.bvh`).

BVH joints sit at the *start* of the bone they name (``LeftElbow``/``forearm.L`` is at the
elbow), so the maps below were checked against where each node lands, not just its name:

``cmu`` (CMU database BVH conversions: the 3dsMax-friendly naming of the subject 131 files,
``LeftShoulder LeftElbow LeftWrist LeftHip LeftKnee LeftAnkle lowerback Chest Chest2 Neck
Head``, and the MotionBuilder/Mixamo naming ``LeftArm LeftForeArm LeftHand LeftUpLeg LeftLeg
LeftFoot Spine Spine1 Neck Head``):
    head = Head, neck = Neck (base of the neck, at shoulder height), shoulder = LeftArm or else
    LeftShoulder (in the MotionBuilder naming LeftShoulder is the clavicle, at the neck, so
    LeftArm is tried first), elbow = LeftForeArm/LeftElbow, hand = LeftHand/LeftWrist (the
    wrist), hip = LeftUpLeg/LeftHip (the femur head), knee = LeftLeg/LeftKnee, foot =
    LeftFoot/LeftAnkle (the ankle, like NiTE's foot). torso = mean(Chest, Chest2) in the
    3dsMax naming, which lands half-way between the hips and the neck like NiTE's torso
    (Chest alone sits only a third of the way up); otherwise Spine1, then Spine.

``rigify`` (the reduced Rigify naming of the ReActIdle files: ``pelvis spine spine.001 neck
face shoulder.L upper_arm.L forearm.L thigh.L shin.L foot.L``):
    head = head or face, neck = neck, torso = spine.001 (half-way between pelvis and neck),
    shoulder = upper_arm.L (shoulder.L is the clavicle, starting at the neck), elbow =
    forearm.L, hand = hand.L or else the forearm's end site (the wrist), hip = thigh.L, knee =
    shin.L, foot = foot.L (the ankle).

``mixamo``: the MotionBuilder/Mixamo half of ``cmu`` (torso = Spine1).

A user map is a TOML file::

    base = "cmu"            # optional: start from a built-in map and override some joints
    [map]
    head = "Head"
    torso = ["Chest", "Chest2"]   # a list = the mean of those nodes
    left_hand = "forearm.L_end"

Without ``base`` all 15 joints are required.
"""

from __future__ import annotations

import re
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from puppetry.human import JOINTS
from puppetry.importers.errors import PerformanceImportError

#: One alternative: node names averaged together.
Alternative = tuple[str, ...]


def _lr(template: Sequence[str | tuple[str, ...]]) -> dict[str, list[Alternative]]:
    """Expand ``{Side}``/``{S}``/``{s}`` markers into left_/right_ alternatives."""
    out: dict[str, list[Alternative]] = {}
    for side, full, letter, low in (("left", "Left", "L", "l"), ("right", "Right", "R", "r")):
        alts = []
        for alt in template:
            names = (alt,) if isinstance(alt, str) else alt
            alts.append(tuple(n.format(Side=full, S=letter, s=low) for n in names))
        out[side] = alts
    return out


def _limb(joint: str, template: Sequence[str | tuple[str, ...]]) -> dict[str, list[Alternative]]:
    both = _lr(template)
    return {f"left_{joint}": both["left"], f"right_{joint}": both["right"]}


_MIXAMO: dict[str, list[Alternative]] = {
    "head": [("Head",)],
    "neck": [("Neck",)],
    "torso": [("Spine1",), ("Spine",)],
    **_limb("shoulder", ["{Side}Arm"]),
    **_limb("elbow", ["{Side}ForeArm"]),
    **_limb("hand", ["{Side}Hand"]),
    **_limb("hip", ["{Side}UpLeg"]),
    **_limb("knee", ["{Side}Leg"]),
    **_limb("foot", ["{Side}Foot"]),
}

_CMU: dict[str, list[Alternative]] = {
    "head": [("Head",)],
    "neck": [("Neck",)],
    "torso": [("Chest", "Chest2"), ("Spine1",), ("Spine",)],
    **_limb("shoulder", ["{Side}Arm", "{Side}Shoulder"]),
    **_limb("elbow", ["{Side}ForeArm", "{Side}Elbow"]),
    **_limb("hand", ["{Side}Hand", "{Side}Wrist"]),
    **_limb("hip", ["{Side}UpLeg", "{Side}Hip"]),
    **_limb("knee", ["{Side}Leg", "{Side}Knee"]),
    **_limb("foot", ["{Side}Foot", "{Side}Ankle"]),
}

_RIGIFY: dict[str, list[Alternative]] = {
    "head": [("head",), ("face",)],
    "neck": [("neck",)],
    "torso": [("spine.001",)],
    **_limb("shoulder", ["upper_arm.{S}"]),
    **_limb("elbow", ["forearm.{S}"]),
    **_limb("hand", ["hand.{S}", "forearm.{S}_end"]),
    **_limb("hip", ["thigh.{S}"]),
    **_limb("knee", ["shin.{S}"]),
    **_limb("foot", ["foot.{S}"]),
}


@dataclass(frozen=True)
class ResolvedMap:
    """A map applied to one file: each stack joint -> indices of the nodes to average."""

    nodes: dict[str, tuple[int, ...]]
    names: dict[str, tuple[str, ...]]  # the same, by the file's node names


def _norm(name: str) -> str:
    """Case-folded name without namespace prefix (``mixamorig:Hips`` -> ``hips``)."""
    return re.split(r"[:|]", name)[-1].casefold()


@dataclass(frozen=True)
class JointMap:
    """Alternatives per stack joint (see the module docstring)."""

    name: str
    entries: dict[str, list[Alternative]]
    origin: str | None = None  # TOML file it came from
    lines: dict[str, int] | None = None  # TOML line of each entry, for error messages

    def resolve(self, node_names: Sequence[str], file: str | Path | None = None) -> ResolvedMap:
        """Pick, per joint, the first alternative whose names exist in ``node_names``.

        Raises :class:`PerformanceImportError` naming the joint, the names tried and the
        file's nodes when a joint cannot be resolved.
        """
        exact = {n: i for i, n in enumerate(node_names)}
        loose: dict[str, list[int]] = {}
        for i, n in enumerate(node_names):
            loose.setdefault(_norm(n), []).append(i)

        def find(n: str) -> int | None:
            if n in exact:
                return exact[n]
            hits = loose.get(_norm(n), [])
            return hits[0] if len(hits) == 1 else None

        nodes: dict[str, tuple[int, ...]] = {}
        for joint in JOINTS:
            alts = self.entries.get(joint)
            if not alts:
                raise PerformanceImportError(
                    self.origin or file, None, f"joint map {self.name!r} has no entry for {joint}"
                )
            for alt in alts:
                idx = [find(n) for n in alt]
                if all(i is not None for i in idx):
                    nodes[joint] = tuple(i for i in idx if i is not None)
                    break
            else:
                tried = " or ".join("+".join(a) for a in alts)
                where = self.origin or file
                line = self.lines.get(joint) if self.lines else None
                raise PerformanceImportError(
                    where,
                    line,
                    f"joint map {self.name!r}: {joint} = {tried} names no joint of "
                    f"{Path(str(file)).name if file else 'the file'} "
                    f"(its joints: {', '.join(node_names)})",
                )
        return ResolvedMap(nodes, {j: tuple(node_names[i] for i in ix) for j, ix in nodes.items()})

    def fits(self, node_names: Sequence[str]) -> bool:
        """True if every joint resolves against ``node_names``."""
        try:
            self.resolve(node_names)
        except PerformanceImportError:
            return False
        return True


#: The built-in maps by name.
BUILTIN_MAPS: dict[str, JointMap] = {
    "cmu": JointMap("cmu", _CMU),
    "rigify": JointMap("rigify", _RIGIFY),
    "mixamo": JointMap("mixamo", _MIXAMO),
}


def auto_joint_map(node_names: Sequence[str], file: str | Path | None = None) -> JointMap:
    """The first built-in map (cmu, rigify, mixamo) that resolves every joint of the file."""
    for jm in BUILTIN_MAPS.values():
        if jm.fits(node_names):
            return jm
    raise PerformanceImportError(
        file,
        None,
        "no built-in joint map ("
        + ", ".join(BUILTIN_MAPS)
        + ") fits this file's joints ("
        + ", ".join(node_names)
        + "); give a TOML joint map",
    )


def _entry_lines(text: str) -> tuple[dict[str, int], int | None]:
    """Line of each ``key =`` inside ``[map]`` and of the ``[map]`` header (tomllib has none)."""
    lines: dict[str, int] = {}
    header = None
    in_map = False
    for no, raw in enumerate(text.splitlines(), start=1):
        s = raw.strip()
        if s.startswith("["):
            in_map = s.replace(" ", "") == "[map]"
            if in_map:
                header = no
            continue
        m = re.match(r'^["\']?([A-Za-z0-9_.\-]+)["\']?\s*=', s)
        if m and in_map:
            lines.setdefault(m.group(1), no)
    return lines, header


def joint_map_from_mapping(
    table: Mapping[str, object],
    *,
    name: str = "user",
    base: str | None = None,
    origin: str | None = None,
    lines: dict[str, int] | None = None,
    header_line: int | None = None,
) -> JointMap:
    """A map from ``{joint: "Node" | ["NodeA", "NodeB"]}`` (one alternative per joint).

    Keys must be stack joint names; with ``base`` the entries override a built-in map,
    otherwise all 15 joints are required.
    """
    entries: dict[str, list[Alternative]] = {}
    if base is not None:
        if base not in BUILTIN_MAPS:
            raise PerformanceImportError(
                origin,
                None,
                f"unknown base map {base!r}; expected one of {', '.join(BUILTIN_MAPS)}",
            )
        entries.update({k: list(v) for k, v in BUILTIN_MAPS[base].entries.items()})
    for key, value in table.items():
        line = lines.get(key) if lines else None
        if key not in JOINTS:
            raise PerformanceImportError(
                origin,
                line,
                f"unknown joint {key!r} in the map; expected one of {', '.join(JOINTS)}",
            )
        if isinstance(value, str) and value:
            alt: Alternative = (value,)
        elif (
            isinstance(value, (list, tuple))
            and value
            and all(isinstance(v, str) and v for v in value)
        ):
            alt = tuple(value)
        else:
            raise PerformanceImportError(
                origin,
                line,
                f"{key} must be a joint name or a non-empty list of joint names, got {value!r}",
            )
        entries[key] = [alt]
    missing = [j for j in JOINTS if j not in entries]
    if missing:
        raise PerformanceImportError(
            origin,
            header_line,
            f"the map lacks required joints: {', '.join(missing)} (all 15 are needed, or set "
            'base = "cmu" / "rigify" / "mixamo" to inherit the rest)',
        )
    return JointMap(name, entries, origin, lines)


def load_joint_map(path: str | Path) -> JointMap:
    """Read a TOML joint map (module docstring); errors carry the file and line."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise PerformanceImportError(
            p, None, f"cannot read the joint map: {e.strerror or e}"
        ) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        line = getattr(e, "lineno", None)
        if line is None:
            m = re.search(r"line (\d+)", str(e))
            line = int(m.group(1)) if m else None
        raise PerformanceImportError(p, line, f"not valid TOML: {e}") from None
    lines, header = _entry_lines(text)
    table = data.get("map")
    if not isinstance(table, dict):
        raise PerformanceImportError(p, None, 'expected a [map] table of joint = "Node" entries')
    base = data.get("base")
    if base is not None and not isinstance(base, str):
        raise PerformanceImportError(p, None, f"base must be a map name, got {base!r}")
    return joint_map_from_mapping(
        table,
        name=str(data.get("name", p.stem)),
        base=base,
        origin=str(p),
        lines=lines,
        header_line=header,
    )


def get_joint_map(spec: JointMap | str | Path | Mapping[str, object]) -> JointMap:
    """A map from a :class:`JointMap`, a built-in name, a TOML path or a ``[map]``-like table."""
    if isinstance(spec, JointMap):
        return spec
    if isinstance(spec, Mapping):
        return joint_map_from_mapping(spec)
    if isinstance(spec, str) and spec in BUILTIN_MAPS:
        return BUILTIN_MAPS[spec]
    p = Path(spec)
    if p.suffix.lower() != ".toml" and not p.exists():
        raise PerformanceImportError(
            None,
            None,
            f"unknown joint map {str(spec)!r}: expected {', '.join(BUILTIN_MAPS)} or a .toml file",
        )
    return load_joint_map(p)


def builtin_names() -> Iterable[str]:
    """Names of the built-in maps."""
    return BUILTIN_MAPS.keys()
