"""The input feature pool of paper Table 1: 187 features per marker, 2805 in all.

Per marker (each of the 15 joints of :mod:`puppetry.human`), 38 base features::

    abs_pos        3  absolute position, stack frame (metres)
    root_pos       3  root-coordinate position (kinematics.to_root: minus the torso, heading undone)
    root_dist      1  distance from the root (torso)
    parent_disp    3  displacement from the parent joint (marker minus parent), stack frame
    ground_height  1  y minus ``floor_y``
    parent_angle   1  joint angle at the parent marker (radians, see below)
    ee_disp[e]    15  displacement from each of the 5 end effectors e (marker minus e), stack frame
    ee_dist[e]     5  distance from each end effector
    vel            3  velocity of the absolute position (m/s, kinematics.derivatives: causal)
    acc            3  acceleration of the absolute position (m/s^2, same filter)

then ``sq`` (38) and ``exp`` (38) of each base feature, ``dot`` of each pair of the marker's 10
vector features (45) and ``prod`` of each pair of its 8 scalar features (28): 187.

Pool order is marker-major (markers in ``JOINTS`` order, 187 consecutive features each); inside
a marker: the 38 base features in the order above (end effectors in ``END_EFFECTORS`` order, axes
x, y, z), their 38 squares, their 38 exponentials, the 45 dot products, the 28 products (pairs
(i, j), i < j, in the order of the 10 vectors / 8 scalars listed above).

Name grammar (one name per feature, all unique; the marker is always the last ``[...]``)::

    term     := kind | kind "[" end_effector "]"          e.g. abs_pos, ee_disp[head]
    base     := term ["." axis] "[" marker "]"            e.g. abs_pos.x[left_hand],
                                                               ee_dist[head][left_hand]
    unary    := ("sq" | "exp") "(" base ")"                e.g. exp(root_pos.z[head])
    binary   := ("dot" | "prod") "(" term "," term ")" "[" marker "]"
                                                          e.g. dot(parent_disp,vel)[left_elbow],
                                                               prod(ground_height,ee_dist[head])[left_hand]

:meth:`FeaturePool.index` also accepts a binary name with its two terms swapped.

Decisions (the paper leaves these open; each is tested in ``tests/test_feature_pool.py``):

- **Parents** are ``puppetry.human.PARENT``. The root (torso) has no parent there; its parent here
  is the *pelvis*, the midpoint of the two hip joints (a virtual joint), so the root's
  ``parent_disp`` (pelvis -> torso) carries the lean of the lower spine instead of being zero.
- **Joint angle** at the parent ``q`` of marker ``m``: the angle (0..pi) between the bone
  ``q -> m`` and the parent's own bone ``parent(q) -> q``, i.e. 0 when the bone continues straight
  on (a straight elbow gives 0 for the hand; a bent knee gives the knee flexion for the foot). For
  the children of the root (neck, hips) the parent's own bone is pelvis -> torso. For the root
  itself the reference is the up axis (+y): its angle is the lean of pelvis -> torso from
  vertical. Computed as atan2(|a x b|, a . b), which stays finite for a zero-length bone.
- **Frames**: ``abs_pos``, ``parent_disp``, ``ee_disp``, ``vel``, ``acc`` are in the stack's
  absolute frame (x = performer's right when facing the sensor, y up, z away from the sensor);
  ``root_pos`` is in the heading-normalised root frame. The AO axis of a per-axis feature (and
  of its square and exponential) is x/y/z of that feature's frame; distances, angles, heights,
  dot and scalar products have no axis.
- **Dot products** are taken between the geometric vectors in one frame, the absolute one: for
  ``root_pos`` that is the marker's offset from the root *before* the heading rotation. (Mixing
  a heading-rotated vector with an absolute one would make a dot product that depends on the
  performer's heading in a meaningless way.) ``dot(root_pos, parent_disp)`` is then invariant to
  the performer's heading, as a dot product of two body-fixed vectors should be.
- **Exponentials** clip their argument to ``[-exp_clip, exp_clip]`` (default
  :data:`EXP_CLIP` = 10, so at most e^10 ~ 2.2e4): positions (a few metres) and velocities are
  unaffected in practice, while a jittery acceleration of hundreds of m/s^2 cannot overflow or
  dwarf every other feature.
- **Degenerate features** are kept so the count matches the paper, and flagged
  ``constant=True``: the displacement/distance of an end effector from itself, ``root_pos`` and
  ``root_dist`` of the root (identically zero), and every square, exponential, dot or product
  of one of those. The design phase should skip them (their standard deviation is 0).
- **Velocity and acceleration** are the causal filtered derivatives of
  :func:`puppetry.features.kinematics.derivatives`; the first ``window - 1`` frames use the first
  frame as history (a performer at rest before the take), exactly as the runtime ring buffer of
  :class:`CompiledFeatures` starts after :meth:`CompiledFeatures.reset`.
- **Mirror** (:meth:`FeaturePool.mirror`, :meth:`FeaturePool.mirror_sign`): the x-mirror maps a
  body to ``(-x, y, z)`` with left and right joints swapped. Feature i maps to the same kind on
  the mirrored marker / end effector; x components flip sign (sign -1), squares, dot products,
  distances, angles, heights and products are unchanged (+1). ``exp`` of an x component has no
  sign relation (its mirror is exp(-x) = 1/f): :meth:`FeaturePool.mirror_sign` gives **0** for
  those 150 features and :meth:`FeaturePool.mirror_reciprocal` flags them.
- Missing markers (NaN positions) propagate NaN; the caller extrapolates them first (paper §5)
  or resets the compiled evaluator after a tracking loss.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from puppetry.features import kinematics
from puppetry.human import END_EFFECTORS, INDEX, JOINTS, MIRROR, NUM_JOINTS, PARENT_INDEX, ROOT

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

#: Default bound of the exponential's argument (see the module docstring).
EXP_CLIP = 10.0
#: Features per marker and in the pool (paper Table 1).
PER_MARKER = 187
POOL_SIZE = PER_MARKER * NUM_JOINTS
#: Version of :meth:`CompiledFeatures.spec`'s layout.
SPEC_VERSION = 1

AXES = ("x", "y", "z")
_AXIS_VEC = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}

# -- the per-marker base terms (Table 1 order) ---------------------------------------------------
# Each term is (name, kind, end effector or None, is_vector).
_TERMS: tuple[tuple[str, str, str | None, bool], ...] = (
    ("abs_pos", "abs_pos", None, True),
    ("root_pos", "root_pos", None, True),
    ("root_dist", "root_dist", None, False),
    ("parent_disp", "parent_disp", None, True),
    ("ground_height", "ground_height", None, False),
    ("parent_angle", "parent_angle", None, False),
    *((f"ee_disp[{e}]", "ee_disp", e, True) for e in END_EFFECTORS),
    *((f"ee_dist[{e}]", "ee_dist", e, False) for e in END_EFFECTORS),
    ("vel", "vel", None, True),
    ("acc", "acc", None, True),
)
_VECTOR_TERMS = tuple(t for t in _TERMS if t[3])
_SCALAR_TERMS = tuple(t for t in _TERMS if not t[3])
assert len(_VECTOR_TERMS) == 10 and len(_SCALAR_TERMS) == 8
BASE_KINDS: tuple[str, ...] = tuple(dict.fromkeys(t[1] for t in _TERMS))

_EE_INDEX = np.array([INDEX[e] for e in END_EFFECTORS], dtype=np.intp)
_ROOT = INDEX[ROOT]
_PELVIS = NUM_JOINTS  # index of the virtual pelvis joint in the extended (16-joint) array
_LHIP, _RHIP = INDEX["left_hip"], INDEX["right_hip"]
#: Parent of each joint in the extended array: PARENT_INDEX with the root's parent = pelvis.
_PARENT_EXT = np.array([_PELVIS if p < 0 else p for p in PARENT_INDEX], dtype=np.intp)

# -- internal block layout of the per-frame base table -------------------------------------------
# Every evaluator first fills a (T, _NB) table of base quantities for all markers, block by block,
# then gathers/combines columns. "root_rel" (offset from the root in the absolute frame) is not a
# pool feature: it is the root_pos vector that dot products use (see the module docstring).
_BLOCK_WIDTH: dict[str, int] = {
    "root_rel": 3,  # first: root_dist is computed from it
    "abs_pos": 3,
    "root_pos": 3,
    "root_dist": 1,
    "parent_disp": 3,
    "ground_height": 1,
    "parent_angle": 1,
    "ee_disp": 3 * len(END_EFFECTORS),
    "ee_dist": len(END_EFFECTORS),
    "vel": 3,
    "acc": 3,
}
_BLOCK_OFFSET: dict[str, int] = {}
_off = 0
for _k, _w in _BLOCK_WIDTH.items():
    _BLOCK_OFFSET[_k] = _off
    _off += _w * NUM_JOINTS
_NB = _off
del _off, _k, _w
#: Blocks each block needs computed first.
_BLOCK_DEPS: dict[str, tuple[str, ...]] = {"root_dist": ("root_rel",), "ee_dist": ("ee_disp",)}
_BLOCK_ORDER = tuple(_BLOCK_WIDTH)


def _col(block: str, marker: int, ee: int = 0, comp: int = 0) -> int:
    """Column of the base table holding ``block`` for ``marker`` (end effector, component)."""
    w = _BLOCK_WIDTH[block]
    if block == "ee_disp":
        return _BLOCK_OFFSET[block] + marker * w + ee * 3 + comp
    if block == "ee_dist":
        return _BLOCK_OFFSET[block] + marker * w + ee
    return _BLOCK_OFFSET[block] + marker * w + comp


def _term_cols(term: tuple[str, str, str | None, bool], marker: int, for_dot: bool = False) -> list[int]:
    """Base-table columns of one term of one marker (3 for a vector, 1 for a scalar)."""
    _, kind, ee, vec = term
    block = "root_rel" if (for_dot and kind == "root_pos") else kind
    e = END_EFFECTORS.index(ee) if ee is not None else 0
    if vec:
        return [_col(block, marker, e, c) for c in range(3)]
    return [_col(block, marker, e)]


def _term_is_zero(term: tuple[str, str, str | None, bool], marker: str) -> bool:
    """Whether a base term of ``marker`` is identically zero by construction."""
    _, kind, ee, _ = term
    if kind in ("ee_disp", "ee_dist"):
        return ee == marker
    if kind in ("root_pos", "root_dist"):
        return marker == ROOT
    return False


@dataclass(frozen=True)
class FeatureDef:
    """One input feature of the pool.

    Attributes:
        index: position in the pool (0..2804).
        name: unique readable name (grammar in the module docstring).
        kind: base kind (``abs_pos``, ``root_pos``, ``root_dist``, ``parent_disp``,
            ``ground_height``, ``parent_angle``, ``ee_disp``, ``ee_dist``, ``vel``, ``acc``) or
            ``sq``, ``exp``, ``dot``, ``prod``.
        base: the base kind for base/sq/exp features; ``"<kind>*<kind>"`` for dot/prod (end
            effectors omitted, e.g. ``ee_disp*vel``; see ``terms`` for them).
        marker: joint name (``puppetry.human.JOINTS``).
        axis: ``"x"``, ``"y"``, ``"z"`` (AO axis) or None.
        constant: identically constant by construction (skip it in design).
        terms: the base terms involved, with end effectors (``("ee_disp[head]",)``,
            ``("parent_disp", "vel")``).
    """

    index: int
    name: str
    kind: str
    base: str
    marker: str
    axis: str | None
    constant: bool = False
    terms: tuple[str, ...] = field(default=())

    @property
    def end_effectors(self) -> tuple[str, ...]:
        """End effectors named by this feature's terms (empty for most kinds)."""
        return tuple(t[t.index("[") + 1 : -1] for t in self.terms if "[" in t)


@dataclass(frozen=True)
class _Plan:
    """Precomputed index arrays to evaluate a list of features (see :func:`_make_plan`)."""

    blocks: tuple[str, ...]  # base-table blocks to compute, in dependency order
    need_derivs: bool
    # columns of the concatenated value row [raw | sq | exp | dot | prod]:
    raw: IntArray
    sq: IntArray
    ex: IntArray
    dot_a: IntArray  # (n, 3)
    dot_b: IntArray
    prod_a: IntArray
    prod_b: IntArray
    order: IntArray  # output k = concatenated column order[k]


def _ensure_blocks(blocks: set[str]) -> tuple[str, ...]:
    todo = set(blocks)
    for b in list(todo):
        todo.update(_BLOCK_DEPS.get(b, ()))
    return tuple(b for b in _BLOCK_ORDER if b in todo)


class FeaturePool:
    """All 2805 input features (paper Table 1) and their batch evaluator.

    Args:
        fps: sample rate of the positions (Hz), for velocity and acceleration units.
        window: derivative window in frames (:func:`kinematics.derivatives`).
        floor_y: floor height in the stack frame (ground height = y - floor_y).
        exp_clip: the exponential's argument is clipped to ``[-exp_clip, exp_clip]``.
    """

    def __init__(
        self,
        fps: float = 30.0,
        window: int = kinematics.DEFAULT_WINDOW,
        floor_y: float = -1.0,
        exp_clip: float = EXP_CLIP,
    ) -> None:
        if not (np.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be positive, got {fps}")
        if not (np.isfinite(exp_clip) and exp_clip > 0):
            raise ValueError(f"exp_clip must be positive, got {exp_clip}")
        kinematics.derivative_weights(window)  # validates the window
        self.fps = float(fps)
        self.window = int(window)
        self.floor_y = float(floor_y)
        self.exp_clip = float(exp_clip)
        self.defs: list[FeatureDef] = []
        # per feature: ("raw"|"sq"|"exp", [col]) or ("dot"|"prod", cols_a, cols_b)
        self._src: list[tuple[str, list[int], list[int]]] = []
        self._mirror_key: list[tuple[Any, ...]] = []
        self._build()
        self.names: list[str] = [d.name for d in self.defs]
        self.size: int = len(self.defs)
        self._by_name = {n: i for i, n in enumerate(self.names)}
        if len(self._by_name) != self.size:
            raise AssertionError("feature names are not unique")  # construction bug
        self._mirror, self._mirror_sign = self._build_mirror()
        self._full_plan = _make_plan(self, np.arange(self.size, dtype=np.intp))

    # -- construction ------------------------------------------------------------------------

    def _add(self, d: FeatureDef, src: tuple[str, list[int], list[int]], key: tuple[Any, ...]) -> None:
        self.defs.append(d)
        self._src.append(src)
        self._mirror_key.append(key)

    def _build(self) -> None:
        for mi, marker in enumerate(JOINTS):
            # (name, term, axis, col, constant) of the 38 base features
            base: list[tuple[str, tuple[str, str, str | None, bool], str | None, int, bool]] = []
            for term in _TERMS:
                cols = _term_cols(term, mi)
                zero = _term_is_zero(term, marker)
                if term[3]:
                    for c, axis in enumerate(AXES):
                        base.append((f"{term[0]}.{axis}[{marker}]", term, axis, cols[c], zero))
                else:
                    base.append((f"{term[0]}[{marker}]", term, None, cols[0], zero))
            for name, term, ax, col, zero in base:
                self._add(
                    FeatureDef(len(self.defs), name, term[1], term[1], marker, ax, zero, (term[0],)),
                    ("raw", [col], []),
                    ("raw", term[1], term[2], ax, marker),
                )
            for op in ("sq", "exp"):
                for name, term, ax, col, zero in base:
                    self._add(
                        FeatureDef(
                            len(self.defs), f"{op}({name})", op, term[1], marker, ax, zero, (term[0],)
                        ),
                        (op, [col], []),
                        (op, term[1], term[2], ax, marker),
                    )
            for op, terms in (("dot", _VECTOR_TERMS), ("prod", _SCALAR_TERMS)):
                for i in range(len(terms)):
                    for j in range(i + 1, len(terms)):
                        ta, tb = terms[i], terms[j]
                        zero = _term_is_zero(ta, marker) or _term_is_zero(tb, marker)
                        self._add(
                            FeatureDef(
                                len(self.defs),
                                f"{op}({ta[0]},{tb[0]})[{marker}]",
                                op,
                                f"{ta[1]}*{tb[1]}",
                                marker,
                                None,
                                zero,
                                (ta[0], tb[0]),
                            ),
                            (op, _term_cols(ta, mi, op == "dot"), _term_cols(tb, mi, op == "dot")),
                            (op, frozenset({(ta[1], ta[2]), (tb[1], tb[2])}), None, None, marker),
                        )
        assert len(self.defs) == POOL_SIZE

    def _build_mirror(self) -> tuple[IntArray, FloatArray]:
        def mir(e: str | None) -> str | None:
            return None if e is None else MIRROR[e]

        where = {k: i for i, k in enumerate(self._mirror_key)}
        idx = np.empty(self.size, dtype=np.intp)
        sign = np.ones(self.size)
        for i, (op, kind, ee, ax, marker) in enumerate(self._mirror_key):
            key: tuple[Any, ...]
            if op in ("dot", "prod"):
                key = (op, frozenset((k, mir(e)) for k, e in kind), None, None, MIRROR[marker])
            else:
                key = (op, kind, mir(ee), ax, MIRROR[marker])
            idx[i] = where[key]
            if ax == "x":
                sign[i] = {"raw": -1.0, "sq": 1.0, "exp": 0.0}[op]
        return idx, sign

    # -- lookup ------------------------------------------------------------------------------

    def index(self, name: str) -> int:
        """Pool index of a feature name; KeyError naming close matches otherwise.

        A ``dot``/``prod`` name with its two terms in the other order is accepted too.
        """
        i = self._by_name.get(name)
        if i is not None:
            return i
        swapped = _swap_binary(name)
        if swapped is not None and swapped in self._by_name:
            return self._by_name[swapped]
        close = difflib.get_close_matches(name, self.names, n=5, cutoff=0.6)
        hint = f"; close matches: {', '.join(close)}" if close else ""
        raise KeyError(f"no feature named {name!r}{hint}")

    def indices(self, names_or_indices: Iterable[str | int] | NDArray[Any]) -> IntArray:
        """Pool indices of a mixed list of names and indices (order kept)."""
        out = []
        for x in names_or_indices:
            if isinstance(x, str):
                out.append(self.index(x))
            else:
                i = int(x)
                if not 0 <= i < self.size:
                    raise IndexError(f"feature index {i} out of range 0..{self.size - 1}")
                out.append(i)
        return np.asarray(out, dtype=np.intp)

    def marker_indices(self, marker: str) -> IntArray:
        """Pool indices of the 187 features of one marker."""
        if marker not in INDEX:
            raise KeyError(f"no marker {marker!r}; markers: {', '.join(JOINTS)}")
        start = INDEX[marker] * PER_MARKER
        return np.arange(start, start + PER_MARKER, dtype=np.intp)

    def axis_vectors(self) -> FloatArray:
        """(P, 3): the unit AO axis of each feature, zeros for a feature without an axis."""
        out = np.zeros((self.size, 3))
        for d in self.defs:
            if d.axis is not None:
                out[d.index] = _AXIS_VEC[d.axis]
        return out

    def constant_mask(self) -> NDArray[np.bool_]:
        """(P,) True for the features flagged constant by construction."""
        return np.array([d.constant for d in self.defs], dtype=bool)

    def mirror(self) -> IntArray:
        """(P,) index of each feature's left/right mirror (same kind, mirrored marker/end effector).

        Midline features of a midline marker map to themselves.
        """
        return self._mirror.copy()

    def mirror_sign(self) -> FloatArray:
        """(P,) sign s with ``f(mirrored body)[mirror[i]] == s[i] * f(body)[i]``.

        -1 for x components, +1 for everything else, **0** for ``exp`` of an x component, which
        no sign relates to its mirror (it is the reciprocal; see :meth:`mirror_reciprocal`).
        """
        return self._mirror_sign.copy()

    def mirror_reciprocal(self) -> NDArray[np.bool_]:
        """(P,) True where ``f(mirrored body)[mirror[i]] == 1 / f(body)[i]`` (exp of an x part)."""
        return self._mirror_sign == 0.0

    # -- evaluation --------------------------------------------------------------------------

    def evaluate(self, positions: FloatArray) -> FloatArray:
        """All features of a take: positions (T, 15, 3) -> (T, 2805) float64."""
        p = _check_positions(positions)
        return _run_plan(self, self._full_plan, p, self._derivs(p))

    def evaluate_subset(
        self, positions: FloatArray, indices: Iterable[str | int] | NDArray[Any]
    ) -> FloatArray:
        """Some features of a take: (T, 15, 3) -> (T, K), computing only what they need."""
        p = _check_positions(positions)
        plan = _make_plan(self, self.indices(indices))
        return _run_plan(self, plan, p, self._derivs(p) if plan.need_derivs else None)

    def _derivs(self, p: FloatArray) -> tuple[FloatArray, FloatArray]:
        return kinematics.derivatives(p, self.fps, self.window)

    def compile(self, names_or_indices: Iterable[str | int] | NDArray[Any]) -> CompiledFeatures:
        """A per-frame evaluator of the selected features (order kept)."""
        return CompiledFeatures(self, self.indices(names_or_indices))

    def spec(self) -> dict[str, Any]:
        """The pool's parameters as plain data."""
        return {
            "fps": self.fps,
            "window": self.window,
            "floor_y": self.floor_y,
            "exp_clip": self.exp_clip,
        }


def _swap_binary(name: str) -> str | None:
    """``op(a,b)[m]`` -> ``op(b,a)[m]``; None if ``name`` is not of that shape."""
    for op in ("dot(", "prod("):
        if name.startswith(op) and ")[" in name:
            inner, rest = name[len(op) :].split(")[", 1)
            parts = inner.split(",")
            if len(parts) == 2:
                return f"{op}{parts[1]},{parts[0]})[{rest}"
    return None


def _check_positions(positions: FloatArray) -> FloatArray:
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 3 or p.shape[1:] != (NUM_JOINTS, 3):
        raise ValueError(f"positions must have shape (T, {NUM_JOINTS}, 3), got {p.shape}")
    return p


def _make_plan(pool: FeaturePool, indices: IntArray) -> _Plan:
    groups: dict[str, list[int]] = {k: [] for k in ("raw", "sq", "exp", "dot", "prod")}
    cols: dict[str, tuple[list[Any], list[Any]]] = {k: ([], []) for k in groups}
    for k, i in enumerate(indices):
        op, a, b = pool._src[int(i)]
        groups[op].append(k)
        if op == "dot":
            cols[op][0].append(a)
            cols[op][1].append(b)
        elif op == "prod":
            cols[op][0].append(a[0])
            cols[op][1].append(b[0])
        else:
            cols[op][0].append(a[0])
    used: set[int] = set()
    for op in groups:
        for c in cols[op][0] + cols[op][1]:
            used.update(np.atleast_1d(c).tolist())
    blocks = {b for b in _BLOCK_ORDER for c in used if _BLOCK_OFFSET[b] <= c < _BLOCK_OFFSET[b] + _BLOCK_WIDTH[b] * NUM_JOINTS}
    pos = np.concatenate([np.asarray(groups[op], dtype=np.intp) for op in groups])
    order = np.empty(len(indices), dtype=np.intp)
    order[pos] = np.arange(len(indices), dtype=np.intp)

    def arr(x: list[Any], shape: tuple[int, ...]) -> IntArray:
        return np.asarray(x, dtype=np.intp).reshape(shape)

    return _Plan(
        blocks=_ensure_blocks(blocks),
        need_derivs=bool(blocks & {"vel", "acc"}),
        raw=arr(cols["raw"][0], (-1,)),
        sq=arr(cols["sq"][0], (-1,)),
        ex=arr(cols["exp"][0], (-1,)),
        dot_a=arr(cols["dot"][0], (-1, 3)),
        dot_b=arr(cols["dot"][1], (-1, 3)),
        prod_a=arr(cols["prod"][0], (-1,)),
        prod_b=arr(cols["prod"][1], (-1,)),
        order=order,
    )


def _norm3(v: FloatArray) -> FloatArray:
    """Euclidean norm over the last axis (size 3), elementwise so every shape rounds alike."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    return np.sqrt(x * x + y * y + z * z)


def _fill_base(
    pool: FeaturePool,
    blocks: tuple[str, ...],
    p: FloatArray,
    derivs: tuple[FloatArray, FloatArray] | None,
) -> FloatArray:
    """The (T, _NB) base table with the listed blocks filled (others zero).

    Only elementwise numpy operations and the shared kinematics helpers, so a batch of T frames
    and a single frame give the same numbers (the batch/compiled agreement relies on it).
    """
    t = p.shape[0]
    out = np.zeros((t, _NB))

    def put(block: str, value: FloatArray) -> None:
        o = _BLOCK_OFFSET[block]
        out[:, o : o + _BLOCK_WIDTH[block] * NUM_JOINTS] = value.reshape(t, -1)

    for b in blocks:
        if b == "abs_pos":
            put(b, p)
        elif b == "root_rel":
            put(b, p - p[:, _ROOT : _ROOT + 1, :])
        elif b == "root_pos":
            put(b, kinematics.to_root(p))
        elif b == "root_dist":
            o = _BLOCK_OFFSET["root_rel"]
            put(b, _norm3(out[:, o : o + 3 * NUM_JOINTS].reshape(t, NUM_JOINTS, 3)))
        elif b == "parent_disp":
            put(b, p - _extended(p)[:, _PARENT_EXT, :])
        elif b == "ground_height":
            put(b, p[:, :, 1] - pool.floor_y)
        elif b == "parent_angle":
            put(b, _parent_angle(p))
        elif b == "ee_disp":
            put(b, p[:, :, None, :] - p[:, None, _EE_INDEX, :])
        elif b == "ee_dist":
            o = _BLOCK_OFFSET["ee_disp"]
            d = out[:, o : o + _BLOCK_WIDTH["ee_disp"] * NUM_JOINTS]
            put(b, _norm3(d.reshape(t, NUM_JOINTS, len(END_EFFECTORS), 3)))
        elif b in ("vel", "acc"):
            assert derivs is not None
            put(b, derivs[0] if b == "vel" else derivs[1])
        else:  # pragma: no cover - the block list is closed
            raise AssertionError(b)
    return out


def _extended(p: FloatArray) -> FloatArray:
    """(T, 16, 3): the 15 joints plus the virtual pelvis (hip midpoint) at index 15."""
    pelvis = 0.5 * (p[:, _LHIP, :] + p[:, _RHIP, :])
    return np.concatenate([p, pelvis[:, None, :]], axis=1)


#: For each marker, the joint whose bone is the angle's reference: the marker's parent q, whose
#: bone is parent(q) -> q; -1 for the root (reference = up axis).
_GRAND_EXT = np.array([_PARENT_EXT[q] if q != _PELVIS else -1 for q in _PARENT_EXT], dtype=np.intp)


def _parent_angle(p: FloatArray) -> FloatArray:
    """(T, 15) the joint angle at each marker's parent (see the module docstring)."""
    e = _extended(p)
    bone = p - e[:, _PARENT_EXT, :]  # q -> m
    ref = np.empty_like(bone)
    has = _GRAND_EXT >= 0
    q = _PARENT_EXT[has]
    ref[:, has, :] = e[:, q, :] - e[:, _GRAND_EXT[has], :]  # parent(q) -> q
    ref[:, ~has, :] = (0.0, 1.0, 0.0)
    return _angle(bone, ref)


def _angle(a: FloatArray, b: FloatArray) -> FloatArray:
    """Angle (0..pi) between vectors on the last axis: atan2(|a x b|, a . b), finite for zeros."""
    # cross product by component gathers: (ay bz - az by, az bx - ax bz, ax by - ay bx)
    c = a[..., _P1] * b[..., _P2] - a[..., _P2] * b[..., _P1]
    c = c * c
    d = a * b
    return np.arctan2(
        np.sqrt(c[..., 0] + c[..., 1] + c[..., 2]), d[..., 0] + d[..., 1] + d[..., 2]
    )


_P1 = np.array([1, 2, 0], dtype=np.intp)
_P2 = np.array([2, 0, 1], dtype=np.intp)


def _run_plan(
    pool: FeaturePool,
    plan: _Plan,
    p: FloatArray,
    derivs: tuple[FloatArray, FloatArray] | None,
) -> FloatArray:
    """Evaluate a plan on positions (T, 15, 3) -> (T, K)."""
    base = _fill_base(pool, plan.blocks, p, derivs)
    parts = []
    if plan.raw.size:
        parts.append(base[:, plan.raw])
    if plan.sq.size:
        v = base[:, plan.sq]
        parts.append(v * v)
    if plan.ex.size:
        parts.append(np.exp(np.minimum(np.maximum(base[:, plan.ex], -pool.exp_clip), pool.exp_clip)))
    if plan.dot_a.size:
        a, b = base[:, plan.dot_a], base[:, plan.dot_b]  # (T, n, 3)
        parts.append(a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2])
    if plan.prod_a.size:
        parts.append(base[:, plan.prod_a] * base[:, plan.prod_b])
    if not parts:
        return np.zeros((p.shape[0], 0))
    cat = np.concatenate(parts, axis=1) if len(parts) > 1 else parts[0]
    return cat[:, plan.order]


# -- the per-frame evaluator ---------------------------------------------------------------------
# The compiled evaluator does not fill whole blocks: it computes only the base columns its features
# use, straight from one "extended" row per frame (the 45 coordinates, the pelvis and constants),
# with the same elementwise formulas as the batch path so both give the same numbers.
_EXT_PELVIS = 3 * NUM_JOINTS  # pelvis x, y, z at 45..47 (= 3 * _PELVIS)
_EXT_ZERO = _EXT_PELVIS + 3
_EXT_ONE = _EXT_ZERO + 1
_EXT_FLOOR = _EXT_ZERO + 2
_EXT_SIZE = _EXT_ZERO + 3
_LH3 = slice(3 * _LHIP, 3 * _LHIP + 3)
_RH3 = slice(3 * _RHIP, 3 * _RHIP + 3)
#: Offsets of the left/right hip and shoulder in the extended row (kinematics.heading's inputs).
_YAW_AT = tuple(3 * INDEX[j] for j in ("left_hip", "right_hip", "left_shoulder", "right_shoulder"))


def _decode_col(c: int) -> tuple[str, int, int, int]:
    """Base-table column -> (block, marker, end effector index, component)."""
    for b in _BLOCK_ORDER:
        o, w = _BLOCK_OFFSET[b], _BLOCK_WIDTH[b]
        if o <= c < o + w * NUM_JOINTS:
            m, r = divmod(c - o, w)
            if b == "ee_disp":
                return b, m, r // 3, r % 3
            if b == "ee_dist":
                return b, m, r, 0
            return b, m, 0, r
    raise AssertionError(c)


class _FramePlan:
    """Index arrays for one frame: base columns in groups, then sq/exp/dot/prod on the slots."""

    def __init__(self, plan: _Plan) -> None:
        cols = sorted(
            set(plan.raw.tolist())
            | set(plan.sq.tolist())
            | set(plan.ex.tolist())
            | set(plan.dot_a.ravel().tolist())
            | set(plan.dot_b.ravel().tolist())
            | set(plan.prod_a.tolist())
            | set(plan.prod_b.tolist())
        )
        # Every base quantity except the derivatives starts from coordinate differences
        # ext[i] - ext[j]; one gather computes all of them, and each group slices its part.
        # Per group: the (i, j) pairs of its differences and the base columns it yields.
        pairs: dict[str, list[tuple[int, int]]] = {g: [] for g in ("lin", "dist", "rel", "ang_a", "ang_b")}
        out_cols: dict[str, list[int]] = {g: [] for g in ("lin", "dist", "rel", "ang", "der")}
        rp: list[tuple[int, int]] = []  # root_pos (marker, component)
        der: list[tuple[int, int]] = []  # (0 = vel / 1 = acc, coordinate 0..44)

        def vec(i: int, j: int) -> list[tuple[int, int]]:
            """The three coordinate differences joint i minus joint j."""
            return [(3 * i + k, 3 * j + k) for k in range(3)]

        for c in cols:
            b, m, e, comp = _decode_col(c)
            x = 3 * m + comp
            lin = {
                "abs_pos": (x, _EXT_ZERO),
                "root_rel": (x, 3 * _ROOT + comp),
                "parent_disp": (x, 3 * int(_PARENT_EXT[m]) + comp),
                "ground_height": (3 * m + 1, _EXT_FLOOR),
                "ee_disp": (x, 3 * int(_EE_INDEX[e]) + comp),
            }
            if b in lin:
                pairs["lin"].append(lin[b])
                out_cols["lin"].append(c)
            elif b in ("root_dist", "ee_dist"):
                pairs["dist"] += vec(m, _ROOT if b == "root_dist" else int(_EE_INDEX[e]))
                out_cols["dist"].append(c)
            elif b == "root_pos":
                rp.append((m, comp))
                out_cols["rel"].append(c)
            elif b == "parent_angle":
                q = int(_PARENT_EXT[m])
                pairs["ang_a"] += vec(m, q)
                if _GRAND_EXT[m] >= 0:
                    pairs["ang_b"] += vec(q, int(_GRAND_EXT[m]))
                else:  # the root: the reference is the up axis (0, 1, 0) - (0, 0, 0)
                    pairs["ang_b"] += [(_EXT_ZERO, _EXT_ZERO), (_EXT_ONE, _EXT_ZERO), (_EXT_ZERO, _EXT_ZERO)]
                out_cols["ang"].append(c)
            elif b in ("vel", "acc"):
                der.append((0 if b == "vel" else 1, x))
                out_cols["der"].append(c)
            else:  # pragma: no cover - the block list is closed
                raise AssertionError(b)

        def ia(x: list[int]) -> IntArray:
            return np.asarray(x, dtype=np.intp).reshape(-1)

        # root_pos: the offsets of the distinct markers, rotated; then a pick of (axis, marker)
        rp_markers = sorted({m for m, _ in rp})
        for m in rp_markers:
            pairs["rel"] += vec(m, _ROOT)
        flat = [pr for g in ("lin", "dist", "rel", "ang_a", "ang_b") for pr in pairs[g]]
        self.diff_i = ia([i for i, _ in flat])
        self.diff_j = ia([j for _, j in flat])
        bounds = np.cumsum([0] + [len(pairs[g]) for g in pairs]).tolist()
        self.lin, self.dist, self.rel, self.ang_a, self.ang_b = (
            slice(bounds[k], bounds[k + 1]) for k in range(5)
        )
        self.n_lin, self.n_dist, self.n_rel, self.n_ang = (
            len(pairs["lin"]), len(pairs["dist"]), len(rp_markers), len(pairs["ang_a"])
        )
        self.rp_pick = ia([k * len(rp_markers) + rp_markers.index(m) for m, k in rp])
        self.rp_markers = rp_markers
        # derivatives of the distinct coordinates (vel and acc of each), then a pick
        der_coords = sorted({x for _, x in der})
        self.der_x = ia(der_coords)
        self.der_pick = ia([k * len(der_coords) + der_coords.index(x) for k, x in der])
        lin_c, dist_c, rp_c, ang_c, der_c = (out_cols[g] for g in ("lin", "dist", "rel", "ang", "der"))
        # slot of each base column: groups concatenated in this order
        order_c = lin_c + dist_c + rp_c + ang_c + der_c
        slot = {c: k for k, c in enumerate(order_c)}
        n_slots = len(order_c)

        def sl(a: IntArray) -> IntArray:
            return np.vectorize(slot.__getitem__, otypes=[np.intp])(a) if a.size else a

        # final row = [slots | sq | exp | dot | prod]; output k = final[self.out[k]]
        self.sq, self.ex = sl(plan.sq), sl(plan.ex)
        self.dot_a, self.dot_b = sl(plan.dot_a), sl(plan.dot_b)
        self.prod_a, self.prod_b = sl(plan.prod_a), sl(plan.prod_b)
        n_derived = len(self.sq) + len(self.ex) + len(self.dot_a) + len(self.prod_a)
        # plan.order maps output k -> position in [raw | sq | exp | dot | prod]; raw features
        # read their slot directly, derived ones follow the slots in the final row
        src = np.concatenate([sl(plan.raw), n_slots + np.arange(n_derived, dtype=np.intp)])
        self.out = src[plan.order]
        self.need_heading = bool(rp_c)
        self.need_derivs = bool(der_c)


class CompiledFeatures:
    """The runtime evaluator: the selected features, one frame at a time.

    Keeps a ring buffer of the last ``window`` frames for velocity and acceleration. After
    :meth:`reset` the first frame stands in for the missing history, so stepping a take from reset
    reproduces :meth:`FeaturePool.evaluate` (to rounding: the same formulas, elementwise).
    Only the base quantities the selected features use are computed, from precomputed index
    arrays; a frame costs a few dozen small numpy operations whatever the selection.
    """

    def __init__(self, pool: FeaturePool, indices: IntArray) -> None:
        self.pool = pool
        self.indices = np.asarray(indices, dtype=np.intp)
        self.names: list[str] = [pool.names[i] for i in self.indices]
        self.size: int = len(self.names)
        self._fp = fp = _FramePlan(_make_plan(pool, self.indices))
        wv, wa = kinematics.derivative_weights(pool.window)
        # (W, 2, 1): velocity and acceleration weights of each buffered frame, oldest first.
        self._w = np.stack([wv, wa], axis=1)[:, :, None]
        self._buf = np.zeros((pool.window, len(fp.der_x)))
        self._ext = np.zeros(_EXT_SIZE)
        self._ext[_EXT_ONE] = 1.0
        self._ext[_EXT_FLOOR] = pool.floor_y
        self._fresh = True
        # One work row per frame, every group written in place (no per-frame lists or joins):
        #   [coordinate differences | dist | root_pos | angle | derivatives | sq | exp | dot | prod]
        # The differences start with the "lin" group, which are base columns themselves, so
        # _FramePlan's slot k (slots = lin, dist, root_pos, angle, derivatives, then the derived
        # values) sits at k for lin slots and k + (n_diff - n_lin) for the rest.
        n_diff, n_lin = len(fp.diff_i), fp.n_lin
        n_slots = n_lin + fp.n_dist // 3 + len(fp.rp_pick) + fp.n_ang // 3 + len(fp.der_pick)
        n_derived = len(fp.sq) + len(fp.ex) + len(fp.dot_a) + len(fp.prod_a)
        shift = n_diff - n_lin

        def at(a: IntArray) -> IntArray:
            return np.where(a < n_lin, a, a + shift).astype(np.intp)

        self._row = row = np.zeros(n_diff + (n_slots - n_lin) + n_derived)
        bounds = np.cumsum([n_diff, fp.n_dist // 3, len(fp.rp_pick), fp.n_ang // 3, len(fp.der_pick),
                            len(fp.sq), len(fp.ex), len(fp.dot_a), len(fp.prod_a)]).tolist()
        self._diff = row[: bounds[0]]
        (self._v_dist, self._v_rel, self._v_ang, self._v_der, self._v_sq, self._v_ex, self._v_dot,
         self._v_prod) = (row[bounds[k] : bounds[k + 1]] for k in range(8))
        self._sq, self._ex = at(fp.sq), at(fp.ex)
        self._dot_a, self._dot_b = at(fp.dot_a), at(fp.dot_b)
        self._prod_a, self._prod_b = at(fp.prod_a), at(fp.prod_b)
        self._out = at(fp.out)
        # root_pos: _FramePlan picks from [x of every marker, y ..., z ...]; the rotation here
        # gives (marker, axis) rows, so the pick is re-indexed.
        n_rm = fp.n_rel
        self._rp_pick = np.array([(k % n_rm) * 3 + k // n_rm for k in fp.rp_pick.tolist()], dtype=np.intp)
        # The virtual pelvis only when a difference reads it.
        pel = set(range(_EXT_PELVIS, _EXT_ZERO))
        self._need_pelvis = bool(pel & (set(fp.diff_i.tolist()) | set(fp.diff_j.tolist())))
        self._rot = np.eye(3)
        # (flat offset of the marker, axis) per root_pos value, when few enough for Python floats
        # to beat the small-array calls (about a dozen values).
        self._rp_py: list[tuple[int, int]] | None = None
        if 0 < len(fp.rp_pick) <= 12:
            markers = fp.rp_markers
            self._rp_py = [(3 * markers[k % n_rm], k // n_rm) for k in fp.rp_pick.tolist()]

    def reset(self) -> None:
        """Forget the history (a new performer, or after a tracking loss)."""
        self._fresh = True

    def step(self, positions: FloatArray) -> FloatArray:
        """Features of one frame: positions (15, 3) -> (K,) (a new array)."""
        p = np.asarray(positions, dtype=np.float64)
        if p.shape != (NUM_JOINTS, 3):
            raise ValueError(f"positions must have shape ({NUM_JOINTS}, 3), got {p.shape}")
        fp = self._fp
        if not self.size:
            return np.zeros(0)
        ext = self._ext
        ext[:_EXT_PELVIS] = p.reshape(-1)
        if self._need_pelvis:
            ext[_EXT_PELVIS:_EXT_ZERO] = 0.5 * (ext[_LH3] + ext[_RH3])
        row = self._row
        diff = self._diff
        ext.take(fp.diff_i, out=diff)
        diff -= ext.take(fp.diff_j)
        if fp.n_dist:
            self._v_dist[:] = _norm3(diff[fp.dist].reshape(-1, 3))
        if fp.n_rel:
            # kinematics.to_root for the selected markers: kinematics.heading's sums in Python
            # floats, then the heading undone: for a few markers in Python floats too (the
            # elementwise formulas of the batch path), for more by one (n, 3) x (3, 3) product.
            v = ext.tolist()
            lh, rh, ls, rs = _YAW_AT
            yaw = math.atan2(-((v[rh + 2] - v[lh + 2]) + (v[rs + 2] - v[ls + 2])), (v[rh] - v[lh]) + (v[rs] - v[ls]))
            c, s = math.cos(-yaw), math.sin(-yaw)
            if self._rp_py is not None:
                r3 = 3 * _ROOT
                rx0, ry0, rz0 = v[r3], v[r3 + 1], v[r3 + 2]
                vals = []
                for m3, comp in self._rp_py:
                    if comp == 1:
                        vals.append(v[m3 + 1] - ry0)
                    else:
                        rx, rz = v[m3] - rx0, v[m3 + 2] - rz0
                        vals.append(c * rx + s * rz if comp == 0 else (-s) * rx + c * rz)
                self._v_rel[:] = vals
            else:
                m = self._rot  # yaw_matrix(-yaw).T, as kinematics.to_root applies it
                m[0, 0] = c
                m[0, 2] = -s
                m[2, 0] = s
                m[2, 2] = c
                diff[fp.rel].reshape(-1, 3).dot(m).take(self._rp_pick, out=self._v_rel)
        if fp.n_ang:
            self._v_ang[:] = _angle(diff[fp.ang_a].reshape(-1, 3), diff[fp.ang_b].reshape(-1, 3))
        if fp.need_derivs:
            buf = self._buf
            if self._fresh:
                buf[:] = ext[fp.der_x]
            else:
                buf[:-1] = buf[1:]
                buf[-1] = ext[fp.der_x]
            # The sum of kinematics.derivatives, in its order (oldest first), vel and acc at once:
            # a reduction over the outer axis adds whole rows one after another (no pairwise
            # summation), so it rounds exactly like that loop.
            d = np.add.reduce(self._w * buf[:, None, :], axis=0)
            fps = self.pool.fps
            d[0] *= fps
            d[1] *= fps
            d[1] *= fps  # (acc * fps) * fps, as kinematics.derivatives rounds it
            d.take(fp.der_pick, out=self._v_der)
        self._fresh = False
        if self._sq.size:
            sq = row.take(self._sq)
            np.multiply(sq, sq, out=self._v_sq)
        if self._ex.size:
            lim = self.pool.exp_clip
            ex = row.take(self._ex)
            np.maximum(ex, -lim, out=ex)
            np.minimum(ex, lim, out=ex)
            np.exp(ex, out=self._v_ex)
        if self._dot_a.size:
            pr = row[self._dot_a] * row[self._dot_b]
            self._v_dot[:] = pr[:, 0] + pr[:, 1] + pr[:, 2]
        if self._prod_a.size:
            np.multiply(row.take(self._prod_a), row.take(self._prod_b), out=self._v_prod)
        return row.take(self._out)

    def spec(self) -> dict[str, Any]:
        """Plain data rebuilding this evaluator (:func:`compile_from_spec`), for profile files."""
        return {"version": SPEC_VERSION, "names": list(self.names), **self.pool.spec()}

    @classmethod
    def from_spec(cls, spec: Mapping[str, Any]) -> CompiledFeatures:
        """Rebuild from :meth:`spec` output."""
        return compile_from_spec(spec)


def compile_from_spec(spec: Mapping[str, Any]) -> CompiledFeatures:
    """Rebuild a :class:`CompiledFeatures` from its :meth:`CompiledFeatures.spec` (plain data)."""
    version = int(spec.get("version", SPEC_VERSION))
    if version != SPEC_VERSION:
        raise ValueError(f"feature spec version {version} is not supported (expected {SPEC_VERSION})")
    missing = [k for k in ("names", "fps", "window", "floor_y") if k not in spec]
    if missing:
        raise ValueError(f"feature spec lacks {', '.join(missing)}")
    names: Sequence[Any] = spec["names"]
    if isinstance(names, str) or not all(isinstance(n, str) for n in names):
        raise ValueError("feature spec 'names' must be a list of feature names")
    pool = _cached_pool(
        float(spec["fps"]),
        int(spec["window"]),
        float(spec["floor_y"]),
        float(spec.get("exp_clip", EXP_CLIP)),
    )
    return pool.compile(list(names))


_POOLS: dict[tuple[float, int, float, float], FeaturePool] = {}


def _cached_pool(fps: float, window: int, floor_y: float, exp_clip: float) -> FeaturePool:
    # Pools are immutable after construction, so sharing one per parameter set is safe.
    key = (fps, window, floor_y, exp_clip)
    if key not in _POOLS:
        _POOLS[key] = FeaturePool(fps, window, floor_y, exp_clip)
    return _POOLS[key]
