"""The input feature pool (paper Table 1): layout, definitions, mirror, batch vs per-frame."""

from __future__ import annotations

import json
import math
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from puppetry.features import kinematics
from puppetry.features.pool import (
    EXP_CLIP,
    CompiledFeatures,
    FeaturePool,
    compile_from_spec,
)
from puppetry.human import END_EFFECTORS, INDEX, JOINTS, MIRROR, NUM_JOINTS, ROOT
from puppetry.importers import load_performance
from puppetry.synth.body import preset, rot_y
from puppetry.synth.noise import NoiseConfig
from puppetry.synth.takes import free_motion_take

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
REAL_TAKE = DATA / "cmu-131" / "131_01.bvh"

BASE_COUNTS = {
    "abs_pos": 3,
    "root_pos": 3,
    "root_dist": 1,
    "parent_disp": 3,
    "ground_height": 1,
    "parent_angle": 1,
    "ee_disp": 15,
    "ee_dist": 5,
    "vel": 3,
    "acc": 3,
}
VECTOR_KINDS = {"abs_pos", "root_pos", "parent_disp", "ee_disp", "vel", "acc"}


@pytest.fixture(scope="module")
def pool() -> FeaturePool:
    return FeaturePool()


@pytest.fixture(scope="module")
def real_positions() -> np.ndarray:
    if not REAL_TAKE.is_file():
        pytest.fail(f"shared test data missing: {REAL_TAKE} (expected ../shared/data next to the repo)")
    perf = load_performance(REAL_TAKE, rate=30)
    assert np.all(np.isfinite(perf.positions)), "the real take should have every joint"
    return perf.positions


@pytest.fixture(scope="module")
def synth_positions() -> np.ndarray:
    perf = free_motion_take(preset("designer"), 4.0, np.random.default_rng(7), noise=NoiseConfig.light())
    assert np.all(np.isfinite(perf.positions))
    return perf.positions


def _mirror_body(p: np.ndarray) -> np.ndarray:
    """x-mirror of a body: negate x and swap left/right joints."""
    out = p[..., [INDEX[MIRROR[j]] for j in JOINTS], :].copy()
    out[..., 0] *= -1.0
    return out


def _t_pose() -> np.ndarray:
    """A hand-built pose (15, 3), facing the sensor, torso at (0.1, 0, 2.5), floor at y = -1."""
    pts = {
        "torso": (0.0, 0.0, 0.0),
        "neck": (0.0, 0.4, 0.0),
        "head": (0.0, 0.6, 0.0),
        "right_shoulder": (0.2, 0.4, 0.0),
        "left_shoulder": (-0.2, 0.4, 0.0),
        "right_elbow": (0.5, 0.4, 0.0),  # right arm straight out
        "right_hand": (0.8, 0.4, 0.0),
        "left_elbow": (-0.5, 0.4, 0.0),  # left forearm bent 90 degrees forward (-z)
        "left_hand": (-0.5, 0.4, -0.3),
        "right_hip": (0.1, -0.2, 0.0),
        "left_hip": (-0.1, -0.2, 0.0),
        "right_knee": (0.1, -0.6, 0.0),
        "left_knee": (-0.1, -0.6, 0.0),
        "right_foot": (0.1, -0.95, 0.0),
        "left_foot": (-0.1, -0.95, 0.0),
    }
    p = np.array([pts[j] for j in JOINTS], dtype=np.float64)
    return p + np.array([0.1, 0.0, 2.5])


# -- layout -------------------------------------------------------------------------------------


def test_pool_size_and_table1_counts(pool: FeaturePool) -> None:
    assert pool.size == 2805 == len(pool.defs) == len(pool.names)
    assert [d.index for d in pool.defs] == list(range(pool.size))
    for marker in JOINTS:
        idx = pool.marker_indices(marker)
        assert len(idx) == 187
        defs = [pool.defs[i] for i in idx]
        assert all(d.marker == marker for d in defs)
        ops = Counter(d.kind if d.kind in ("sq", "exp", "dot", "prod") else "base" for d in defs)
        assert ops == {"base": 38, "sq": 38, "exp": 38, "dot": 45, "prod": 28}
        base = Counter(d.kind for d in defs if d.kind in BASE_COUNTS)
        assert base == BASE_COUNTS
        # squares and exponentials cover each base feature once
        for op in ("sq", "exp"):
            assert Counter(d.base for d in defs if d.kind == op) == BASE_COUNTS
        # dot: each pair of the 10 vectors, prod: each pair of the 8 scalars
        dots = [d.terms for d in defs if d.kind == "dot"]
        prods = [d.terms for d in defs if d.kind == "prod"]
        assert len({frozenset(t) for t in dots}) == 45 == math.comb(10, 2)
        assert len({frozenset(t) for t in prods}) == 28 == math.comb(8, 2)
        vec_terms = {t for pair in dots for t in pair}
        sca_terms = {t for pair in prods for t in pair}
        assert len(vec_terms) == 10 and len(sca_terms) == 8 and not vec_terms & sca_terms


def test_names_unique_and_grammar(pool: FeaturePool) -> None:
    assert len(set(pool.names)) == pool.size
    for i, n in enumerate(pool.names):
        assert pool.index(n) == i
        assert n.endswith((f"[{pool.defs[i].marker}])", f"[{pool.defs[i].marker}]"))
    for name in (
        "abs_pos.x[left_hand]",
        "root_pos.z[head]",
        "exp(root_pos.z[head])",
        "sq(vel.y[right_foot])",
        "dot(parent_disp,vel)[left_elbow]",
        "prod(ground_height,ee_dist[head])[left_hand]",
        "ee_dist[right_hand][left_hip]",
    ):
        assert pool.names[pool.index(name)] == name
    # a binary feature may be named with its terms in either order
    assert pool.index("prod(ee_dist[head],ground_height)[left_hand]") == pool.index(
        "prod(ground_height,ee_dist[head])[left_hand]"
    )
    assert pool.index("dot(vel,parent_disp)[left_elbow]") == pool.index("dot(parent_disp,vel)[left_elbow]")
    with pytest.raises(KeyError, match=r"abs_pos\.x\[left_hand\]"):
        pool.index("abs_pos.x[left_hnd]")
    d = pool.defs[pool.index("sq(root_pos.y[neck])")]
    assert (d.kind, d.base, d.marker, d.axis) == ("sq", "root_pos", "neck", "y")
    d = pool.defs[pool.index("dot(ee_disp[left_foot],vel)[head]")]
    assert (d.kind, d.base, d.axis, d.terms) == ("dot", "ee_disp*vel", None, ("ee_disp[left_foot]", "vel"))
    assert d.end_effectors == ("left_foot",)


def test_axes(pool: FeaturePool) -> None:
    ax = pool.axis_vectors()
    assert ax.shape == (pool.size, 3)
    for d in pool.defs:
        base_kind = d.base if d.kind in ("sq", "exp") else d.kind
        if base_kind in VECTOR_KINDS:
            assert d.axis in ("x", "y", "z")
            assert f".{d.axis}[{d.marker}]" in d.name
            expect = np.eye(3)["xyz".index(d.axis)]
        else:
            assert d.axis is None
            expect = np.zeros(3)
        np.testing.assert_array_equal(ax[d.index], expect)
    # 30 per-axis base features per marker, kept by their squares and exponentials
    assert int(np.count_nonzero(ax.any(axis=1))) == 15 * 90
    assert ax[pool.index("exp(acc.z[right_knee])")].tolist() == [0.0, 0.0, 1.0]


# -- definitions --------------------------------------------------------------------------------


def test_known_values_on_hand_built_pose(pool: FeaturePool) -> None:
    p = _t_pose()
    f = pool.evaluate(p[None])[0]

    def v(name: str) -> float:
        return float(f[pool.index(name)])

    torso, head = p[INDEX["torso"]], p[INDEX["head"]]
    assert v("root_dist[head]") == pytest.approx(0.6)
    assert v("root_dist[head]") == pytest.approx(float(np.linalg.norm(head - torso)))
    assert v("ee_dist[left_hand][right_hand]") == pytest.approx(float(np.hypot(1.3, 0.3)))
    assert v("ground_height[left_foot]") == pytest.approx(-0.95 + 1.0)  # floor_y = -1
    assert v("ground_height[head]") == pytest.approx(1.6)
    assert v("abs_pos.z[head]") == pytest.approx(2.5)
    assert v("root_pos.x[right_hand]") == pytest.approx(0.8)  # facing the sensor: heading 0
    assert v("parent_disp.x[right_hand]") == pytest.approx(0.3)
    assert v("ee_disp[head].y[left_foot]") == pytest.approx(-1.55)  # marker minus end effector
    # joint angles: 0 = the bone continues its parent's bone straight on
    assert v("parent_angle[right_hand]") == pytest.approx(0.0, abs=1e-12)  # straight elbow
    assert v("parent_angle[left_hand]") == pytest.approx(math.pi / 2)  # bent 90 degrees
    assert v("parent_angle[right_elbow]") == pytest.approx(0.0, abs=1e-12)  # arm along the girdle
    assert v("parent_angle[right_shoulder]") == pytest.approx(math.pi / 2)  # girdle vs upper trunk
    assert v("parent_angle[head]") == pytest.approx(0.0, abs=1e-12)
    assert v("parent_angle[right_foot]") == pytest.approx(0.0, abs=1e-12)  # straight knee
    # the root's parent is the pelvis (hip midpoint) and its reference is the up axis
    assert v("parent_disp.y[torso]") == pytest.approx(0.2)
    assert v("parent_angle[torso]") == pytest.approx(0.0, abs=1e-12)
    # neck: pelvis -> torso continues straight into torso -> neck
    assert v("parent_angle[neck]") == pytest.approx(0.0, abs=1e-12)
    # hips: torso -> hip against pelvis -> torso (up): obtuse
    assert v("parent_angle[right_hip]") == pytest.approx(math.pi - math.atan2(0.1, 0.2))

    # lean the trunk 30 degrees to the performer's right about the pelvis: root angle follows
    q = p.copy()
    pelvis = 0.5 * (q[INDEX["left_hip"]] + q[INDEX["right_hip"]])
    upper = [j for j in JOINTS if "hip" not in j and "knee" not in j and "foot" not in j]
    a = math.radians(30)
    rz = np.array([[math.cos(a), math.sin(a), 0.0], [-math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    for j in upper:
        q[INDEX[j]] = pelvis + rz @ (q[INDEX[j]] - pelvis)
    g = pool.evaluate(q[None])[0]
    assert g[pool.index("parent_angle[torso]")] == pytest.approx(a)
    assert g[pool.index("parent_disp.x[torso]")] == pytest.approx(0.2 * math.sin(a))
    # functions of the base features
    i = pool.index("abs_pos.z[left_hand]")
    assert f[pool.index("sq(abs_pos.z[left_hand])")] == pytest.approx(f[i] ** 2)
    assert f[pool.index("exp(abs_pos.z[left_hand])")] == pytest.approx(math.exp(f[i]))
    lh, le = p[INDEX["left_hand"]], p[INDEX["left_elbow"]]
    assert f[pool.index("dot(abs_pos,parent_disp)[left_hand]")] == pytest.approx(float(lh @ (lh - le)))
    # dot products use root_pos as the un-rotated offset from the root (absolute frame)
    assert f[pool.index("dot(root_pos,parent_disp)[left_hand]")] == pytest.approx(
        float((lh - torso) @ (lh - le))
    )
    assert f[pool.index("prod(ground_height,parent_angle)[left_hand]")] == pytest.approx(1.4 * math.pi / 2)


def test_root_coordinates_invariant_to_translation_and_heading(pool: FeaturePool) -> None:
    p = _t_pose()
    moved = np.empty((8, NUM_JOINTS, 3))
    rng = np.random.default_rng(3)
    for k in range(8):
        yaw = rng.uniform(-math.pi, math.pi)
        shift = rng.uniform(-1.0, 1.0, size=3)
        moved[k] = (rot_y(np.array([yaw]))[0] @ p.T).T + shift
    f0 = pool.evaluate(p[None])[0]
    f = pool.evaluate(moved)
    inv = [d.index for d in pool.defs if d.kind in ("root_pos", "root_dist", "parent_angle", "ee_dist")]
    inv += [d.index for d in pool.defs if d.kind in ("sq", "exp") and d.base in ("root_pos", "root_dist")]
    inv += [pool.index(f"dot(root_pos,parent_disp)[{m}]") for m in JOINTS]
    np.testing.assert_allclose(f[:, inv], np.broadcast_to(f0[inv], (8, len(inv))), atol=1e-12)
    # ... while absolute positions do change
    assert np.abs(f[:, pool.index("abs_pos.x[left_hand]")] - f0[pool.index("abs_pos.x[left_hand]")]).max() > 0.1
    # and root_pos equals kinematics.to_root
    r = kinematics.to_root(moved)
    for m in ("head", "left_hand", "right_foot"):
        for c, axis in enumerate("xyz"):
            np.testing.assert_array_equal(f[:, pool.index(f"root_pos.{axis}[{m}]")], r[:, INDEX[m], c])


def test_floor_parameter() -> None:
    p = _t_pose()[None]
    a = FeaturePool(floor_y=-1.0).evaluate(p)
    b = FeaturePool(floor_y=-0.5).evaluate(p)
    i = FeaturePool().index("ground_height[right_foot]")
    assert a[0, i] == pytest.approx(0.05) and b[0, i] == pytest.approx(-0.45)  # y - floor_y


def test_velocity_and_acceleration_of_constant_acceleration(pool: FeaturePool) -> None:
    fps, n = pool.fps, 40
    t = np.arange(n) / fps
    v0 = np.array([0.3, -0.2, 0.5])
    acc = np.array([1.5, -2.0, 0.25])
    base = _t_pose()
    p = base[None] + (v0 * t[:, None] + 0.5 * acc * t[:, None] ** 2)[:, None, :]
    f = pool.evaluate(p)
    w = pool.window
    for m in ("head", "left_hand", "torso"):
        for c, axis in enumerate("xyz"):
            vel = f[w - 1 :, pool.index(f"vel.{axis}[{m}]")]
            np.testing.assert_allclose(vel, v0[c] + acc[c] * t[w - 1 :], atol=1e-9)
            np.testing.assert_allclose(f[w - 1 :, pool.index(f"acc.{axis}[{m}]")], acc[c], atol=1e-8)
            np.testing.assert_allclose(
                f[w - 1 :, pool.index(f"sq(vel.{axis}[{m}])")], (v0[c] + acc[c] * t[w - 1 :]) ** 2, atol=1e-9
            )
    # causal: the first frame has only the padded history, i.e. is at rest
    assert f[0, pool.index("vel.x[head]")] == pytest.approx(0.0, abs=1e-9)
    assert f[0, pool.index("acc.x[head]")] == pytest.approx(0.0, abs=1e-9)
    # a rigid translation leaves every displacement, distance and angle unchanged
    same = [d.index for d in pool.defs if d.kind in ("parent_disp", "ee_disp", "ee_dist", "parent_angle")]
    np.testing.assert_allclose(f[:, same], np.broadcast_to(f[0, same], (n, len(same))), atol=1e-12)


def test_exponential_clipped() -> None:
    pool = FeaturePool()
    p = np.repeat(_t_pose()[None], 12, axis=0)
    p[6:, INDEX["left_hand"], 0] += 0.5  # a 0.5 m jump in one frame: a huge acceleration
    f = pool.evaluate(p)
    assert np.all(np.isfinite(f))
    acc = f[:, pool.index("acc.x[left_hand]")]
    ex = f[:, pool.index("exp(acc.x[left_hand])")]
    assert acc.max() > EXP_CLIP and acc.min() < -EXP_CLIP
    assert ex.max() == pytest.approx(math.exp(EXP_CLIP)) and ex.min() == pytest.approx(math.exp(-EXP_CLIP))
    assert FeaturePool(exp_clip=3.0).evaluate(p)[:, pool.index("exp(acc.x[left_hand])")].max() == pytest.approx(
        math.exp(3.0)
    )


# -- mirror -------------------------------------------------------------------------------------


def test_mirror_maps_left_to_right_with_sign(pool: FeaturePool, synth_positions: np.ndarray) -> None:
    mir, sign = pool.mirror(), pool.mirror_sign()
    assert np.array_equal(mir[mir], np.arange(pool.size))  # an involution
    assert np.array_equal(sign[mir], sign)
    for a, b, s in (
        ("abs_pos.x[left_hand]", "abs_pos.x[right_hand]", -1.0),
        ("abs_pos.y[left_hand]", "abs_pos.y[right_hand]", 1.0),
        ("ee_disp[left_foot].x[left_hand]", "ee_disp[right_foot].x[right_hand]", -1.0),
        ("ee_dist[head][left_hand]", "ee_dist[head][right_hand]", 1.0),
        ("sq(root_pos.x[left_hand])", "sq(root_pos.x[right_hand])", 1.0),
        ("dot(ee_disp[left_hand],ee_disp[right_foot])[left_hand]",
         "dot(ee_disp[left_foot],ee_disp[right_hand])[right_hand]", 1.0),
        ("root_pos.x[head]", "root_pos.x[head]", -1.0),
        ("exp(vel.x[left_hand])", "exp(vel.x[right_hand])", 0.0),
    ):
        assert mir[pool.index(a)] == pool.index(b)
        assert sign[pool.index(a)] == s
    for i in pool.marker_indices("left_hand"):
        d, e = pool.defs[i], pool.defs[mir[i]]
        assert e.marker == "right_hand" and e.kind == d.kind and e.axis == d.axis
    body = synth_positions[:60]
    f = pool.evaluate(body)
    g = pool.evaluate(_mirror_body(body))
    rec = pool.mirror_reciprocal()
    assert rec.sum() == 15 * 10  # exp of the 10 x components per marker
    ok = ~rec
    np.testing.assert_allclose(g[:, mir[ok]], sign[ok] * f[:, ok], atol=1e-9, rtol=1e-9)
    np.testing.assert_allclose(g[:, mir[rec]], 1.0 / f[:, rec], rtol=1e-9)
    # the relation is not trivially satisfied: left and right differ on this take
    il, ir = pool.index("abs_pos.y[left_hand]"), pool.index("abs_pos.y[right_hand]")
    assert np.abs(f[:, il] - f[:, ir]).max() > 0.01


# -- evaluators ---------------------------------------------------------------------------------


def _stepped(c: CompiledFeatures, positions: np.ndarray) -> np.ndarray:
    c.reset()
    return np.array([c.step(x) for x in positions])


def test_batch_equals_compiled_on_real_take(pool: FeaturePool, real_positions: np.ndarray) -> None:
    f = pool.evaluate(real_positions)
    assert f.shape == (len(real_positions), pool.size) and f.dtype == np.float64
    c = pool.compile(range(pool.size))
    np.testing.assert_allclose(_stepped(c, real_positions), f, rtol=0, atol=1e-9)
    rng = np.random.default_rng(11)
    for k in (1, 7, 50):
        idx = rng.choice(pool.size, size=k, replace=False)
        np.testing.assert_allclose(_stepped(pool.compile(idx), real_positions), f[:, idx], rtol=0, atol=1e-9)


def test_batch_equals_compiled_on_synthetic_take(synth_positions: np.ndarray) -> None:
    pool = FeaturePool(fps=30.0, window=11, floor_y=-0.9)  # a non-default window and floor
    f = pool.evaluate(synth_positions)
    names = [pool.names[i] for i in np.random.default_rng(5).choice(pool.size, 60, replace=False)]
    names += ["vel.x[left_hand]", "exp(acc.y[head])", "root_pos.z[left_foot]", "parent_angle[torso]"]
    c = pool.compile(names)
    assert c.names == names and c.size == len(names)
    idx = [pool.index(n) for n in names]
    out = _stepped(c, synth_positions)
    np.testing.assert_allclose(out, f[:, idx], rtol=0, atol=1e-9)
    # reset clears the history: a second pass from reset gives the same numbers again,
    # while stepping on without a reset does not (the history is the previous take's end)
    np.testing.assert_array_equal(_stepped(c, synth_positions), out)
    cont = np.array([c.step(x) for x in synth_positions[:10]])
    assert not np.allclose(cont[:, names.index("vel.x[left_hand]")], out[:10, names.index("vel.x[left_hand]")])
    # the step returns a fresh array each frame
    a = c.step(synth_positions[0])
    b = c.step(synth_positions[1])
    assert a is not b and not np.shares_memory(a, b)


def test_evaluate_subset(pool: FeaturePool, synth_positions: np.ndarray) -> None:
    f = pool.evaluate(synth_positions)
    idx = [5, 2804, 5, 1000, 187 * 3 + 150, 42]
    np.testing.assert_array_equal(pool.evaluate_subset(synth_positions, idx), f[:, idx])
    names = ["exp(root_pos.z[head])", "dot(parent_disp,vel)[left_elbow]", "ee_dist[left_foot][right_knee]"]
    np.testing.assert_array_equal(
        pool.evaluate_subset(synth_positions, names), f[:, [pool.index(n) for n in names]]
    )
    assert pool.evaluate_subset(synth_positions, []).shape == (len(synth_positions), 0)
    with pytest.raises(IndexError):
        pool.evaluate_subset(synth_positions, [pool.size])
    with pytest.raises(ValueError):
        pool.evaluate(synth_positions[:, :14])


def test_no_nan_on_real_data(pool: FeaturePool, real_positions: np.ndarray) -> None:
    f = pool.evaluate(real_positions)
    assert np.all(np.isfinite(f))
    ex = [d.index for d in pool.defs if d.kind == "exp"]
    assert f[:, ex].max() <= math.exp(EXP_CLIP) * (1 + 1e-12) and f[:, ex].min() > 0.0
    # the angles stay in 0..pi and distances are non-negative
    ang = [d.index for d in pool.defs if d.kind == "parent_angle"]
    assert f[:, ang].min() >= 0.0 and f[:, ang].max() <= math.pi
    dist = [d.index for d in pool.defs if d.kind in ("root_dist", "ee_dist")]
    assert f[:, dist].min() >= 0.0


def test_constants_flagged(pool: FeaturePool, real_positions: np.ndarray, synth_positions: np.ndarray) -> None:
    def zero_term(term: str, marker: str) -> bool:
        if term.startswith(("ee_disp[", "ee_dist[")):
            return term.split("[")[1].rstrip("]") == marker
        return term in ("root_pos", "root_dist") and marker == ROOT

    for d in pool.defs:
        assert d.constant == any(zero_term(t, d.marker) for t in d.terms), d.name
    const = pool.constant_mask()
    n_ee = sum(1 for d in pool.defs if d.constant and d.marker in END_EFFECTORS)
    assert n_ee == 5 * (4 + 4 + 4 + 9 + 7)  # ee_disp/ee_dist to itself, sq, exp, dots, products
    for pos in (real_positions, synth_positions):
        f = pool.evaluate(pos)
        assert np.all(f[:, const] == f[:1, const])
    # every other feature varies on a noisy take
    noisy = synth_positions + np.random.default_rng(2).normal(0.0, 0.01, synth_positions.shape)
    std = pool.evaluate(noisy).std(axis=0)
    assert std[~const].min() > 1e-9
    assert std[const].max() == 0.0


def test_spec_round_trip(pool: FeaturePool, synth_positions: np.ndarray) -> None:
    p2 = FeaturePool(fps=60.0, window=9, floor_y=-1.2, exp_clip=6.0)
    names = ["vel.y[right_hand]", "exp(acc.x[head])", "sq(root_pos.x[left_knee])", "parent_angle[left_foot]"]
    c = p2.compile(names)
    spec = json.loads(json.dumps(c.spec()))  # plain data
    assert spec["names"] == names and spec["fps"] == 60.0 and spec["window"] == 9
    assert spec["floor_y"] == -1.2
    c2 = compile_from_spec(spec)
    assert c2.names == names
    np.testing.assert_array_equal(_stepped(c2, synth_positions), _stepped(c, synth_positions))
    np.testing.assert_array_equal(
        _stepped(CompiledFeatures.from_spec(spec), synth_positions), _stepped(c, synth_positions)
    )
    with pytest.raises(ValueError, match="version"):
        compile_from_spec({**spec, "version": 99})
    with pytest.raises(KeyError):
        compile_from_spec({**spec, "names": ["no_such_feature[head]"]})
    with pytest.raises(ValueError):
        c.step(np.zeros((14, 3)))
