"""Direct feature mapping (paper section 4.2.1): sparse ``y_D = A x + b`` from the designer's takes.

For each active DOF ``y_i`` the input features ``x_j`` of the pool are scored by Eq. 1,

    E_ij = w1 E_MM + w2 E_AO + w3 E_SD + w4 E_ST,     w = (10, 2.5, 1, 10),

the best feature of the DOF's tagged marker is picked (error Ê), every feature with
``E < (1 + eps) Ê`` joins it, and the blend weights ``beta`` of the selected features come from
the QP of Eq. 6. Then ``A_ij = beta_ij a_ij`` and ``b_i = sum_j beta_ij b_ij``.

Inputs are frame-aligned pairs: the designer's ROM take's features with the creature's ROM clip,
and per cyclic clip the designer's mimic's features with the clip's DOF values (see
:func:`cycle_data_from_take`). Everything is vectorised over the features: one DOF costs a few
array passes over its ROM segment and its cycles, and a small QP.

Decisions where the paper is open (each is also written next to its code, and tested):

- **Extreme and rest frames** (x^l, x^u, x^r). In the DOF's own ROM segment, the DOF's values
  are normalised to s in [-1, 1] (0 at rest, +1 at upper, -1 at lower, each side scaled on its
  own, :func:`normalised_dof`); the frames with s within ``extreme_tolerance`` (0.05) of -1, +1
  and 0 are the lower, upper and rest frames, at least ``min_extreme_frames`` (3) each (the
  nearest ones if fewer qualify). Per side, because a range lopsided about rest (a knee from
  -0.05 to 1.1) would otherwise let the whole short side count as rest. The feature's value is
  the *median* over those frames: robust to jitter and to a dropped or swapped joint in a frame.
- **Units of E_MM and E_ST.** The paper divides the squared residuals by the DOF's range, which
  leaves E_MM in the DOF's units (radians, metres) and makes a translation DOF's errors 5-10x
  smaller than a rotation's. Default ``range_normalisation="squared"`` divides by the squared
  range instead, so both errors are scale-free (residuals as fractions of the range);
  ``"paper"`` keeps the paper's formula.
- **E_SD units.** ``exp(-sigma)`` of a raw standard deviation depends on the feature's units
  (a metre of hand motion and a m/s^2 of acceleration are not comparable; in millimetres every
  feature would score 0). Default ``sd_mode="kind_scale"``: sigma_j (over the DOF's ROM segment)
  is divided by the typical spread of features of the same (kind, base, axis): the median, over
  the pool's non-constant features of that group, of their standard deviation over the whole
  ROM take. A square or exponential uses its base feature's sigma (``sq(abs_pos.z)`` at 2.5 m
  from the sensor is 5x as spread as the z motion it reshapes). A feature that moves like a
  typical feature of its kind has sigma 1; one that only jitters has sigma near 0 and E_SD near
  1. ``"paper"`` uses the raw sigma of the feature itself.
- **E_AO frames.** y-hat_i is the first principal axis of the vertex displacements from the rest
  pose to the DOF's min and max poses, over the vertices that move (displacement above
  ``ao_vertex_threshold`` of the largest), *uncentred* (second moment), because the direction of
  movement is the mean of the displacements, not their spread (a jaw that only opens downwards
  has all displacements pointing down). Creature frame: y up, facing +z, creature's left at +x.
  The designer faces the sensor (the stack's -z) and mimics with the anatomically matching body
  part (DOF tags pair creature-left with performer-left), so the creature is the performer turned
  about y by 180 degrees: creature (x, y, z) -> performer (-x, y, -z) (:data:`CREATURE_TO_PERFORMER`).
  E_AO = 1 - |x-hat . y-hat| ignores signs, so only the axis permutation matters, and a mirror
  reading (creature facing the screen, copied as in a mirror) gives the same permutation: the
  decision is robust to that ambiguity.
- **E_ST over several cycles.** A DOF moved by several cycles (mask > 0) gets the mask-weighted
  mean over those cycles' frames of the per-cycle Eq. 5 terms, each cycle with its own (c, d).
- **Symmetry.** A DOF pair is scored jointly: the error of feature j for the pair is
  ``E_i(j) + E_i'(mirror(j))``; the pair's first pick comes from the first DOF's tagged marker
  and the partner takes the mirrored features (the partner's own line fit absorbs the mirror
  sign of x features). Each DOF then has its own QP.
- **Selection.** Additional features may come from any marker (Table 4: the mammoth's tail is
  driven by "distance from right hand to left hip"); ``select_from="tagged"`` restricts them to
  the tagged marker. Constant features and features whose three ROM points have no spread (a
  flat line fit) are never selected. At most ``max_features`` (8) are kept, lowest error first;
  the first pick is always kept.
- **ROM-consistency gate** (not in the paper; ``min_rom_correlation``, 0.8; 0 disables it).
  Three points are fitted by a line through almost anything: a jittering knee whose three
  medians happen to line up gets E_MM ~ 0 and a slope of -50, and Eq. 6, whose data are mostly
  those three points, then happily gives it all the weight (seen on the mammoth's trunk, where
  it cost a correlation of 0.3). A feature is eligible for a DOF only if |corr(x_j, y_i)| over
  the DOF's whole ROM segment reaches the gate; if no feature of the tagged marker does, the
  gate drops, for that DOF only, to 90 % of the best tagged feature's correlation.
- **Same-side rule** (not in the paper; ``lateral_same_side``). The ROM clip moves a symmetric
  pair together, so its data cannot tell ``ee_disp[right_hand].y[left_hip]`` from a left-side
  feature for a left DOF, and a right-hand wave then lifts the spider's left leg. A DOF tagged
  to a left (right) joint never takes a feature involving a right (left) joint (marker or end
  effector, read from the ``[joint]`` parts of the pool's names). Midline DOFs take anything.
- **Eq. 6.** The objective is the weighted sum of squares ``sum_k alpha_k (y^k - F_k beta)^2``
  (the extraction's ``|| sum_k ... ||^2`` is read as that), alpha = 1 for the rest pair, 0.3 for
  each extreme pair, 0.05 per cycle frame pair (of the cycles whose mask moves the DOF). Identical
  columns (features whose fitted lines coincide) are merged first. Solved by OSQP
  (eps 1e-7, polishing); the answer is accepted only if OSQP reports "solved", the constraints hold to 1e-6 and
  the objective is no worse than the best single feature (a vertex of the simplex, always
  feasible). Otherwise SLSQP; otherwise the best single feature. The report names the solver.
"""

from __future__ import annotations

import math
import re
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np
import scipy.optimize
import scipy.sparse as sp
from numpy.typing import NDArray

from puppetry.human import JOINTS
from puppetry.rig.model import Clip, Creature
from puppetry.rig.rom import dof_groups

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Creature axes to performer (stack) axes: the creature turned about y by 180 degrees.
CREATURE_TO_PERFORMER: FloatArray = np.diag([-1.0, 1.0, -1.0])


class FeatureDefLike(Protocol):
    """What the mapping reads of one feature definition of the pool."""

    name: str
    kind: str
    base: str
    marker: str
    axis: str | None
    constant: bool


class FeaturePoolLike(Protocol):
    """What the mapping needs of :class:`puppetry.features.pool.FeaturePool`."""

    @property
    def size(self) -> int: ...

    @property
    def names(self) -> list[str]: ...

    @property
    def defs(self) -> Any: ...  # sequence of FeatureDefLike

    def marker_indices(self, marker: str) -> Any: ...

    def axis_vectors(self) -> Any: ...

    def mirror(self) -> Any: ...


@dataclass(frozen=True)
class MappingConfig:
    """Weights and decisions of the direct feature mapping (defaults: the paper's numbers)."""

    w_mm: float = 10.0
    w_ao: float = 2.5
    w_sd: float = 1.0
    w_st: float = 10.0
    #: Selection threshold: every feature with E < (1 + epsilon) Ê.
    epsilon: float = 0.2
    #: Cap on the features blended per DOF (lowest error first; the first pick always kept).
    max_features: int = 8
    #: Where additional features may come from: any marker, or only the tagged one.
    select_from: Literal["any", "tagged"] = "any"
    #: Frames within this fraction of the DOF's range of an extreme (or of rest) count as it.
    extreme_tolerance: float = 0.05
    #: At least this many frames per extreme/rest (the nearest ones if fewer are in tolerance).
    min_extreme_frames: int = 3
    #: "squared": E_MM, E_ST divided by range^2 (scale-free); "paper": divided by the range.
    range_normalisation: Literal["squared", "paper"] = "squared"
    #: "kind_scale": sigma relative to the typical spread of its (kind, base); "paper": raw.
    sd_mode: Literal["kind_scale", "paper"] = "kind_scale"
    #: ROM-consistency gate (not in the paper; 0 disables it): a feature is eligible for a DOF
    #: only if |corr(x_j, y_i)| over the DOF's ROM segment reaches this. See the module docstring.
    min_rom_correlation: float = 0.8
    #: Same-side rule (not in the paper): a DOF tagged to a left (right) joint never takes a
    #: feature involving a right (left) joint. See the module docstring.
    lateral_same_side: bool = True
    #: Vertices whose displacement exceeds this fraction of the largest one define y-hat.
    ao_vertex_threshold: float = 0.1
    #: Eq. 6 importance weights.
    alpha_rest: float = 1.0
    alpha_extreme: float = 0.3
    alpha_cycle: float = 0.05
    #: "osqp" (falls back to SLSQP) or "slsqp" directly.
    solver: Literal["osqp", "slsqp"] = "osqp"
    osqp_eps: float = 1e-7
    osqp_max_iter: int = 20_000

    def __post_init__(self) -> None:
        if self.epsilon < 0 or self.max_features < 1 or self.min_extreme_frames < 1:
            raise ValueError("epsilon must be >= 0, max_features and min_extreme_frames >= 1")
        if not 0 < self.extreme_tolerance < 0.5:
            raise ValueError("extreme_tolerance must lie in (0, 0.5)")


@dataclass
class CycleData:
    """One cyclic clip's synchronized pair: the take's features and the clip's DOF values.

    ``features`` (M, P) and ``values`` (M, N) are frame-aligned; ``mask`` (N,) is the clip's
    DOF mask (Eq. 7's m; a DOF with mask 0 ignores this cycle).
    """

    name: str
    features: FloatArray
    values: FloatArray
    mask: FloatArray


@dataclass(frozen=True)
class SelectedFeature:
    """One input feature driving a DOF: ``y += beta (a x + b)``, and its Eq. 1 error terms.

    ``E`` is this DOF's own Eq. 1 error; ``E_select`` the error it was selected by (the pair's
    joint error for a symmetric DOF, else ``E``).
    """

    name: str
    index: int
    beta: float
    a: float
    b: float
    E: float
    E_MM: float
    E_AO: float
    E_SD: float
    E_ST: float
    E_select: float
    kind: str = ""  # the pool definition's kind and base, for Table 3
    base: str = ""


@dataclass
class DofReport:
    """How one DOF is driven: its selected features (first pick first, then by error)."""

    dof: str
    tag: str
    selected: list[SelectedFeature]
    first_pick: str
    solver: str
    E_hat: float = math.nan
    partner: str | None = None
    direction: tuple[float, float, float] = (0.0, 0.0, 0.0)  # y-hat in performer axes
    qp_objective: float = math.nan


@dataclass
class DirectMapping:
    """``y_D = A @ x_selected + b``; ``x_selected = x_full[feature_indices]``."""

    A: sp.csr_matrix  # (N, K)
    b: FloatArray  # (N,)
    feature_names: list[str]  # (K,)
    feature_indices: IntArray  # (K,) pool indices, increasing
    dof_names: list[str]
    reports: list[DofReport]

    def apply_selected(self, x_selected: FloatArray) -> FloatArray:
        """DOF values (..., N) from the selected features (..., K)."""
        x = np.asarray(x_selected, dtype=np.float64)
        return (
            np.asarray((self.A @ x.reshape(-1, x.shape[-1]).T).T).reshape(
                x.shape[:-1] + (len(self.b),)
            )
            + self.b
        )

    def apply(self, x_full: FloatArray) -> FloatArray:
        """DOF values (..., N) from full pool feature vectors (..., P)."""
        x = np.asarray(x_full, dtype=np.float64)
        return self.apply_selected(x[..., self.feature_indices])

    def report(self, dof: str) -> DofReport:
        for r in self.reports:
            if r.dof == dof:
                return r
        raise KeyError(f"no DOF {dof!r} in the mapping")

    def feature_type_counts(self) -> dict[str, int]:
        """Table 3: how often each feature type was selected (over all DOF-feature pairs).

        A type is the feature's kind, qualified by its base for derived features
        (``"square of root_pos"``); most frequent first.
        """
        c = Counter(s_type for r in self.reports for s_type in (_type_of(s) for s in r.selected))
        return dict(sorted(c.items(), key=lambda kv: (-kv[1], kv[0])))

    def feature_type_frequencies(self) -> dict[str, float]:
        """:meth:`feature_type_counts` as fractions summing to 1."""
        counts = self.feature_type_counts()
        total = sum(counts.values())
        return {k: v / total for k, v in counts.items()} if total else {}

    def format_table3(self) -> str:
        """Text version of the paper's Table 3 (feature type, frequency)."""
        rows = [("Features", "Frequency")]
        rows += [(k, f"{100 * v:.1f}%") for k, v in self.feature_type_frequencies().items()]
        w = max(len(r[0]) for r in rows)
        return "\n".join(f"{a.ljust(w)}  {b}" for a, b in rows)

    def format_table4(self, include_unused: bool = False) -> str:
        """Text version of the paper's Table 4: each DOF and its matched input features.

        Lists the features with beta > 0 (the ones A uses), largest beta first; with
        ``include_unused`` also the selected ones that Eq. 6 gave no weight.
        """
        lines = []
        w = max([len("Output features")] + [len(r.dof) for r in self.reports])
        lines.append(f"{'Output features'.ljust(w)}  Matched input features (beta)")
        lines.append(f"{'-' * w}  {'-' * 40}")
        for r in self.reports:
            feats = sorted(
                (s for s in r.selected if include_unused or s.beta > 0), key=lambda s: -s.beta
            )
            if not feats:
                lines.append(f"{r.dof.ljust(w)}  (none)")
                continue
            for k, s in enumerate(feats):
                lines.append(f"{(r.dof if k == 0 else '').ljust(w)}  {s.name} ({s.beta:.2f})")
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready description (no pickles): sparse A as (row, column, value) triples."""
        coo = self.A.tocoo()
        return {
            "dof_names": list(self.dof_names),
            "feature_names": list(self.feature_names),
            "feature_indices": [int(i) for i in self.feature_indices],
            "A": [[int(r), int(c), float(v)] for r, c, v in zip(coo.row, coo.col, coo.data)],
            "b": [float(v) for v in self.b],
            "reports": [
                {
                    "dof": r.dof,
                    "tag": r.tag,
                    "first_pick": r.first_pick,
                    "solver": r.solver,
                    "E_hat": r.E_hat,
                    "partner": r.partner,
                    "direction": list(r.direction),
                    "selected": [s.__dict__ for s in r.selected],
                }
                for r in self.reports
            ],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DirectMapping:
        """Inverse of :meth:`to_dict`."""
        n, k = len(d["dof_names"]), len(d["feature_names"])
        trip = np.asarray(d["A"], dtype=np.float64).reshape(-1, 3)
        a = sp.csr_matrix(
            (trip[:, 2], (trip[:, 0].astype(np.int64), trip[:, 1].astype(np.int64))), shape=(n, k)
        )
        reports = [
            DofReport(
                dof=r["dof"],
                tag=r["tag"],
                first_pick=r["first_pick"],
                solver=r["solver"],
                E_hat=float(r["E_hat"]),
                partner=r["partner"],
                direction=_vec3(r["direction"]),
                selected=[SelectedFeature(**s) for s in r["selected"]],
            )
            for r in d["reports"]
        ]
        return cls(
            A=a,
            b=np.asarray(d["b"], dtype=np.float64),
            feature_names=list(d["feature_names"]),
            feature_indices=np.asarray(d["feature_indices"], dtype=np.int64),
            dof_names=list(d["dof_names"]),
            reports=reports,
        )


def _vec3(v: Any) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


def _type_of(s: SelectedFeature) -> str:
    return s.kind if not s.base or s.base == s.kind else f"{s.kind} of {s.base}"


# -- data preparation ------------------------------------------------------------------------------


def cycle_data_from_take(
    clip: Clip, features: FloatArray, average_repetitions: bool = True
) -> CycleData:
    """Pair a cycle take's features (R*M + extra, P) with its clip (M frames, ``k mod M``).

    With ``average_repetitions`` the take's frames are averaged per clip frame over the whole
    repetitions, so the pair has exactly the clip's M frames, as in the paper's Eq. 5 (and the
    0.05 weight of Eq. 6 applies per clip frame, not per repetition); the average also removes
    most sensor jitter. Otherwise the clip is tiled to the take's length.
    """
    if clip.mask is None:
        raise ValueError(f"clip {clip.name!r} has no DOF mask (not a cycle)")
    x = np.asarray(features, dtype=np.float64)
    m = clip.num_frames
    if average_repetitions and x.shape[0] >= m:
        reps = x.shape[0] // m
        avg = x[: reps * m].reshape(reps, m, -1).mean(axis=0)
        return CycleData(clip.name, avg, clip.values.copy(), np.asarray(clip.mask, float))
    idx = np.arange(x.shape[0]) % m
    return CycleData(clip.name, x, clip.values[idx], np.asarray(clip.mask, float))


def rom_dof_segments(creature: Creature, num_frames: int) -> list[tuple[int, int]]:
    """(first, end) frame of each DOF's group segment in a ROM clip of ``num_frames`` frames.

    The clip is :func:`puppetry.rig.rom.generate_rom`'s layout: equal segments, one per DOF
    group (symmetric pairs share one), in group order.
    """
    groups = dof_groups(creature.dofs)
    n = num_frames // len(groups)
    if n * len(groups) != num_frames or n < 2:
        raise ValueError(
            f"a ROM clip of {num_frames} frames does not split into {len(groups)} equal group "
            "segments; pass segments explicitly"
        )
    seg: list[tuple[int, int]] = [(0, 0)] * creature.num_dofs
    for g, group in enumerate(groups):
        for i in group:
            seg[i] = (g * n, (g + 1) * n)
    return seg


# -- error terms -------------------------------------------------------------------------------


def principal_direction(creature: Creature, dof: int, threshold: float = 0.1) -> FloatArray:
    """y-hat of Eq. 3 in the creature's axes: unit (3,), or zeros if the DOF moves nothing.

    First principal axis (uncentred; see the module docstring) of the mesh vertices'
    displacements from the rest pose to the DOF's min and max poses, over the vertices that move
    more than ``threshold`` times the largest displacement.
    """
    return principal_directions(creature, threshold)[dof]


def principal_directions(creature: Creature, threshold: float = 0.1) -> FloatArray:
    """:func:`principal_direction` of every DOF (N, 3), skinning all 2N extreme poses at once."""
    n = creature.num_dofs
    rest = creature.rest_values()
    poses = np.tile(rest, (2 * n + 1, 1))
    for i, d in enumerate(creature.dofs):
        poses[2 * i, i] = d.lower
        poses[2 * i + 1, i] = d.upper
    verts = creature.skin(poses)  # (2N+1, V, 3)
    disp = verts[:-1] - verts[-1:]  # (2N, V, 3)
    out = np.zeros((n, 3))
    for i in range(n):
        dd = disp[2 * i : 2 * i + 2].reshape(-1, 3)
        mag = np.linalg.norm(dd, axis=1)
        top = float(mag.max(initial=0.0))
        if top <= 1e-12:
            continue
        keep = dd[mag > threshold * top]
        c = keep.T @ keep  # uncentred second moment, weighted by |d|^2
        _, v = np.linalg.eigh(c)
        axis = v[:, -1]
        # Sign: along the displacement towards the upper extreme (for readability only).
        up = disp[2 * i + 1].reshape(-1, 3)
        if float(np.sum(up @ axis)) < 0:
            axis = -axis
        out[i] = axis
    return out


def _line_fit_3(
    xs: FloatArray, ys: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Least-squares lines through 3 points per feature: xs (3, P), ys (3,) -> a, b, rss, sxx."""
    xm = xs.mean(axis=0)
    ym = float(ys.mean())
    dx = xs - xm
    dy = (ys - ym)[:, None]
    sxx = np.sum(dx * dx, axis=0)
    sxy = np.sum(dx * dy, axis=0)
    ok = sxx > 0.0
    a = np.where(ok, sxy / np.where(ok, sxx, 1.0), 0.0)
    b = ym - a * xm
    res = ys[:, None] - (a * xs + b)
    return a, b, np.sum(res * res, axis=0), sxx


def _correlation(x: FloatArray, y: FloatArray) -> FloatArray:
    """Pearson correlation of each column of x (T, P) with y (T,); 0 where either is flat."""
    dx = x - x.mean(axis=0)
    dy = y - y.mean()
    num = dy @ dx
    den = np.sqrt(np.einsum("tp,tp->p", dx, dx) * float(dy @ dy))
    return np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)


def normalised_dof(y: FloatArray, lower: float, upper: float, rest: float) -> FloatArray:
    """DOF values as s in [-1, 1]: 0 at rest, +1 at upper, -1 at lower, each side scaled alone.

    Extreme and rest frames are found in s, not in y: with a range that is lopsided about rest
    (a knee from -0.05 to 1.1), a tolerance in y would let the whole short side count as "rest".
    A side of zero length maps to 0 (its extreme *is* the rest pose).
    """
    y = np.asarray(y, dtype=np.float64)
    up, lo = upper - rest, rest - lower
    pos = (y - rest) / up if up > 0 else np.zeros_like(y)
    neg = (y - rest) / lo if lo > 0 else np.zeros_like(y)
    return np.where(y >= rest, pos, neg)


def _extreme_frames(y: FloatArray, target: float, tol: float, min_frames: int) -> IntArray:
    """Frames of ``y`` within ``tol`` of ``target``, or the ``min_frames`` nearest ones."""
    dist = np.abs(y - target)
    idx = np.nonzero(dist <= tol)[0]
    if idx.size >= min_frames:
        return idx
    return np.sort(np.argsort(dist, kind="stable")[: min(min_frames, y.size)])


@dataclass
class _DofFit:
    """Per-feature arrays (P,) of one DOF's Eq. 1 terms and line fits."""

    a: FloatArray
    b: FloatArray
    e_mm: FloatArray
    e_ao: FloatArray
    e_sd: FloatArray
    e_st: FloatArray
    e: FloatArray
    selectable: NDArray[np.bool_]
    points_x: FloatArray  # (3, P): rest, lower, upper feature values
    points_y: FloatArray  # (3,)
    cycles: list[tuple[FloatArray, FloatArray]] = field(default_factory=list)  # (M,P),(M,) pairs
    has_st: bool = False


def _sd_reference(
    pool: FeaturePoolLike, rom_features: FloatArray, constant: NDArray[np.bool_]
) -> tuple[IntArray, FloatArray]:
    """Per feature: the feature whose spread E_SD measures, and that spread's typical scale.

    A square or exponential is a monotonic reshaping of its base feature, and its own spread
    depends on where the base sits (sq(abs_pos.z) of a performer 2.5 m from the sensor is 5x
    as spread as the z motion itself, exp(z) 12x): the motion is the base feature's, so
    ``sq(f)`` and ``exp(f)`` use ``f``'s sigma. The scale is the median ROM-take standard
    deviation over the non-constant features of the same (kind, base, axis).
    """
    defs = list(pool.defs)
    names = list(pool.names)
    where = {nm: j for j, nm in enumerate(names)}
    src = np.arange(len(defs), dtype=np.int64)
    for j, d in enumerate(defs):
        nm = names[j]
        for op in ("sq(", "exp("):
            if d.kind == op[:-1] and nm.startswith(op) and nm.endswith(")"):
                src[j] = where.get(nm[len(op) : -1], j)
    std = np.std(rom_features, axis=0)
    groups: dict[tuple[str, str, str | None], list[int]] = {}
    for j in range(len(defs)):
        d = defs[int(src[j])]
        groups.setdefault((d.kind, str(d.base), d.axis), []).append(int(src[j]))
    scale_of: dict[int, float] = {}
    for idx_list in groups.values():
        idx = np.unique(np.asarray(idx_list))
        live = idx[~constant[idx] & np.isfinite(std[idx]) & (std[idx] > 0)]
        sc = float(np.median(std[live])) if live.size else 1.0
        for j in idx:
            scale_of[int(j)] = sc if sc > 0 else 1.0
    scale = np.array([scale_of[int(src[j])] for j in range(len(defs))])
    return src, scale


def _fit_dof(
    i: int,
    creature: Creature,
    rom_features: FloatArray,
    rom_values: FloatArray,
    segment: tuple[int, int],
    cycles: list[CycleData],
    ao_axes: FloatArray,
    direction: FloatArray,
    sd_src: IntArray,
    sd_scale: FloatArray,
    constant: NDArray[np.bool_],
    tagged_idx: IntArray,
    cfg: MappingConfig,
) -> _DofFit:
    d = creature.dofs[i]
    yl, yu, yr = float(d.lower), float(d.upper), float(d.rest)
    rng_ = yu - yl
    norm = rng_ * rng_ if cfg.range_normalisation == "squared" else rng_
    s0, s1 = segment
    xs = rom_features[s0:s1]
    ys = rom_values[s0:s1, i]
    # x^r, x^l, x^u: medians over the frames where the creature's ROM clip is at rest / an
    # extreme (the designer's take is frame-aligned with it); see the module docstring.
    s_norm = normalised_dof(ys, yl, yu, yr)
    pts = [
        np.median(
            xs[_extreme_frames(s_norm, t, cfg.extreme_tolerance, cfg.min_extreme_frames)], axis=0
        )
        for t in (0.0, -1.0 if yl < yr else 0.0, 1.0 if yu > yr else 0.0)
    ]
    px = np.stack(pts)  # (3, P)
    py = np.array([yr, yl, yu])
    a, b, rss, sxx = _line_fit_3(px, py)
    e_mm = rss / norm
    e_ao = 1.0 - np.abs(ao_axes @ direction)
    if cfg.sd_mode == "kind_scale":
        sigma = np.std(xs[:, sd_src], axis=0) / sd_scale
    else:
        sigma = np.std(xs, axis=0)
    e_sd = np.exp(-sigma)
    # E_ST (Eq. 5): only for DOFs a cycle moves; mask-weighted mean over those cycles.
    e_st = np.zeros_like(a)
    used: list[tuple[FloatArray, FloatArray]] = []
    wsum = 0.0
    for c in cycles:
        m_i = float(c.mask[i])
        if m_i <= 0.0:
            continue
        x = c.features
        y = c.values[:, i]
        mk = x.shape[0]
        sx = x.sum(axis=0)
        sxx_c = np.einsum("kp,kp->p", x, x)
        sxy = y @ x
        sy, syy = float(y.sum()), float(y @ y)
        # sum_k (y - a x - b)^2 from sums, for all features at once.
        t1 = syy - 2 * a * sxy - 2 * b * sy + a * a * sxx_c + 2 * a * b * sx + mk * b * b
        # simple linear regression residual: Syy - Sxy^2 / Sxx (centred sums)
        cxx = sxx_c - sx * sx / mk
        cxy = sxy - sx * sy / mk
        cyy = syy - sy * sy / mk
        ok = cxx > 1e-300
        t2 = np.where(ok, cyy - cxy * cxy / np.where(ok, cxx, 1.0), cyy)
        e_st += m_i * (np.maximum(t1, 0.0) + np.maximum(t2, 0.0)) / norm
        wsum += m_i * mk
        used.append((x, y))
    has_st = wsum > 0
    if has_st:
        e_st /= wsum
    e = cfg.w_mm * e_mm + cfg.w_ao * e_ao + cfg.w_sd * e_sd + cfg.w_st * e_st
    # A flat three-point fit (no spread of the feature over rest/extremes) drives nothing.
    selectable = ~constant & (sxx > 0.0) & np.isfinite(e)
    if cfg.min_rom_correlation > 0.0:
        # ROM-consistency gate: three points are fitted by a line through almost anything (a
        # jittering knee whose 3 medians happen to line up gets E_MM ~ 0 and a slope of -50),
        # so the feature must also follow the DOF over the whole ROM segment.
        r = np.abs(_correlation(xs, ys))
        gate = cfg.min_rom_correlation
        tagged = np.asarray(tagged_idx, dtype=np.int64)
        best_tagged = float(np.max(np.where(selectable[tagged], r[tagged], 0.0), initial=0.0))
        if best_tagged < gate:
            # Nothing on the tagged marker passes: relax the gate for this DOF only, to 90 %
            # of the best tagged feature's correlation, rather than drop the tag.
            gate = 0.9 * best_tagged
        selectable &= r >= gate
    e = np.where(np.isfinite(e), e, np.inf)
    return _DofFit(a, b, e_mm, e_ao, e_sd, e_st, e, selectable, px, py, used, has_st)


# -- Eq. 6 ---------------------------------------------------------------------------------------


def solve_blend_weights(
    f: FloatArray,
    y: FloatArray,
    alpha: FloatArray,
    solver: str = "osqp",
    eps: float = 1e-7,
    max_iter: int = 20_000,
) -> tuple[FloatArray, str, float]:
    """Eq. 6: argmin_beta sum_k alpha_k (y_k - F_k beta)^2, sum beta = 1, beta >= 0.

    ``f`` (M, K) holds the selected features' fitted lines ``a_j x^k_j + b_j``. Returns
    (beta (K,), the solver that produced it, the objective). See the module docstring for the
    acceptance checks and fallbacks.
    """
    f = np.asarray(f, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    w = np.asarray(alpha, dtype=np.float64)
    k = f.shape[1]

    def objective(beta: FloatArray) -> float:
        r = y - f @ beta
        return float(np.sum(w * r * r))

    if k == 1:
        return np.ones(1), "single", objective(np.ones(1))
    # Identical columns (e.g. ee_disp[a].z[b] and ee_disp[b].z[a] = its negative, whose fitted
    # lines coincide) make the QP singular and slow OSQP down; the objective cannot tell them
    # apart, so the first (lowest-error) of each set takes the weight and the others get 0.
    keep = _distinct_columns(f)
    if keep.size < k:
        sub, name, obj = solve_blend_weights(f[:, keep], y, w, solver, eps, max_iter)
        full = np.zeros(k)
        full[keep] = sub
        return full, name, obj
    # Scale so the numbers are O(1) whatever the DOF's units: tolerances then mean the same.
    s = max(
        float(np.sum(w * (y - np.average(y, weights=w)) ** 2)), float(np.sum(w)) * 1e-12, 1e-300
    )
    fw = f * w[:, None]
    h = (f.T @ fw) / s
    h = 0.5 * (h + h.T)
    q = -(fw.T @ y) / s
    vertex_obj = np.array([objective(np.eye(k)[j]) for j in range(k)])
    best_vertex = int(np.argmin(vertex_obj))

    def acceptable(beta: FloatArray) -> bool:
        if not np.all(np.isfinite(beta)):
            return False
        if abs(float(beta.sum()) - 1.0) > 1e-6 or float(beta.min()) < -1e-6:
            return False
        return objective(_project(beta)) <= vertex_obj[best_vertex] * (1 + 1e-7) + 1e-12 * s

    if solver == "osqp":
        beta = _solve_osqp(h, q, eps, max_iter)
        if beta is not None and acceptable(beta):
            b = _project(beta)
            return b, "osqp", objective(b)
    beta = _solve_slsqp(h, q)
    if beta is not None and acceptable(beta):
        b = _project(beta)
        return b, "slsqp", objective(b)
    b = np.eye(k)[best_vertex]
    return b, "vertex", objective(b)


#: Blend weights below this are the solver's round-off: set to 0 (the feature is dropped from A).
BETA_ZERO = 1e-9


def _distinct_columns(f: FloatArray, rtol: float = 1e-9) -> IntArray:
    """Indices of the first column of each set of (numerically) identical columns of f."""
    scale = max(float(np.max(np.abs(f), initial=0.0)), 1e-300)
    keep: list[int] = []
    for j in range(f.shape[1]):
        if all(float(np.max(np.abs(f[:, j] - f[:, i]))) > rtol * scale for i in keep):
            keep.append(j)
    return np.asarray(keep, dtype=np.int64)


def _project(beta: FloatArray) -> FloatArray:
    """Zero the solver's round-off (|beta| < BETA_ZERO) and renormalise onto the simplex exactly."""
    b = np.asarray(beta, dtype=np.float64)
    b = np.where(b < BETA_ZERO, 0.0, b)
    t = float(b.sum())
    return b / t if t > 0 else np.full_like(b, 1.0 / b.size)


def _solve_osqp(h: FloatArray, q: FloatArray, eps: float, max_iter: int) -> FloatArray | None:
    import osqp  # local: the solver's import costs ~50 ms and only the design phase needs it

    k = h.shape[0]
    # A whisper of ridge (1e-9 of the mean curvature): nearly collinear features leave H
    # singular, where ADMM converges slowly; the ridge changes the optimum by ~1e-9.
    p = sp.csc_matrix(np.triu(h + 1e-9 * max(float(np.trace(h)) / k, 1e-300) * np.eye(k)))
    cons = sp.csc_matrix(np.vstack([np.ones((1, k)), np.eye(k)]))
    lo = np.concatenate([[1.0], np.zeros(k)])
    hi = np.concatenate([[1.0], np.full(k, np.inf)])
    prob = osqp.OSQP()
    try:
        prob.setup(
            p,
            q,
            cons,
            lo,
            hi,
            eps_abs=eps,
            eps_rel=eps,
            max_iter=max_iter,
            polishing=True,
            verbose=False,
        )
        res = prob.solve(raise_error=False)
    except Exception:  # noqa: BLE001 - any solver failure means: try the fallback
        return None
    if getattr(res.info, "status_val", None) != osqp.SolverStatus.OSQP_SOLVED:
        return None
    return np.asarray(res.x, dtype=np.float64)


def _solve_slsqp(h: FloatArray, q: FloatArray) -> FloatArray | None:
    k = h.shape[0]
    res = scipy.optimize.minimize(
        lambda b: 0.5 * b @ h @ b + q @ b,
        np.full(k, 1.0 / k),
        jac=lambda b: h @ b + q,
        method="SLSQP",
        bounds=[(0.0, None)] * k,
        constraints=[{"type": "eq", "fun": lambda b: b.sum() - 1.0, "jac": lambda b: np.ones(k)}],
        options={"ftol": 1e-14, "maxiter": 500},
    )
    return np.asarray(res.x, dtype=np.float64) if res.success else None


# -- the fit ---------------------------------------------------------------------------------------


def fit_direct_mapping(
    creature: Creature,
    pool: FeaturePoolLike,
    rom_features: FloatArray,
    rom_values: FloatArray,
    cycles: list[CycleData] | None = None,
    config: MappingConfig = MappingConfig(),
    segments: list[tuple[int, int]] | None = None,
) -> DirectMapping:
    """Fit the direct feature mapping of paper section 4.2.1 (see the module docstring).

    Args:
        creature: the creature (its DOFs, mesh for E_AO, tags and symmetric partners).
        pool: the input feature pool the features were evaluated with.
        rom_features: (T, P) features of the designer's ROM take, frame-aligned with
        rom_values: (T, N) the creature's ROM clip values.
        cycles: per cyclic clip, the synchronized features/values/mask (:class:`CycleData`).
        config: weights and decisions.
        segments: per DOF, the (first, end) frames of its ROM segment; default
            :func:`rom_dof_segments` (the layout of :func:`puppetry.rig.rom.generate_rom`).
    """
    cfg = config
    cycles = list(cycles or [])
    x_rom = np.asarray(rom_features, dtype=np.float64)
    y_rom = np.asarray(rom_values, dtype=np.float64)
    n, p = creature.num_dofs, int(pool.size)
    if x_rom.shape[1] != p or y_rom.shape != (x_rom.shape[0], n):
        raise ValueError(
            f"rom_features {x_rom.shape} and rom_values {y_rom.shape} must be (T, {p}) and (T, {n})"
        )
    for c in cycles:
        if (
            c.features.shape[1] != p
            or c.values.shape != (c.features.shape[0], n)
            or c.mask.shape != (n,)
        ):
            raise ValueError(f"cycle {c.name!r}: features (M, {p}), values (M, {n}), mask ({n},)")
    segs = segments if segments is not None else rom_dof_segments(creature, x_rom.shape[0])
    defs = list(pool.defs)
    constant = np.array([bool(d.constant) for d in defs])
    ao_axes = np.asarray(pool.axis_vectors(), dtype=np.float64)
    mirror = np.asarray(pool.mirror(), dtype=np.int64)
    names = list(pool.names)
    sd_src, sd_scale = _sd_reference(pool, x_rom, constant)
    sides = _feature_sides(names)
    dirs = principal_directions(creature, cfg.ao_vertex_threshold) @ CREATURE_TO_PERFORMER.T

    fits = [
        _fit_dof(
            i,
            creature,
            x_rom,
            y_rom,
            segs[i],
            cycles,
            ao_axes,
            dirs[i],
            sd_src,
            sd_scale,
            constant,
            pool.marker_indices(creature.dofs[i].tag),
            cfg,
        )
        for i in range(n)
    ]
    index = {d.name: i for i, d in enumerate(creature.dofs)}
    selections: dict[int, tuple[IntArray, FloatArray, int, float]] = {}
    for i, d in enumerate(creature.dofs):
        if i in selections:
            continue
        fit = fits[i]
        partner = index.get(d.symmetric) if d.symmetric is not None else None
        if partner == i:
            partner = None
        if creature.dofs[i].upper <= creature.dofs[i].lower:
            selections[i] = (np.zeros(0, np.int64), np.zeros(0), -1, math.nan)
            continue
        if partner is not None:
            pf = fits[partner]
            # Joint error of the pair: feature j for this DOF, its mirror for the partner.
            e_sel = fit.e + pf.e[mirror]
            ok = fit.selectable & pf.selectable[mirror]
        else:
            e_sel = fit.e
            ok = fit.selectable
        if cfg.lateral_same_side:
            ok = ok & _side_ok(d.tag, sides)
        chosen, e_hat, first = _select(pool, d.tag, e_sel, ok, cfg)
        selections[i] = (chosen, e_sel[chosen], first, e_hat)
        if partner is not None:
            selections[partner] = (
                mirror[chosen],
                e_sel[chosen],
                int(mirror[first]) if first >= 0 else -1,
                e_hat,
            )

    # Each DOF's QP, then A over the union (pool order) of the features with beta > 0.
    betas = {
        i: _blend(fits[i], sel[0], cfg) if sel[0].size else (np.zeros(0), "none", math.nan)
        for i, sel in selections.items()
    }
    union = sorted(
        {int(j) for i, sel in selections.items() for j, bj in zip(sel[0], betas[i][0]) if bj > 0}
    )
    col = {j: c for c, j in enumerate(union)}
    rows: list[int] = []
    cols: list[int] = []
    vals: list[float] = []
    b_vec = creature.rest_values().astype(np.float64)
    reports: list[DofReport] = []
    for i, d in enumerate(creature.dofs):
        chosen, e_sel, first, e_hat = selections[i]
        fit = fits[i]
        partner_name = d.symmetric if (d.symmetric in index and index[d.symmetric] != i) else None
        if chosen.size == 0:
            reports.append(
                DofReport(
                    d.name,
                    d.tag,
                    [],
                    "",
                    "none",
                    e_hat,
                    partner_name,
                    _vec3(dirs[i]),
                )
            )
            continue
        beta, solver, obj = betas[i]
        a_sel, b_sel = fit.a[chosen], fit.b[chosen]
        b_vec[i] = float(np.sum(beta * b_sel))
        for j, bj, aj in zip(chosen, beta, a_sel):
            if bj > 0.0:
                rows.append(i)
                cols.append(col[int(j)])
                vals.append(float(bj * aj))
        selected = []
        for t, j in enumerate(chosen):
            sf = SelectedFeature(
                name=names[j],
                index=int(j),
                beta=float(beta[t]),
                a=float(fit.a[j]),
                b=float(fit.b[j]),
                E=float(fit.e[j]),
                E_MM=float(fit.e_mm[j]),
                E_AO=float(fit.e_ao[j]),
                E_SD=float(fit.e_sd[j]),
                E_ST=float(fit.e_st[j]),
                E_select=float(e_sel[t]),
                kind=str(defs[j].kind),
                base=str(defs[j].base or ""),
            )
            selected.append(sf)
        reports.append(
            DofReport(
                dof=d.name,
                tag=d.tag,
                selected=selected,
                first_pick=names[first],
                solver=solver,
                E_hat=e_hat,
                partner=partner_name,
                direction=_vec3(dirs[i]),
                qp_objective=obj,
            )
        )
    a_mat = sp.csr_matrix((vals, (rows, cols)), shape=(n, len(union)))
    return DirectMapping(
        A=a_mat,
        b=b_vec,
        feature_names=[names[j] for j in union],
        feature_indices=np.asarray(union, dtype=np.int64),
        dof_names=creature.dof_names,
        reports=reports,
    )


_JOINT_TOKEN = re.compile(r"\[([a-z_]+)\]")


def _feature_sides(names: list[str]) -> NDArray[np.bool_]:
    """(P, 2) whether each feature involves a left / a right joint (marker or end effector).

    Reads the joints from the pool's name grammar: every ``[joint]`` in the name.
    """
    out = np.zeros((len(names), 2), dtype=bool)
    for j, nm in enumerate(names):
        for tok in _JOINT_TOKEN.findall(nm):
            if tok in JOINTS:
                out[j, 0] |= tok.startswith("left_")
                out[j, 1] |= tok.startswith("right_")
    return out


def _side_ok(tag: str, sides: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Features allowed for a DOF tagged ``tag`` by the same-side rule."""
    if tag.startswith("left_"):
        return ~sides[:, 1]
    if tag.startswith("right_"):
        return ~sides[:, 0]
    return np.ones(sides.shape[0], dtype=bool)


def _select(
    pool: FeaturePoolLike, tag: str, e_sel: FloatArray, ok: NDArray[np.bool_], cfg: MappingConfig
) -> tuple[IntArray, float, int]:
    """First pick on the tagged marker, then every feature within (1 + eps) of it, capped."""
    tagged = np.asarray(pool.marker_indices(tag), dtype=np.int64)
    cand = tagged[ok[tagged]]
    if cand.size == 0:
        # Nothing usable on the tagged marker (e.g. all of its features flat): any marker.
        cand = np.nonzero(ok)[0]
        if cand.size == 0:
            return np.zeros(0, np.int64), math.nan, -1
    first = int(cand[np.argmin(e_sel[cand])])
    e_hat = float(e_sel[first])
    pool_idx = np.nonzero(ok)[0] if cfg.select_from == "any" else cand
    within = pool_idx[e_sel[pool_idx] < (1.0 + cfg.epsilon) * e_hat]
    others = within[within != first]
    others = others[np.argsort(e_sel[others], kind="stable")][: cfg.max_features - 1]
    return np.concatenate([[first], others]).astype(np.int64), e_hat, first


def _blend(fit: _DofFit, chosen: IntArray, cfg: MappingConfig) -> tuple[FloatArray, str, float]:
    """Eq. 6 data for one DOF: rest/min/max pairs and the cycle frames, then the QP."""
    a, b = fit.a[chosen], fit.b[chosen]
    xs = [fit.points_x[:, chosen]]
    ys = [fit.points_y]
    ws = [np.array([cfg.alpha_rest, cfg.alpha_extreme, cfg.alpha_extreme])]
    for x, y in fit.cycles:
        xs.append(x[:, chosen])
        ys.append(y)
        ws.append(np.full(y.size, cfg.alpha_cycle))
    x_all = np.concatenate(xs)
    f = a * x_all + b
    return solve_blend_weights(
        f, np.concatenate(ys), np.concatenate(ws), cfg.solver, cfg.osqp_eps, cfg.osqp_max_iter
    )


__all__ = [
    "CREATURE_TO_PERFORMER",
    "CycleData",
    "DirectMapping",
    "DofReport",
    "MappingConfig",
    "SelectedFeature",
    "cycle_data_from_take",
    "fit_direct_mapping",
    "normalised_dof",
    "principal_direction",
    "principal_directions",
    "rom_dof_segments",
    "solve_blend_weights",
]
