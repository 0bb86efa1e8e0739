"""Benchmark: FK + linear blend skinning for one frame, on one core.

Two rigs:

- synthetic: 20,000 vertices, 40 joints (a quadruped-like tree: spine, neck/head, tail, four
  legs), 58 rotation DOFs, every vertex with 4 non-zero influences (the worst case);
- the Khronos Fox (1,728 vertices, 24 joints, its sidecar DOFs), if the shared data is present.

Each figure is the median (and minimum) wall time of ``Creature.skin(values)`` (DOFs -> local ->
global -> skinning matrices -> vertices) over many random DOF vectors, plus the stages on their
own. Writes bench/results/skinning.json.

Run: ``.venv/bin/python bench/bench_skinning.py``.
"""

from __future__ import annotations

import os

# One-core figures: BLAS/OpenMP thread pools must be pinned before numpy is imported.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from puppetry.rig.model import Creature, Dof, Mesh, Rig, skin_vertices

sys.path.insert(0, str(REPO / "bench"))
import common

GOAL_MS = 1.0


def synthetic_creature(num_vertices: int = 20_000, seed: int = 0) -> Creature:
    """A 40-joint quadruped-like rig with a 20k-vertex cloud skinned to its 4 nearest joints."""
    rng = np.random.default_rng(seed)
    parents: list[int] = [-1]
    offsets: list[tuple[float, float, float]] = [(0.0, 1.0, 0.0)]

    def chain(parent: int, n: int, step: tuple[float, float, float]) -> int:
        for _ in range(n):
            parents.append(parent)
            offsets.append(step)
            parent = len(parents) - 1
        return parent

    spine_end = chain(0, 9, (0.0, 0.0, 0.1))  # 10 spine joints with the root
    chain(spine_end, 5, (0.0, 0.05, 0.08))  # neck + head
    chain(0, 5, (0.0, 0.0, -0.12))  # tail
    for side in (-1.0, 1.0):
        chain(spine_end, 5, (0.02 * side, -0.15, 0.0))  # front legs
        chain(0, 5, (0.02 * side, -0.15, 0.0))  # hind legs
    nj = len(parents)
    assert nj == 40
    rest = np.tile(np.eye(4), (nj, 1, 1))
    rest[:, :3, 3] = offsets
    names = [f"j{k}" for k in range(nj)]
    rig0 = Rig(names, np.array(parents), rest, np.tile(np.eye(4), (nj, 1, 1)))
    glob = rig0.rest_global()
    rig = Rig(names, np.array(parents), rest, np.linalg.inv(glob))
    # Vertices scattered around the joints; influences = the 4 nearest joints, inverse distance.
    centre = rng.integers(0, nj, num_vertices)
    verts = glob[centre, :3, 3] + rng.normal(scale=0.05, size=(num_vertices, 3))
    dist = np.linalg.norm(verts[:, None, :] - glob[None, :, :3, 3], axis=2)
    joints = np.ascontiguousarray(np.argsort(dist, axis=1)[:, :4])
    w = 1.0 / (np.take_along_axis(dist, joints, axis=1) + 1e-3)
    w /= w.sum(axis=1, keepdims=True)
    tri = rng.integers(0, num_vertices, size=(num_vertices * 2, 3))
    mesh = Mesh(vertices=verts, triangles=tri, joints=joints, weights=w)
    dofs: list[Dof] = []
    for k in range(1, nj):
        axes = [(1.0, 0.0, 0.0)] if k % 2 else [(1.0, 0.0, 0.0), (0.0, 0.0, 1.0)]
        for a, axis in enumerate(axes):
            dofs.append(Dof(f"j{k}_r{a}", f"j{k}", "rot", axis, -1.0, 1.0, 0.0))
    return Creature("synthetic", rig, mesh, dofs)


def _time(fn: Callable[[], object], repeats: int = 300) -> dict[str, float]:
    for _ in range(10):  # warm caches (the skinning operator is built on the first call)
        fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    a = np.array(ts) * 1e3
    return {
        "median_ms": float(np.median(a)),
        "min_ms": float(a.min()),
        "p90_ms": float(np.percentile(a, 90)),
    }


def bench(creature: Creature, seed: int = 1) -> dict[str, object]:
    rng = np.random.default_rng(seed)
    poses = rng.uniform(creature.lower(), creature.upper(), size=(64, creature.num_dofs))
    it = iter(range(1 << 62))

    def pose() -> np.ndarray:
        return poses[next(it) % len(poses)]

    local = creature.local_transforms(poses[0])
    glob = creature.rig.global_transforms(local)
    skin_m = glob @ creature.rig.inverse_bind
    return {
        "vertices": creature.mesh.num_vertices,
        "joints": creature.rig.num_joints,
        "dofs": creature.num_dofs,
        "total_skin": _time(lambda: creature.skin(pose())),
        "local_transforms": _time(lambda: creature.local_transforms(pose())),
        "global_transforms": _time(lambda: creature.rig.global_transforms(local)),
        "skin_vertices": _time(lambda: skin_vertices(creature.mesh, skin_m)),
        "fk_total": _time(lambda: creature.global_transforms(pose())),
        "batch_30_frames_per_frame_ms": _time(lambda: creature.skin(poses[:30]), repeats=50)[
            "median_ms"
        ]
        / 30.0,
    }


def main() -> None:
    results: dict[str, object] = {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "threads": 1,
        "goal_ms": GOAL_MS,
    }
    results["synthetic_20k_40j"] = bench(synthetic_creature())
    fox_note = None
    try:
        from puppetry.creatures.fox import load_fox

        results["fox"] = bench(load_fox())
    except (FileNotFoundError, ImportError) as e:  # the shared data may be absent
        fox_note = str(e)
        results["fox"] = {"skipped": fox_note}
    figures = {}
    for key, row in (("synthetic_20k_40j", "synthetic 20k verts, 40 joints"), ("fox", "Khronos Fox 1.7k verts, 24 joints")):
        r = results[key]
        assert isinstance(r, dict)
        if "skipped" not in r:
            figures[row] = {
                "fk_skin_ms": r["total_skin"]["median_ms"],
                "min_ms": r["total_skin"]["min_ms"],
                "p90_ms": r["total_skin"]["p90_ms"],
                "fk_ms": r["fk_total"]["median_ms"],
                "skin_vertices_ms": r["skin_vertices"]["median_ms"],
                "batch30_ms_per_frame": r["batch_30_frames_per_frame_ms"],
            }
    out = common.write_result("skinning", {"figures": figures, **results})
    for key in ("synthetic_20k_40j", "fox"):
        r = results[key]
        assert isinstance(r, dict)
        if "skipped" in r:
            print(f"{key}: skipped ({r['skipped']})")
            continue
        t = r["total_skin"]
        print(
            f"{key}: V={r['vertices']} J={r['joints']} N={r['dofs']}  FK+skin one frame "
            f"median {t['median_ms']:.3f} ms (min {t['min_ms']:.3f}, p90 {t['p90_ms']:.3f})  "
            f"[local {r['local_transforms']['median_ms']:.3f}, global "
            f"{r['global_transforms']['median_ms']:.3f}, skin_vertices "
            f"{r['skin_vertices']['median_ms']:.3f}; batched x30 "
            f"{r['batch_30_frames_per_frame_ms']:.3f} ms/frame]"
        )
    syn = results["synthetic_20k_40j"]
    assert isinstance(syn, dict)
    ok = syn["total_skin"]["median_ms"] < GOAL_MS
    print(f"goal < {GOAL_MS} ms on one core: {'met' if ok else 'NOT met'}; wrote {out}")


if __name__ == "__main__":
    main()
