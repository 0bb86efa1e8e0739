"""DESIGN.toml: what the design phase is given (creature, designer, takes, overrides).

The format is documented for users in ``docs/design-toml.md``. In short::

    creature = "dinosaur"          # a built-in name, or a .glb path (its sidecar beside it)
    # sidecar = "dino.toml"        # only for a .glb whose sidecar is elsewhere
    designer = "alice"
    # seed = 0                     # randomness of the classifier's training data

    [[take]]
    file = "rom.mcap"              # MCAP recording, relative to this DESIGN.toml
    mimics = "rom"                 # "rom", "rest", "cycle:<clip name>" or "none"
    # dofs = ["jaw", "neck_pitch"] # ROM take covering only these DOFs' groups
    # start_s = 1.0                # crop (take seconds from its first frame)
    # end_s = 20.0
    # peaks = [[0.4, 0.0], [2.1, 1.6]]   # manual warp: (take s, clip s) pairs
    # topic = "capture.skeleton"
    # performer = "bob"            # enrolment: bob's own rest, cycle or none take (see below)

    [mapping]                      # MappingConfig fields
    epsilon = 0.2
    [classifier]                   # ClassifierConfig fields
    recipe = "robust"

Decisions (the paper only says the designer mimics the ROM clip and each cycle):

- A ROM take with ``dofs`` mimics the ROM clip's segments of the DOF *groups* (symmetric pairs
  move together in the ROM clip) containing those DOFs, concatenated in the clip's group order.
  Every DOF group must be covered by exactly one ROM take; a take without ``dofs`` covers all.
- At most one take per cycle; creature cycles without a take are not registered (the
  classifier and coupling know only the cycles the designer mimicked). At least one is needed.
- At most one rest take; without one the first 0.5 s of the first ROM take is the rest pose.
- Any number of ``mimics = "none"`` takes: free motion that mimics no cycle, extra None-class
  data for the classifier (``train_classifier(none_takes=...)``); not time-warped, so
  ``peaks`` is refused on them (``start_s``/``end_s`` crop them as usual).
- **Performer enrolment** (``puppet design enrol``): a take with ``performer = "<name>"`` is
  not the designer's but a performer's, who did a cycle once (``mimics = "cycle:<name>"``, a
  cycle the designer mimicked) and stood at rest (``mimics = "rest"``, exactly one per
  performer), and optionally moved freely (``mimics = "none"``, any number: a crew's other
  motions, None data as the designer's none takes are). The classifier trains on them too,
  seen through that performer's own calibration; the mapping never sees them. They are not
  time-warped (``peaks`` is refused).
- Unknown keys anywhere are errors (a typo must not silently fall back to a default).

All problems raise :class:`DesignSpecError` naming the file, the table and the key.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

from puppetry.design.classifier import ClassifierConfig
from puppetry.design.mapping import MappingConfig
from puppetry.rig.model import Creature
from puppetry.rig.rom import dof_groups

DEFAULT_TOPIC = "capture.skeleton"
TOP_KEYS = ("creature", "sidecar", "designer", "seed", "take", "mapping", "classifier")
TAKE_KEYS = ("file", "mimics", "dofs", "start_s", "end_s", "peaks", "topic", "performer")


class DesignSpecError(ValueError):
    """A DESIGN.toml that cannot be used; the message names the file, table and key."""


@dataclass(frozen=True)
class TakeSpec:
    """One designer take and what it mimics."""

    file: Path  # absolute (resolved against the DESIGN.toml's directory)
    mimics: str  # "rom", "rest", "cycle:<name>" or "none"
    dofs: tuple[str, ...] | None = None  # ROM only: the DOFs (groups) this take covers
    start_s: float | None = None
    end_s: float | None = None
    peaks: tuple[tuple[float, float], ...] | None = None  # (take s, clip s)
    topic: str = DEFAULT_TOPIC
    index: int = 0  # position in the file's [[take]] list, for messages
    performer: str | None = None  # an enrolled performer's take (None: the designer's)

    @property
    def kind(self) -> str:
        """``"rom"``, ``"rest"``, ``"cycle"`` or ``"none"``."""
        return self.mimics.split(":", 1)[0]

    @property
    def cycle(self) -> str | None:
        """The cycle's clip name for a cycle take."""
        return self.mimics.split(":", 1)[1] if self.kind == "cycle" else None

    def label(self) -> str:
        who = f", performer {self.performer!r}" if self.performer is not None else ""
        return f"[[take]] #{self.index + 1} ({self.file.name}, mimics {self.mimics!r}{who})"


@dataclass
class DesignSpec:
    """A parsed and checked DESIGN.toml."""

    creature: Creature
    creature_ref: str  # as written: built-in name or the .glb path
    designer: str
    takes: list[TakeSpec]
    mapping: MappingConfig = field(default_factory=MappingConfig)
    classifier: ClassifierConfig = field(default_factory=ClassifierConfig)
    seed: int = 0
    path: Path | None = None
    #: The [classifier] keys the file set (so a recipe switch keeps only those).
    classifier_overrides: dict[str, Any] = field(default_factory=dict)

    @property
    def designer_takes(self) -> list[TakeSpec]:
        """The designer's own takes (every take but the enrolled performers')."""
        return [t for t in self.takes if t.performer is None]

    @property
    def rom_takes(self) -> list[TakeSpec]:
        return [t for t in self.designer_takes if t.kind == "rom"]

    @property
    def cycle_takes(self) -> list[TakeSpec]:
        """Cycle takes in file order (the classifier's class order)."""
        return [t for t in self.designer_takes if t.kind == "cycle"]

    @property
    def none_takes(self) -> list[TakeSpec]:
        """Free-motion takes (``mimics = "none"``) in file order: extra None-class data."""
        return [t for t in self.designer_takes if t.kind == "none"]

    @property
    def rest_take(self) -> TakeSpec | None:
        return next((t for t in self.designer_takes if t.kind == "rest"), None)

    @property
    def performers(self) -> dict[str, list[TakeSpec]]:
        """Enrolled performer -> their takes (a rest take and cycle takes), in file order."""
        out: dict[str, list[TakeSpec]] = {}
        for t in self.takes:
            if t.performer is not None:
                out.setdefault(t.performer, []).append(t)
        return out

    def with_recipe(self, recipe: str) -> DesignSpec:
        """The same spec with the classifier recipe replaced.

        Fields the file set explicitly in ``[classifier]`` are kept; the others take the new
        recipe's defaults.
        """
        over = {**self.classifier_overrides, "recipe": recipe}
        try:
            cfg = ClassifierConfig(**over)
        except (TypeError, ValueError) as exc:
            raise DesignSpecError(f"[classifier] with recipe {recipe!r}: {exc}") from None
        return dataclasses.replace(self, classifier=cfg, classifier_overrides=over)


# -- parsing helpers ----------------------------------------------------------------------------


class _Where:
    def __init__(self, path: str) -> None:
        self.path = path

    def err(self, where: str, msg: str) -> DesignSpecError:
        return DesignSpecError(f"{self.path}: {where}: {msg}" if where else f"{self.path}: {msg}")


def _check_keys(w: _Where, where: str, table: dict[str, Any], allowed: tuple[str, ...]) -> None:
    for k in table:
        if k not in allowed:
            raise w.err(where, f"unknown key {k!r} (allowed: {', '.join(allowed)})")


def _number(w: _Where, where: str, key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(float(v)):
        raise w.err(where, f"{key} must be a finite number, got {v!r}")
    return float(v)


def _coerce(w: _Where, where: str, key: str, hint: Any, v: Any) -> Any:
    """A TOML value converted to a config field's annotated type, or a clear error."""
    origin = get_origin(hint)
    args = get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if v is None:
            return None
        opts = [a for a in args if a is not type(None)]
        errors = []
        for opt in opts:
            try:
                return _coerce(w, where, key, opt, v)
            except DesignSpecError as exc:
                errors.append(str(exc))
        raise DesignSpecError(errors[0])
    if origin is Literal:
        if v not in args:
            raise w.err(where, f"{key} must be one of {', '.join(map(repr, args))}, got {v!r}")
        return v
    if origin is tuple:
        if not isinstance(v, list):
            raise w.err(where, f"{key} must be a list, got {v!r}")
        item = args[0] if args else Any
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(w, where, key, item, x) for x in v)
        if len(args) != len(v):
            raise w.err(where, f"{key} must be a list of {len(args)} values, got {v!r}")
        return tuple(_coerce(w, where, key, a, x) for a, x in zip(args, v))
    if hint is bool:
        if not isinstance(v, bool):
            raise w.err(where, f"{key} must be true or false, got {v!r}")
        return v
    if hint is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise w.err(where, f"{key} must be an integer, got {v!r}")
        return v
    if hint is float:
        return _number(w, where, key, v)
    if hint is str:
        if not isinstance(v, str):
            raise w.err(where, f"{key} must be a string, got {v!r}")
        return v
    return v


def _overrides(w: _Where, table_name: str, cls: type, table: Any) -> dict[str, Any]:
    where = f"[{table_name}]"
    if not isinstance(table, dict):
        raise w.err(where, "must be a table")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    out: dict[str, Any] = {}
    for k, v in table.items():
        if k not in names:
            raise w.err(where, f"unknown key {k!r} (allowed: {', '.join(names)})")
        out[k] = _coerce(w, where, k, hints[k], v)
    return out


def load_design_creature(design_path: str, base: Path, ref: str, sidecar: str | None) -> Creature:
    """The creature a DESIGN.toml names: a built-in name, or a .glb with its TOML sidecar.

    ``ref`` and ``sidecar`` are the file's ``creature`` and ``sidecar`` values, relative paths
    resolved against ``base`` (the file's directory). Errors are :class:`DesignSpecError`
    prefixed with ``design_path``.
    """
    return _load_creature(_Where(design_path), base, ref, sidecar)


def _load_creature(w: _Where, base: Path, ref: str, sidecar: str | None) -> Creature:
    from puppetry.creatures import NAMES, load_creature

    if ref in NAMES:
        if sidecar is not None:
            raise w.err("", f"sidecar is only for a .glb creature, not the built-in {ref!r}")
        return load_creature(ref)
    if not ref.lower().endswith((".glb", ".gltf")):
        raise w.err(
            "", f"creature {ref!r} is neither a built-in creature ({', '.join(NAMES)}) nor a .glb file"
        )
    from puppetry.rig.sidecar import load_creature as load_glb
    from puppetry.rig.sidecar import sidecar_path_for

    glb = (base / ref).resolve()
    if not glb.is_file():
        raise w.err("", f"creature file {glb} does not exist")
    sc = (base / sidecar).resolve() if sidecar is not None else sidecar_path_for(glb)
    if not sc.is_file():
        raise w.err("", f"creature sidecar {sc} does not exist (set `sidecar = ...`)")
    try:
        return load_glb(glb, sc)
    except (ValueError, OSError, KeyError) as exc:
        raise w.err("", f"cannot load creature {ref!r}: {exc}") from None


def _parse_take(
    w: _Where, base: Path, i: int, t: Any, creature: Creature
) -> TakeSpec:
    where = f"[[take]] #{i + 1}"
    if not isinstance(t, dict):
        raise w.err(where, "must be a table")
    _check_keys(w, where, t, TAKE_KEYS)
    for k in ("file", "mimics"):
        if k not in t:
            raise w.err(where, f"missing key {k!r}")
        if not isinstance(t[k], str) or not t[k]:
            raise w.err(where, f"{k} must be a non-empty string")
    file = (base / t["file"]).resolve()
    if not file.is_file():
        raise w.err(where, f"take file {file} does not exist")
    mimics = t["mimics"].strip()
    kind = mimics.split(":", 1)[0]
    cycles = [c.name for c in creature.cycles]
    if kind == "cycle":
        name = mimics.split(":", 1)[1] if ":" in mimics else ""
        if name not in cycles:
            raise w.err(
                where,
                f"mimics {mimics!r}: creature {creature.name!r} has no cycle {name!r} "
                f"(cycles: {', '.join(cycles) or 'none'})",
            )
    elif mimics not in ("rom", "rest", "none"):
        raise w.err(
            where,
            f"mimics must be \"rom\", \"rest\", \"cycle:<name>\" (cycles: {', '.join(cycles)}) "
            f"or \"none\", got {mimics!r}",
        )
    dofs = None
    if "dofs" in t:
        if kind != "rom":
            raise w.err(where, "dofs is only for a ROM take")
        if not isinstance(t["dofs"], list) or not t["dofs"] or not all(isinstance(d, str) for d in t["dofs"]):
            raise w.err(where, "dofs must be a non-empty list of DOF names")
        unknown = [d for d in t["dofs"] if d not in creature.dof_names]
        if unknown:
            raise w.err(
                where, f"unknown DOF(s) {', '.join(map(repr, unknown))}; DOFs: {', '.join(creature.dof_names)}"
            )
        dofs = tuple(t["dofs"])
    start = _number(w, where, "start_s", t["start_s"]) if "start_s" in t else None
    end = _number(w, where, "end_s", t["end_s"]) if "end_s" in t else None
    if start is not None and start < 0:
        raise w.err(where, f"start_s must be >= 0, got {start}")
    if start is not None and end is not None and end <= start:
        raise w.err(where, f"end_s ({end}) must exceed start_s ({start})")
    peaks = None
    if "peaks" in t:
        if kind == "rest":
            raise w.err(where, "peaks make no sense for a rest take")
        if kind == "none":
            raise w.err(where, "peaks make no sense for a free-motion (mimics = \"none\") take")
        raw = t["peaks"]
        if not isinstance(raw, list) or not raw:
            raise w.err(where, "peaks must be a non-empty list of [take_s, clip_s] pairs")
        pairs = []
        for n, pair in enumerate(raw):
            if not isinstance(pair, list) or len(pair) != 2:
                raise w.err(where, f"peaks[{n}] must be a [take_s, clip_s] pair, got {pair!r}")
            pairs.append((_number(w, where, f"peaks[{n}][0]", pair[0]),
                          _number(w, where, f"peaks[{n}][1]", pair[1])))
        peaks = tuple(pairs)
    topic = t.get("topic", DEFAULT_TOPIC)
    if not isinstance(topic, str) or not topic:
        raise w.err(where, "topic must be a non-empty string")
    performer = t.get("performer")
    if performer is not None:
        if not isinstance(performer, str) or not performer.strip():
            raise w.err(where, "performer must be a non-empty string (the enrolled performer's name)")
        if kind not in ("cycle", "rest", "none"):
            raise w.err(where, f"a performer's take mimics a cycle, \"rest\" or \"none\", not {mimics!r}")
        if peaks is not None:
            raise w.err(where, "peaks make no sense for a performer's enrolment take (it is not warped)")
        performer = performer.strip()
    return TakeSpec(file, mimics, dofs, start, end, peaks, topic, i, performer)


def _check_performers(w: _Where, takes: list[TakeSpec]) -> None:
    designed = {t.mimics for t in takes if t.performer is None and t.kind == "cycle"}
    seen: dict[tuple[str, str], TakeSpec] = {}
    for t in takes:
        if t.performer is None:
            continue
        key = (t.performer, t.mimics)
        if key in seen and t.kind != "none":  # any number of free-motion takes
            raise w.err(t.label(), f"performer {t.performer!r} already has a {t.mimics!r} take: "
                                   f"{seen[key].label()}")
        seen[key] = t
        if t.kind == "cycle" and t.mimics not in designed:
            raise w.err(t.label(), f"the designer has no {t.mimics!r} take, so the classifier has no "
                                   "such class to enrol")
    for name in {t.performer for t in takes if t.performer is not None}:
        if (name, "rest") not in seen:
            raise w.err("", f"performer {name!r} has no rest take ([[take]] with performer = "
                            f"{name!r}, mimics = \"rest\"): their enrolment is seen through their "
                            "own calibration")
        if not any(p == name and m != "rest" for p, m in seen):
            raise w.err("", f"performer {name!r} has no cycle or none take to enrol (only a rest take)")


def _check_coverage(w: _Where, creature: Creature, all_takes: list[TakeSpec]) -> None:
    _check_performers(w, all_takes)
    takes = [t for t in all_takes if t.performer is None]
    roms = [t for t in takes if t.kind == "rom"]
    if creature.rom is None:
        raise w.err("", f"creature {creature.name!r} has no ROM clip to mimic")
    if not roms:
        raise w.err("", "no ROM take ([[take]] with mimics = \"rom\"): the direct mapping needs one")
    groups = dof_groups(creature.dofs)
    owner: dict[int, TakeSpec] = {}
    names = creature.dof_names
    for t in roms:
        wanted = set(range(len(groups))) if t.dofs is None else {
            g for g, grp in enumerate(groups) if any(names[i] in t.dofs for i in grp)
        }
        for g in wanted:
            if g in owner:
                grp = ", ".join(names[i] for i in groups[g])
                raise w.err(
                    t.label(), f"DOF group ({grp}) is already covered by {owner[g].label()}"
                )
            owner[g] = t
    missing = [names[i] for g, grp in enumerate(groups) if g not in owner for i in grp]
    if missing:
        raise w.err("", f"DOFs not covered by any ROM take: {', '.join(missing)}")
    seen: dict[str, TakeSpec] = {}
    for t in takes:
        if t.kind in ("rom", "none"):  # several free-motion takes are fine
            continue
        if t.mimics in seen:
            raise w.err(t.label(), f"{t.mimics!r} already has a take: {seen[t.mimics].label()}")
        seen[t.mimics] = t
    if not any(t.kind == "cycle" for t in takes):
        raise w.err("", "no cycle take ([[take]] with mimics = \"cycle:<name>\"): the classifier needs one")


def design_from_dict(doc: dict[str, Any], base_dir: str | Path, where: str = "DESIGN.toml") -> DesignSpec:
    """Parse a DESIGN document already read from TOML; paths resolve against ``base_dir``."""
    w = _Where(where)
    base = Path(base_dir)
    _check_keys(w, "", doc, TOP_KEYS)
    ref = doc.get("creature")
    if not isinstance(ref, str) or not ref:
        raise w.err("", "missing key 'creature' (a built-in name or a .glb path)")
    sidecar = doc.get("sidecar")
    if sidecar is not None and not isinstance(sidecar, str):
        raise w.err("", "sidecar must be a path string")
    designer = doc.get("designer", "designer")
    if not isinstance(designer, str) or not designer:
        raise w.err("", "designer must be a non-empty string")
    seed = doc.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise w.err("", f"seed must be a non-negative integer, got {seed!r}")
    creature = _load_creature(w, base, ref, sidecar)
    raw_takes = doc.get("take", [])
    if not isinstance(raw_takes, list) or not raw_takes:
        raise w.err("", "no [[take]] tables")
    takes = [_parse_take(w, base, i, t, creature) for i, t in enumerate(raw_takes)]
    _check_coverage(w, creature, takes)
    m_over = _overrides(w, "mapping", MappingConfig, doc.get("mapping", {}))
    c_over = _overrides(w, "classifier", ClassifierConfig, doc.get("classifier", {}))
    try:
        mcfg = MappingConfig(**m_over)
    except (TypeError, ValueError) as exc:
        raise w.err("[mapping]", str(exc)) from None
    try:
        ccfg = ClassifierConfig(**c_over)
    except (TypeError, ValueError) as exc:
        raise w.err("[classifier]", str(exc)) from None
    return DesignSpec(creature, ref, designer, takes, mcfg, ccfg, int(seed), None, c_over)


def load_design(path: str | Path) -> DesignSpec:
    """Read and check a DESIGN.toml (see the module docstring and docs/design-toml.md)."""
    p = Path(path)
    if not p.is_file():
        raise DesignSpecError(f"{p}: no such design file")
    try:
        doc = tomllib.loads(p.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise DesignSpecError(f"{p}: not valid TOML ({exc})") from None
    spec = design_from_dict(doc, p.parent, str(p))
    spec.path = p.resolve()
    return spec
