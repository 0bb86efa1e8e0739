"""The creature sidecar: a small TOML file next to a ``.glb`` carrying what glTF cannot.

``creature.glb`` holds the rig, the skinned mesh and animations; ``creature.toml`` holds the
creature's name, ground contact, DOFs and how its clips are made::

    name = "fox"
    ground_contact = true
    scale = 0.01            # optional: metres per glTF unit (default 1.0)

    [rom]                   # the range-of-motion clip: generated ...
    source = "generate"
    seconds_per_group = 2.0 # optional (default 2.0); fps optional (default 30)
    # ... or taken from an animation: animation = "ROM", optional frames / fps as for cycles

    [[dof]]
    name = "neck_pitch"
    joint = "b_Neck_04"     # a joint (node) name of the glTF skin
    kind = "rot"            # "rot" (radians) or "trans" (metres, after scale)
    axis = [0.0, 0.0, 1.0]  # in the joint's rest local frame
    lower = -0.5
    upper = 0.5
    rest = 0.0              # optional (default 0.0)
    tag = "neck"            # one of puppetry.human.JOINTS
    symmetric = "other"     # optional: the mirrored partner DOF (must name this one back)

    [[cycle]]
    name = "walk"
    animation = "Walk"      # a glTF animation name
    mask = ["l_thigh_swing", "r_thigh_swing"]  # or "all", or { dof = weight, ... }
    frames = [0, 17]        # optional: sampled frames [start, end) (e.g. drop a loop's copy
                            # of its first frame)
    fps = 24.0              # optional: sampling rate (default: the animation's key rate)

Every key is checked: unknown keys, joints, tags, animations and DOF names are errors naming the
file and the key. Animation frames become DOF values through
:func:`puppetry.rig.gltf.fit_dof_values`, unless the animation carries exact DOF values written
by :func:`save_creature` for the same DOFs (and they reproduce the animation).
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from puppetry.human import JOINTS
from puppetry.rig.gltf import SampledAnimation, fit_dof_values, load_gltf, save_creature_glb
from puppetry.rig.model import Clip, Creature, Dof, FloatArray, Mesh, Rig
from puppetry.rig.rom import generate_rom

__all__ = [
    "ClipSpec",
    "Sidecar",
    "SidecarError",
    "load_creature",
    "read_sidecar",
    "save_creature",
    "scale_rig_mesh",
    "sidecar_path_for",
    "write_sidecar",
]

_TOP_KEYS = ("name", "ground_contact", "scale", "rom", "dof", "cycle")
_DOF_KEYS = ("name", "joint", "kind", "axis", "lower", "upper", "rest", "tag", "symmetric")
_ROM_KEYS = ("source", "seconds_per_group", "fps", "name", "animation", "frames")
_CYCLE_KEYS = ("name", "animation", "mask", "frames", "fps")

# Stored DOF values are trusted only if they reproduce the animation this closely (matrix
# entries, in metres after scaling); otherwise the animation was edited and is refitted.
_STORED_TOLERANCE = 1e-4


class SidecarError(ValueError):
    """An invalid sidecar; the message names the file and the offending key."""


@dataclass
class ClipSpec:
    """How one clip is made: generated (ROM only) or from a glTF animation."""

    name: str
    role: str  # "rom" | "cycle"
    source: str  # "generate" | "animation"
    animation: str | None = None
    frames: tuple[int, int] | None = None
    fps: float | None = None
    seconds_per_group: float = 2.0
    mask: list[str] | dict[str, float] | str | None = None


@dataclass
class Sidecar:
    """A parsed, structurally valid sidecar (not yet checked against a rig)."""

    path: Path
    name: str
    ground_contact: bool = True
    scale: float = 1.0
    dofs: list[Dof] = field(default_factory=list)
    rom: ClipSpec | None = None
    cycles: list[ClipSpec] = field(default_factory=list)


def sidecar_path_for(glb_path: str | Path) -> Path:
    """The default sidecar of a glTF file: same directory and stem, ``.toml``."""
    return Path(glb_path).with_suffix(".toml")


# ---------------------------------------------------------------------------------------------
# Parsing and validation
# ---------------------------------------------------------------------------------------------


class _Ctx:
    """Error helper: prefixes messages with the file and the table being read."""

    def __init__(self, path: Path, where: str = "") -> None:
        self.path, self.where = path, where

    def sub(self, where: str) -> _Ctx:
        return _Ctx(self.path, where)

    def error(self, key: str | None, msg: str) -> SidecarError:
        loc = self.where + (f" key {key!r}" if key else "")
        return SidecarError(
            f"{self.path}: {loc.strip()}: {msg}" if loc.strip() else f"{self.path}: {msg}"
        )

    def check_keys(self, table: dict[str, Any], allowed: tuple[str, ...]) -> None:
        for k in table:
            if k not in allowed:
                raise self.error(k, f"unknown key (allowed: {', '.join(allowed)})")

    def string(self, table: dict[str, Any], key: str, default: str | None = None) -> str:
        if key not in table:
            if default is None:
                raise self.error(key, "missing")
            return default
        v = table[key]
        if not isinstance(v, str) or not v:
            raise self.error(key, f"must be a non-empty string, not {v!r}")
        return v

    def number(self, table: dict[str, Any], key: str, default: float | None = None) -> float:
        if key not in table:
            if default is None:
                raise self.error(key, "missing")
            return default
        v = table[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise self.error(key, f"must be a finite number, not {v!r}")
        return float(v)

    def frames(self, table: dict[str, Any]) -> tuple[int, int] | None:
        if "frames" not in table:
            return None
        v = table["frames"]
        if (
            not isinstance(v, list)
            or len(v) != 2
            or not all(isinstance(x, int) and not isinstance(x, bool) for x in v)
            or not 0 <= v[0] < v[1]
        ):
            raise self.error("frames", f"must be [start, end] with 0 <= start < end, not {v!r}")
        return int(v[0]), int(v[1])

    def fps(self, table: dict[str, Any]) -> float | None:
        if "fps" not in table:
            return None
        v = self.number(table, "fps")
        if v <= 0:
            raise self.error("fps", f"must be positive, not {v}")
        return v


def _parse_dof(ctx: _Ctx, t: dict[str, Any]) -> Dof:
    name = ctx.string(t, "name")
    ctx = ctx.sub(f"[[dof]] {name!r}")
    ctx.check_keys(t, _DOF_KEYS)
    joint = ctx.string(t, "joint")
    kind = ctx.string(t, "kind")
    if kind not in ("rot", "trans"):
        raise ctx.error("kind", f"must be 'rot' or 'trans', not {kind!r}")
    axis = t.get("axis")
    if (
        not isinstance(axis, list)
        or len(axis) != 3
        or not all(isinstance(a, (int, float)) and not isinstance(a, bool) for a in axis)
    ):
        raise ctx.error("axis", f"must be a list of 3 numbers, not {axis!r}")
    if float(np.linalg.norm(np.asarray(axis, dtype=np.float64))) < 1e-12:
        raise ctx.error("axis", "must not be zero")
    lower, upper = ctx.number(t, "lower"), ctx.number(t, "upper")
    if lower > upper:
        raise ctx.error("lower", f"lower {lower} > upper {upper}")
    rest = ctx.number(t, "rest", 0.0)
    if not lower <= rest <= upper:
        raise ctx.error("rest", f"rest {rest} outside [lower, upper] = [{lower}, {upper}]")
    tag = ctx.string(t, "tag")
    if tag not in JOINTS:
        raise ctx.error("tag", f"{tag!r} is not a human joint; one of: {', '.join(JOINTS)}")
    sym = t.get("symmetric")
    if sym is not None and (not isinstance(sym, str) or not sym):
        raise ctx.error("symmetric", f"must be a DOF name, not {sym!r}")
    return Dof(
        name=name,
        joint=joint,
        kind=kind,  # type: ignore[arg-type]
        axis=(float(axis[0]), float(axis[1]), float(axis[2])),
        lower=lower,
        upper=upper,
        rest=rest,
        tag=tag,
        symmetric=sym,
    )


def _parse_mask(ctx: _Ctx, t: dict[str, Any]) -> list[str] | dict[str, float] | str:
    if "mask" not in t:
        raise ctx.error("mask", 'missing (a list of DOF names, "all", or {dof = weight})')
    m = t["mask"]
    if m == "all":
        return "all"
    if isinstance(m, list) and all(isinstance(x, str) for x in m):
        return list(m)
    if isinstance(m, dict):
        out: dict[str, float] = {}
        for k, v in m.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= 1.0:
                raise ctx.error("mask", f"weight of {k!r} must be a number in [0, 1], not {v!r}")
            out[k] = float(v)
        return out
    raise ctx.error("mask", f'must be a list of DOF names, "all" or a table, not {m!r}')


def read_sidecar(path: str | Path) -> Sidecar:
    """Parse and structurally validate a sidecar (DOF fields, tags, symmetry, clip specs)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"sidecar not found: {path}")
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise SidecarError(f"{path}: not valid TOML: {e}") from None
    ctx = _Ctx(path)
    ctx.check_keys(doc, _TOP_KEYS)
    name = ctx.string(doc, "name")
    gc = doc.get("ground_contact", True)
    if not isinstance(gc, bool):
        raise ctx.error("ground_contact", f"must be true or false, not {gc!r}")
    scale = ctx.number(doc, "scale", 1.0)
    if scale <= 0:
        raise ctx.error("scale", f"must be positive, not {scale}")

    raw_dofs = doc.get("dof", [])
    if not isinstance(raw_dofs, list) or not all(isinstance(d, dict) for d in raw_dofs):
        raise ctx.error("dof", "must be an array of tables ([[dof]])")
    dofs: list[Dof] = []
    for k, t in enumerate(raw_dofs):
        dofs.append(_parse_dof(ctx.sub(f"[[dof]] #{k + 1}"), t))
    names = [d.name for d in dofs]
    for d in dofs:
        if names.count(d.name) > 1:
            raise ctx.sub(f"[[dof]] {d.name!r}").error("name", "duplicate DOF name")
    by_name = {d.name: d for d in dofs}
    for d in dofs:
        if d.symmetric is None:
            continue
        c = ctx.sub(f"[[dof]] {d.name!r}")
        if d.symmetric == d.name:
            raise c.error("symmetric", "a DOF cannot be its own symmetric partner")
        partner = by_name.get(d.symmetric)
        if partner is None:
            raise c.error("symmetric", f"partner DOF {d.symmetric!r} does not exist")
        if partner.symmetric != d.name:
            raise c.error(
                "symmetric",
                f"not mutual: {d.symmetric!r} has symmetric = {partner.symmetric!r}, "
                f"not {d.name!r}",
            )

    rom: ClipSpec | None = None
    if "rom" in doc:
        t = doc["rom"]
        c = ctx.sub("[rom]")
        if not isinstance(t, dict):
            raise ctx.error("rom", "must be a table ([rom])")
        c.check_keys(t, _ROM_KEYS)
        has_src, has_anim = "source" in t, "animation" in t
        if has_src == has_anim:
            raise c.error(None, 'needs exactly one of source = "generate" or animation = "name"')
        rname = c.string(t, "name", "rom")
        if has_src:
            if t["source"] != "generate":
                raise c.error("source", f'must be "generate", not {t["source"]!r}')
            if "frames" in t:
                raise c.error("frames", "only applies to a ROM taken from an animation")
            spg = c.number(t, "seconds_per_group", 2.0)
            if spg <= 0:
                raise c.error("seconds_per_group", f"must be positive, not {spg}")
            rom = ClipSpec(rname, "rom", "generate", fps=c.fps(t) or 30.0, seconds_per_group=spg)
        else:
            if "seconds_per_group" in t:
                raise c.error("seconds_per_group", 'only applies to source = "generate"')
            rom = ClipSpec(
                rname, "rom", "animation", c.string(t, "animation"), c.frames(t), c.fps(t)
            )

    raw_cycles = doc.get("cycle", [])
    if not isinstance(raw_cycles, list) or not all(isinstance(d, dict) for d in raw_cycles):
        raise ctx.error("cycle", "must be an array of tables ([[cycle]])")
    cycles: list[ClipSpec] = []
    for k, t in enumerate(raw_cycles):
        cname = ctx.sub(f"[[cycle]] #{k + 1}").string(t, "name")
        c = ctx.sub(f"[[cycle]] {cname!r}")
        c.check_keys(t, _CYCLE_KEYS)
        mask = _parse_mask(c, t)
        if mask != "all":
            for dn in mask:
                if dn not in by_name:
                    raise c.error("mask", f"unknown DOF {dn!r}; DOFs: {', '.join(names)}")
        cycles.append(
            ClipSpec(
                cname,
                "cycle",
                "animation",
                c.string(t, "animation"),
                c.frames(t),
                c.fps(t),
                mask=mask,
            )
        )
    clip_names = [s.name for s in ([rom] if rom else []) + cycles]
    for n in clip_names:
        if clip_names.count(n) > 1:
            raise ctx.error("name", f"clip name {n!r} used twice")
    return Sidecar(path, name, gc, scale, dofs, rom, cycles)


# ---------------------------------------------------------------------------------------------
# Loading
# ---------------------------------------------------------------------------------------------


def scale_rig_mesh(rig: Rig, mesh: Mesh, s: float) -> tuple[Rig, Mesh]:
    """Rig and mesh with lengths multiplied by ``s`` (new arrays; the inputs are untouched).

    Globals become ``S G S^-1`` and inverse binds ``S IBM S^-1`` (S = diag(s, s, s, 1)), which
    for rigid transforms just scales translations, so skinning scales exactly by ``s``.
    """
    conj = np.diag([s, s, s, 1.0])
    inv = np.diag([1.0 / s, 1.0 / s, 1.0 / s, 1.0])
    rig2 = Rig(
        list(rig.joint_names),
        rig.parents.copy(),
        conj @ rig.rest_local @ inv,
        conj @ rig.inverse_bind @ inv,
    )
    mesh2 = replace(mesh, vertices=mesh.vertices * s)
    return rig2, mesh2


def _scale_local(local: FloatArray, s: float) -> FloatArray:
    out = local.copy()
    if s != 1.0:
        # Conjugation by the scale: linear parts unchanged for rigid joints, translations scaled.
        out[..., :3, :] = np.concatenate([out[..., :3, :3], out[..., :3, 3:] * s], axis=-1)
    return out


def _mask_vector(spec: ClipSpec, dofs: list[Dof]) -> FloatArray:
    names = [d.name for d in dofs]
    if spec.mask == "all":
        return np.ones(len(dofs))
    m = np.zeros(len(dofs))
    if isinstance(spec.mask, dict):
        for k, w in spec.mask.items():
            m[names.index(k)] = w
    elif isinstance(spec.mask, list):
        for k in spec.mask:
            m[names.index(k)] = 1.0
    return m


def _clip_from_animation(
    sc: Sidecar,
    spec: ClipSpec,
    anim: SampledAnimation,
    rig: Rig,
    creature: Creature,
    where: str,
) -> Clip:
    ctx = _Ctx(sc.path, where)
    local = _scale_local(anim.local, sc.scale)
    values: FloatArray | None = None
    if (
        anim.dof_values is not None
        and anim.dof_names == creature.dof_names
        and anim.dof_values.shape == (anim.num_frames, creature.num_dofs)
        and (anim.dof_fps is None or abs(anim.dof_fps - anim.fps) < 1e-9)
    ):
        # Exact values stored by save_creature: use them if they still reproduce the animated
        # joints (an edited animation falls back to fitting).
        joints = sorted({rig.index(d.joint) for d in creature.dofs})
        fk = creature.local_transforms(anim.dof_values)[:, joints]
        if np.max(np.abs(fk - local[:, joints]), initial=0.0) < _STORED_TOLERANCE:
            values = anim.dof_values.copy()
    if values is None:
        values = fit_dof_values(rig, creature.dofs, local)
    if spec.frames is not None:
        a, b = spec.frames
        if b > values.shape[0]:
            raise ctx.error(
                "frames",
                f"[{a}, {b}] exceeds animation {anim.name!r}'s {values.shape[0]} frames at "
                f"{anim.fps:g} fps",
            )
        values = values[a:b]
    mask = _mask_vector(spec, creature.dofs) if spec.role == "cycle" else None
    return Clip(name=spec.name, role=spec.role, fps=anim.fps, values=values, mask=mask)  # type: ignore[arg-type]


def load_creature(glb_path: str | Path, sidecar_path: str | Path | None = None) -> Creature:
    """A :class:`Creature` from a glTF file and its sidecar (default: same stem, ``.toml``)."""
    glb_path = Path(glb_path)
    sc = read_sidecar(sidecar_path if sidecar_path is not None else sidecar_path_for(glb_path))
    rig, mesh, anims = load_gltf(glb_path)
    if sc.scale != 1.0:
        rig, mesh = scale_rig_mesh(rig, mesh, sc.scale)
    ctx = _Ctx(sc.path)
    for d in sc.dofs:
        if d.joint not in rig.joint_names:
            raise ctx.sub(f"[[dof]] {d.name!r}").error(
                "joint",
                f"no joint {d.joint!r} in {glb_path.name}; joints: {', '.join(rig.joint_names)}",
            )
    creature = Creature(
        name=sc.name, rig=rig, mesh=mesh, dofs=list(sc.dofs), ground_contact=sc.ground_contact
    )
    by_fps: dict[float, dict[str, SampledAnimation]] = {}

    def animation(spec: ClipSpec, where: str) -> SampledAnimation:
        assert spec.animation is not None
        if spec.animation not in anims:
            raise ctx.sub(where).error(
                "animation",
                f"no animation {spec.animation!r} in {glb_path.name}; animations: "
                f"{', '.join(anims) or '(none)'}",
            )
        if spec.fps is None or abs(spec.fps - anims[spec.animation].fps) < 1e-9:
            return anims[spec.animation]
        if spec.fps not in by_fps:
            by_fps[spec.fps] = load_gltf(glb_path, fps=spec.fps)[2]
        return by_fps[spec.fps][spec.animation]

    clips: list[Clip] = []
    if sc.rom is not None:
        if sc.rom.source == "generate":
            clips.append(
                generate_rom(
                    creature.dofs,
                    fps=sc.rom.fps or 30.0,
                    seconds_per_group=sc.rom.seconds_per_group,
                    name=sc.rom.name,
                )
            )
        else:
            clips.append(
                _clip_from_animation(sc, sc.rom, animation(sc.rom, "[rom]"), rig, creature, "[rom]")
            )
    for spec in sc.cycles:
        where = f"[[cycle]] {spec.name!r}"
        clips.append(_clip_from_animation(sc, spec, animation(spec, where), rig, creature, where))
    creature.clips = clips
    return creature


# ---------------------------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------------------------


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)  # shortest repr round-trips exactly and is valid TOML
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # JSON escapes are valid TOML basic strings
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _toml_key(k: str) -> str:
    if k and all(c.isalnum() or c in "_-" for c in k) and k.isascii():
        return k
    return json.dumps(k, ensure_ascii=False)


def _mask_toml(mask: FloatArray | None, dofs: list[Dof]) -> list[str] | dict[str, float] | str:
    if mask is None:
        return "all"
    m = np.asarray(mask, dtype=np.float64)
    if np.all(m == 1.0):
        return "all"
    if np.all((m == 0.0) | (m == 1.0)):
        return [d.name for d, x in zip(dofs, m) if x == 1.0]
    return {d.name: float(x) for d, x in zip(dofs, m) if x != 0.0}


def write_sidecar(
    creature: Creature,
    path: str | Path,
    *,
    glb_name: str | None = None,
    scale: float = 1.0,
    rom: dict[str, Any] | None = None,
    cycles: list[dict[str, Any]] | None = None,
) -> Path:
    """Write a sidecar for ``creature``'s DOFs with the given clip tables.

    ``rom`` is the ``[rom]`` table and ``cycles`` the ``[[cycle]]`` tables (already in sidecar
    form); :func:`save_creature` derives them from the creature's clips.
    """
    path = Path(path)
    lines = [f"# creature-puppetry sidecar{f' for {glb_name}' if glb_name else ''}"]
    lines.append(f"name = {_toml_value(creature.name)}")
    lines.append(f"ground_contact = {_toml_value(bool(creature.ground_contact))}")
    if scale != 1.0:
        lines.append(f"scale = {_toml_value(float(scale))}")
    if rom is not None:
        lines += ["", "[rom]"] + [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in rom.items()]
    for d in creature.dofs:
        lines += ["", "[[dof]]"]
        table: dict[str, Any] = {
            "name": d.name,
            "joint": d.joint,
            "kind": d.kind,
            "axis": [float(a) for a in d.axis],
            "lower": float(d.lower),
            "upper": float(d.upper),
            "rest": float(d.rest),
            "tag": d.tag,
        }
        if d.symmetric is not None:
            table["symmetric"] = d.symmetric
        lines += [f"{k} = {_toml_value(v)}" for k, v in table.items()]
    for c in cycles or []:
        lines += ["", "[[cycle]]"] + [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in c.items()]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def save_creature(
    creature: Creature, glb_path: str | Path, *, include_dof_values: bool = True
) -> tuple[Path, Path]:
    """Write ``creature`` as ``glb_path`` plus its sidecar; :func:`load_creature` restores it.

    Every clip becomes a glTF animation of the same name (see
    :func:`puppetry.rig.gltf.save_creature_glb`) referenced from the sidecar with its fps, so
    clip values come back exactly (stored DOF values) or, with ``include_dof_values=False``,
    by fitting the animation (within ~1e-6 for DOFs that the fit can separate).
    Returns (glb path, sidecar path).
    """
    glb_path = Path(glb_path)
    roms = [c for c in creature.clips if c.role == "rom"]
    if len(roms) > 1:
        raise SidecarError(
            f"{glb_path}: a sidecar holds one ROM clip, the creature has {len(roms)}"
        )
    for c in creature.clips:
        if c.num_frames == 0:
            raise SidecarError(f"{glb_path}: clip {c.name!r} has no frames")
    save_creature_glb(
        creature, glb_path, clips=creature.clips, include_dof_values=include_dof_values
    )
    rom = (
        {"name": roms[0].name, "animation": roms[0].name, "fps": float(roms[0].fps)}
        if roms
        else None
    )
    cycles = [
        {
            "name": c.name,
            "animation": c.name,
            "fps": float(c.fps),
            "mask": _mask_toml(c.mask, creature.dofs),
        }
        for c in creature.clips
        if c.role == "cycle"
    ]
    side = write_sidecar(
        creature, sidecar_path_for(glb_path), glb_name=glb_path.name, rom=rom, cycles=cycles
    )
    return glb_path, side
