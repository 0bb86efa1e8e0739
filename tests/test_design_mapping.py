"""Direct feature mapping (paper section 4.2.1): puppetry.design.mapping.

Real creatures (mammoth, spider), synthetic designer takes with a fixed seed, the real feature
pool. Each fit costs well under a second, so fits are module-scoped fixtures.
"""

from __future__ import annotations

import itertools
import json
import time

import numpy as np
import pytest

from puppetry.creatures import load_creature
from puppetry.design.mapping import (
    CREATURE_TO_PERFORMER,
    CycleData,
    DirectMapping,
    MappingConfig,
    cycle_data_from_take,
    fit_direct_mapping,
    normalised_dof,
    principal_direction,
    rom_dof_segments,
    solve_blend_weights,
)
from puppetry.features.pool import FeaturePool
from puppetry.rig.model import Clip, Creature, Dof, Mesh, Rig, trs_matrix
from puppetry.rig.rom import generate_rom
from puppetry.synth.body import PRESETS
from puppetry.synth.takes import designer_takes, naive_user_take

SEED = 0
CONFIG = MappingConfig()


@pytest.fixture(scope="module")
def pool() -> FeaturePool:
    return FeaturePool(fps=30.0)


class Fitted:
    """A creature, its designer takes' features and the mapping fitted from them."""

    def __init__(self, name: str, pool: FeaturePool, config: MappingConfig = CONFIG) -> None:
        self.creature = load_creature(name)
        self.takes = designer_takes(self.creature, PRESETS["designer"], np.random.default_rng(SEED))
        self.features = {k: pool.evaluate(v.filled_positions()) for k, v in self.takes.items()}
        self.cycles = [cycle_data_from_take(c, self.features[c.name]) for c in self.creature.cycles]
        rom = self.creature.rom
        assert rom is not None
        t0 = time.perf_counter()
        self.mapping = fit_direct_mapping(
            self.creature, pool, self.features["rom"], rom.values, self.cycles, config
        )
        self.fit_s = time.perf_counter() - t0


@pytest.fixture(scope="module")
def fitted(pool: FeaturePool) -> dict[str, Fitted]:
    return {name: Fitted(name, pool) for name in ("mammoth", "spider")}


CREATURES = ["mammoth", "spider"]


def _swap_sides(name: str) -> str:
    return name.replace("left_", "@").replace("right_", "left_").replace("@", "right_")


# -- the fitted mappings ---------------------------------------------------------------------


@pytest.mark.parametrize("name", CREATURES)
def test_every_dof_gets_features_with_simplex_weights(fitted: dict[str, Fitted], name: str) -> None:
    f = fitted[name]
    m = f.mapping
    assert [r.dof for r in m.reports] == f.creature.dof_names
    for r in m.reports:
        assert 1 <= len(r.selected) <= CONFIG.max_features, r.dof
        beta = np.array([s.beta for s in r.selected])
        assert np.all(beta >= 0.0), r.dof
        assert beta.sum() == pytest.approx(1.0, abs=1e-6), r.dof
        assert r.solver in ("osqp", "single"), (r.dof, r.solver)
    # A and b are the betas times the line fits, over the union of the used features.
    assert m.A.shape == (f.creature.num_dofs, len(m.feature_names))
    assert list(m.feature_indices) == sorted(m.feature_indices)
    dense = m.A.toarray()
    for i, r in enumerate(m.reports):
        want = np.zeros(len(m.feature_names))
        for s in r.selected:
            if s.beta > 0:
                want[m.feature_names.index(s.name)] += s.beta * s.a
        np.testing.assert_allclose(dense[i], want, rtol=1e-12, atol=1e-15)
        assert m.b[i] == pytest.approx(sum(s.beta * s.b for s in r.selected), abs=1e-12)
    assert np.all(dense.any(axis=0)), "every column of A is used by some DOF"


@pytest.mark.parametrize("name", CREATURES)
def test_first_pick_on_tagged_marker_and_selection_within_epsilon(
    fitted: dict[str, Fitted], name: str, pool: FeaturePool
) -> None:
    f = fitted[name]
    for r, d in zip(f.mapping.reports, f.creature.dofs):
        first = pool.index(r.first_pick)
        assert first in set(pool.marker_indices(d.tag).tolist()), (r.dof, r.first_pick)
        assert r.selected[0].name == r.first_pick
        assert r.selected[0].E_select == pytest.approx(r.E_hat)
        for s in r.selected:
            assert s.E_select < (1.0 + CONFIG.epsilon) * r.E_hat + 1e-12, (r.dof, s.name)
            assert not pool.defs[s.index].constant
            assert s.E == pytest.approx(
                CONFIG.w_mm * s.E_MM
                + CONFIG.w_ao * s.E_AO
                + CONFIG.w_sd * s.E_SD
                + CONFIG.w_st * s.E_ST
            )
        # The tagged marker's best is the first pick: nothing on that marker that was eligible
        # scored better (the selected ones from the tagged marker are all >= E_hat).
        tagged = set(pool.marker_indices(d.tag).tolist())
        for s in r.selected:
            if s.index in tagged:
                assert s.E_select >= r.E_hat - 1e-12


@pytest.mark.parametrize("name", CREATURES)
def test_symmetric_pairs_select_mirrored_features(
    fitted: dict[str, Fitted], name: str, pool: FeaturePool
) -> None:
    f = fitted[name]
    mirror = pool.mirror()
    pairs = 0
    for r, d in zip(f.mapping.reports, f.creature.dofs):
        if d.symmetric is None:
            continue
        pairs += 1
        other = f.mapping.report(d.symmetric)
        assert other.partner == r.dof and r.partner == other.dof
        assert [mirror[s.index] for s in r.selected] == [s.index for s in other.selected]
        assert [_swap_sides(s.name) for s in r.selected] == [s.name for s in other.selected]
        assert other.E_hat == pytest.approx(r.E_hat)
        # Same-side rule: a left DOF never reads a right joint, and vice versa.
        bad = "right_" if d.tag.startswith("left_") else "left_"
        assert not any(bad in s.name for s in r.selected), r.dof
    assert pairs >= 8


@pytest.mark.parametrize("name", CREATURES)
def test_mapping_reproduces_the_designer_rom_take(fitted: dict[str, Fitted], name: str) -> None:
    f = fitted[name]
    rom = f.creature.rom
    assert rom is not None
    y = f.mapping.apply(f.features["rom"])
    segs = rom_dof_segments(f.creature, rom.num_frames)
    r = np.array(
        [np.corrcoef(y[s0:s1, i], rom.values[s0:s1, i])[0, 1] for i, (s0, s1) in enumerate(segs)]
    )
    print(f"{name}: ROM reproduction r median {np.median(r):.3f} min {r.min():.3f}")
    assert np.median(r) > 0.95
    assert np.mean(r > 0.9) >= 0.9
    assert r.min() > 0.75
    # Outside its own segment a DOF mostly stays near rest. Not exactly: DOFs sharing a tag
    # (the mammoth's trunk has four on the right arm) see each other's mimics (cross-talk).
    rng_ = f.creature.upper() - f.creature.lower()
    dev = np.array(
        [
            np.mean(np.abs(np.r_[y[:s0, i], y[s1:, i]] - f.creature.dofs[i].rest)) / rng_[i]
            for i, (s0, s1) in enumerate(segs)
        ]
    )
    print(
        f"{name}: mean |y - rest| outside the DOF's segment, fraction of range: median "
        f"{np.median(dev):.3f} max {dev.max():.3f}"
    )
    assert np.median(dev) < 0.12
    assert dev.max() < 0.4


@pytest.mark.parametrize("name", CREATURES)
def test_naive_user_stays_mostly_within_ranges(
    fitted: dict[str, Fitted], name: str, pool: FeaturePool
) -> None:
    f = fitted[name]
    lo, hi = f.creature.lower(), f.creature.upper()
    margin = 0.1 * (hi - lo)
    inside = []
    for k, clip in enumerate(f.creature.cycles):
        take = naive_user_take(
            f.creature, clip.name, PRESETS["designer"], np.random.default_rng(100 + k), style=0.3
        )
        y = f.mapping.apply(pool.evaluate(take.filled_positions()))
        assert np.all(np.isfinite(y))
        inside.append(np.mean((y >= lo - margin) & (y <= hi + margin)))
    print(f"{name}: naive-user frames x DOFs within range (+10 %): {np.round(inside, 3)}")
    assert np.mean(inside) > 0.85
    assert min(inside) > 0.8


def test_e_st_only_for_dofs_a_cycle_moves(fitted: dict[str, Fitted]) -> None:
    f = fitted["mammoth"]
    moved = np.max(np.stack([c.mask for c in f.cycles]), axis=0) > 0
    assert moved.any() and not moved.all()
    for r, m in zip(f.mapping.reports, moved):
        st = np.array([s.E_ST for s in r.selected])
        if m:
            assert np.all(st > 0), r.dof
        else:
            assert np.all(st == 0), r.dof


def test_spider_fit_is_timed(fitted: dict[str, Fitted]) -> None:
    # The 5 s budget is checked by bench/bench_design.py, not here (timed tests flake under load).
    f = fitted["spider"]
    assert f.creature.num_dofs == 23
    print(
        f"spider ({f.creature.num_dofs} DOFs x {f.features['rom'].shape[1]} features): "
        f"fit {f.fit_s:.3f} s"
    )
    assert f.fit_s > 0.0


def test_reports_tables_and_round_trip(fitted: dict[str, Fitted]) -> None:
    m = fitted["mammoth"].mapping
    counts = m.feature_type_counts()
    assert sum(counts.values()) == sum(len(r.selected) for r in m.reports)
    assert list(counts.values()) == sorted(counts.values(), reverse=True)
    assert sum(m.feature_type_frequencies().values()) == pytest.approx(1.0)
    # Velocity/acceleration features never drive a ROM mimic (Table 3 lists none either).
    assert not any(k in ("vel", "acc") for k in counts)
    t4 = m.format_table4()
    for r in m.reports:
        assert r.dof in t4
        assert max(r.selected, key=lambda s: s.beta).name in t4
    assert "Frequency" in m.format_table3()
    back = DirectMapping.from_dict(json.loads(json.dumps(m.to_dict())))
    x = fitted["mammoth"].features["walk"][:50]
    np.testing.assert_allclose(back.apply(x), m.apply(x), rtol=1e-12, atol=1e-12)
    assert back.reports[3].selected == m.reports[3].selected


def test_paper_normalisation_divides_by_the_range_once(pool: FeaturePool) -> None:
    f = Fitted("spider", pool, MappingConfig(range_normalisation="paper"))
    g = Fitted("spider", pool)
    rng_ = {d.name: d.upper - d.lower for d in f.creature.dofs}
    # Same features and takes: the paper's E_MM / E_ST are the scale-free ones times the range.
    for rp, rs in zip(f.mapping.reports, g.mapping.reports):
        by_name = {s.name: s for s in rs.selected}
        for s in rp.selected:
            if s.name in by_name:
                assert s.E_MM == pytest.approx(by_name[s.name].E_MM * rng_[rp.dof], rel=1e-9)
                assert s.E_ST == pytest.approx(by_name[s.name].E_ST * rng_[rp.dof], rel=1e-9)


def test_paper_literal_options_still_fit(pool: FeaturePool) -> None:
    cfg = MappingConfig(
        sd_mode="paper",
        min_rom_correlation=0.0,
        lateral_same_side=False,
        range_normalisation="paper",
        max_features=3,
    )
    f = Fitted("mammoth", pool, cfg)
    for r in f.mapping.reports:
        assert 1 <= len(r.selected) <= 3
        assert sum(s.beta for s in r.selected) == pytest.approx(1.0, abs=1e-6)
        for s in r.selected:
            x_sd = np.exp(-np.std(f.features["rom"][:, s.index][_segment(f, r.dof)]))
            assert s.E_SD == pytest.approx(x_sd, rel=1e-9)


def _segment(f: Fitted, dof: str) -> slice:
    s0, s1 = rom_dof_segments(f.creature, f.features["rom"].shape[0])[f.creature.dof_index(dof)]
    return slice(s0, s1)


def test_input_validation(fitted: dict[str, Fitted], pool: FeaturePool) -> None:
    f = fitted["mammoth"]
    rom = f.creature.rom
    assert rom is not None
    with pytest.raises(ValueError):
        fit_direct_mapping(f.creature, pool, f.features["rom"][:, :10], rom.values)
    with pytest.raises(ValueError):
        fit_direct_mapping(f.creature, pool, f.features["rom"][:-1], rom.values)
    bad = CycleData("x", f.cycles[0].features, f.cycles[0].values[:, :3], f.cycles[0].mask)
    with pytest.raises(ValueError):
        fit_direct_mapping(f.creature, pool, f.features["rom"], rom.values, [bad])
    with pytest.raises(ValueError):
        MappingConfig(extreme_tolerance=0.7)


def test_cycle_data_averages_repetitions() -> None:
    clip = Clip("c", "cycle", 30.0, np.arange(10.0)[:, None] * np.ones((1, 2)), np.ones(2))
    x = np.concatenate([np.arange(10.0) + 1.0, np.arange(10.0) - 1.0, np.arange(5.0)])[:, None]
    cd = cycle_data_from_take(clip, x)
    np.testing.assert_allclose(cd.features[:, 0], np.arange(10.0))  # +1 and -1 cancel
    np.testing.assert_allclose(cd.values, clip.values)
    raw = cycle_data_from_take(clip, x, average_repetitions=False)
    assert raw.features.shape == (25, 1) and raw.values[12, 0] == 2.0


def test_normalised_dof_per_side() -> None:
    s = normalised_dof(np.array([-0.05, -0.025, 0.0, 0.55, 1.1]), -0.05, 1.1, 0.0)
    np.testing.assert_allclose(s, [-1.0, -0.5, 0.0, 0.5, 1.0])
    s = normalised_dof(np.array([0.0, 0.4, 0.8]), 0.0, 0.8, 0.0)  # no lower side (a jaw)
    np.testing.assert_allclose(s, [0.0, 0.5, 1.0])


# -- E_AO on a hand-made creature -------------------------------------------------------------


def _bar_creature() -> Creature:
    """A body with three limbs: a paddle lifted up (y), one pushed sideways (x), one swung.

    Limb "lift" translates up (tagged right hand), "slide" translates along the creature's x
    (tagged left hand), "swing" rotates a horizontal bar (pointing along +z, the creature's
    forward) about x, which moves its tip mostly up/down (tagged head).
    """
    names = ["body", "lift", "slide", "swing"]
    parents = [-1, 0, 0, 0]
    offsets = [(0, 1.0, 0), (-0.4, 0.0, 0.0), (0.4, 0.0, 0.0), (0.0, 0.2, 0.5)]
    q = np.array([0.0, 0.0, 0.0, 1.0])
    rest_local = np.stack([trs_matrix(np.array(o, float), q, np.ones(3)) for o in offsets])
    bind = Rig(names, np.array(parents), rest_local, np.tile(np.eye(4), (4, 1, 1))).rest_global()
    rig = Rig(names, np.array(parents), rest_local, np.asarray(np.linalg.inv(bind), np.float64))
    verts, joints = [], []
    rng = np.random.default_rng(3)
    for j in range(4):
        cloud = bind[j, :3, 3] + 0.05 * rng.standard_normal((40, 3))
        if j == 3:  # the swing bar extends forward from its joint
            cloud = bind[j, :3, 3] + np.c_[np.zeros(40), np.zeros(40), np.linspace(0, 0.6, 40)]
        verts.append(cloud)
        joints += [[j, 0, 0, 0]] * 40
    mesh = Mesh(
        vertices=np.concatenate(verts),
        triangles=np.array([[0, 1, 2]]),
        joints=np.array(joints),
        weights=np.array([[1.0, 0, 0, 0]] * len(joints)),
    )
    dofs = [
        Dof("lift", "lift", "trans", (0, 1, 0), -0.1, 0.2, tag="right_hand"),
        Dof("slide", "slide", "trans", (1, 0, 0), -0.1, 0.2, tag="left_hand"),
        Dof("swing", "swing", "rot", (1, 0, 0), -0.5, 0.5, tag="head"),
    ]
    return Creature("bars", rig, mesh, dofs, [generate_rom(dofs, fps=30.0)])


def test_principal_direction_of_the_moving_part() -> None:
    c = _bar_creature()
    np.testing.assert_allclose(np.abs(principal_direction(c, 0)), [0, 1, 0], atol=1e-9)
    np.testing.assert_allclose(np.abs(principal_direction(c, 1)), [1, 0, 0], atol=1e-9)
    swing = principal_direction(c, 2)  # a forward bar rotated about x: its tip moves in y
    assert abs(swing[1]) > 0.95
    # Creature axes to performer axes: the creature turned about y (left stays left).
    np.testing.assert_allclose(CREATURE_TO_PERFORMER @ [1.0, 2.0, 3.0], [-1.0, 2.0, -3.0])


def test_e_ao_selects_the_matching_axis(pool: FeaturePool) -> None:
    c = _bar_creature()
    takes = designer_takes(c, PRESETS["designer"], np.random.default_rng(SEED))
    x = pool.evaluate(takes["rom"].filled_positions())
    m = fit_direct_mapping(c, pool, x, c.rom.values)  # type: ignore[union-attr]
    axes = {r.dof: pool.defs[pool.index(r.first_pick)].axis for r in m.reports}
    assert axes["lift"] == "y"  # a part moving up is driven by a y feature
    assert axes["slide"] == "x"
    # Blend weight by axis: the dominant axis carries most of it.
    for dof, want in (("lift", "y"), ("slide", "x")):
        w = sum(s.beta for s in m.report(dof).selected if pool.defs[s.index].axis == want)
        assert w > 0.5, (dof, w)
    # The same fit without the AO term loses the lift's y preference for at least one pick
    # of the mimicking arm's other axes, i.e. E_AO is what decided it.
    lift = m.report("lift")
    assert all(s.E_AO < 0.5 for s in lift.selected)
    no_ao = fit_direct_mapping(c, pool, x, c.rom.values, config=MappingConfig(w_ao=0.0))  # type: ignore[union-attr]
    picks = {pool.defs[s.index].axis for s in no_ao.report("lift").selected}
    assert picks - {"y"}, "without E_AO the lift also takes non-y features"


# -- Eq. 6 QP ----------------------------------------------------------------------------------


def _brute_force(f: np.ndarray, y: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, float]:
    """Exact minimiser by enumerating supports: the KKT system on each support, keep feasible."""
    k = f.shape[1]
    h = f.T @ (w[:, None] * f)
    g = f.T @ (w * y)
    best, best_obj = None, np.inf
    for size in range(1, k + 1):
        for sup in itertools.combinations(range(k), size):
            s = list(sup)
            kkt = np.zeros((size + 1, size + 1))
            kkt[:size, :size] = h[np.ix_(s, s)]
            kkt[:size, size] = 1.0
            kkt[size, :size] = 1.0
            rhs = np.r_[g[s], 1.0]
            sol = np.linalg.lstsq(kkt, rhs, rcond=None)[0]
            beta = np.zeros(k)
            beta[s] = sol[:size]
            if beta.min() < -1e-12:
                continue
            r = y - f @ beta
            obj = float(np.sum(w * r * r))
            if obj < best_obj:
                best, best_obj = beta, obj
    assert best is not None
    return best, best_obj


@pytest.mark.parametrize("seed", range(12))
def test_qp_matches_brute_force(seed: int) -> None:
    rng = np.random.default_rng(seed)
    m, k = 3 + int(rng.integers(0, 40)), 2 + int(rng.integers(0, 4))
    y = rng.standard_normal(m)
    f = y[:, None] + 0.7 * rng.standard_normal((m, k)) + rng.normal(0, 0.5, k)
    w = np.r_[1.0, 0.3, 0.3, np.full(m - 3, 0.05)]
    want, want_obj = _brute_force(f, y, w)
    for solver in ("osqp", "slsqp"):
        beta, used, obj = solve_blend_weights(f, y, w, solver=solver)
        assert used == solver
        assert np.all(beta >= 0) and beta.sum() == pytest.approx(1.0, abs=1e-9)
        assert obj == pytest.approx(want_obj, rel=1e-6, abs=1e-9)
        np.testing.assert_allclose(beta, want, atol=2e-4)


def test_qp_degenerate_columns_and_single_feature() -> None:
    rng = np.random.default_rng(7)
    y = rng.standard_normal(20)
    good = y + 0.01 * rng.standard_normal(20)
    f = np.c_[good, good, good + 0.0, y + 1.0]  # three identical columns, one offset
    w = np.ones(20)
    beta, used, obj = solve_blend_weights(f, y, w)
    assert used == "osqp"
    assert beta.sum() == pytest.approx(1.0, abs=1e-9) and np.all(beta >= 0)
    assert beta[1] == 0.0 and beta[2] == 0.0  # duplicates merged into the first
    _, want_obj = _brute_force(f[:, [0, 3]], y, w)
    assert obj == pytest.approx(want_obj, rel=1e-6, abs=1e-9)
    beta, used, _ = solve_blend_weights(f[:, :1], y, w)
    assert used == "single" and beta.tolist() == [1.0]


def test_qp_fallbacks_are_reported(monkeypatch: pytest.MonkeyPatch) -> None:
    from puppetry.design import mapping

    rng = np.random.default_rng(11)
    y = rng.standard_normal(15)
    f = y[:, None] + 0.5 * rng.standard_normal((15, 3))
    w = np.ones(15)
    _, want_obj = _brute_force(f, y, w)
    monkeypatch.setattr(mapping, "_solve_osqp", lambda *a, **k: None)  # OSQP "fails"
    beta, used, obj = solve_blend_weights(f, y, w)
    assert used == "slsqp" and obj == pytest.approx(want_obj, rel=1e-6)
    # An answer violating the constraints is rejected too, not silently used.
    monkeypatch.setattr(mapping, "_solve_slsqp", lambda *a, **k: np.array([2.0, -1.0, 0.0]))
    beta, used, obj = solve_blend_weights(f, y, w)
    assert used == "vertex" and beta.sum() == 1.0 and np.count_nonzero(beta) == 1
    single = [float(np.sum((y - f[:, j]) ** 2)) for j in range(3)]
    assert obj == pytest.approx(min(single))
