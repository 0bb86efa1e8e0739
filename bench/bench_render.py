"""Benchmark: the offline renderer's frames per second (moderngl on EGL, llvmpipe).

The mammoth (5,226 vertices, 10,348 triangles, GPU-skinned) walking beside a synthetic
performer, at 640x360 and 1280x720, with and without 4x multisampling. Rows:

- ``gl``: :meth:`SceneRenderer.render` only (upload joint matrices, draw both panels, resolve,
  read the pixels into numpy);
- ``gl+hud``: plus the Pillow HUD;
- ``mp4``: :func:`render_take` end to end on a recorded take (reading, HUD, x264 encoding
  through imageio-ffmpeg), frames / wall time.

Writes bench/results/render.json. Run: ``.venv/bin/python bench/bench_render.py [--quick]``.
"""

from __future__ import annotations

import os

# Thread pools pinned before numpy loads (llvmpipe's own raster threads are left alone: they
# are the renderer).
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import common  # noqa: F401 - puts the repository on sys.path
import numpy as np
from common import print_table, write_result

from protocol import frames as f
from protocol.recording import write_frames
from puppetry.creatures import load_creature
from puppetry.rig.dofs import dof_set_id
from puppetry.synth import takes
from puppetry.synth.body import Body
from tools.render.gl import SceneRenderer
from tools.render.hud import HudInfo, draw_hud
from tools.render.take import read_take, resolve_rig
from tools.render.video import RenderOptions, render_take

SIZES = ((640, 360), (1280, 720))


def _fps(fn: object, n: int, trials: int) -> float:
    """Median over trials of frames per second of ``n`` calls of ``fn(k)``."""
    rates = []
    for _ in range(trials):
        t = time.perf_counter()
        for k in range(n):
            fn(k)  # type: ignore[operator]
        rates.append(n / (time.perf_counter() - t))
    return round(statistics.median(rates), 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer frames and trials")
    args = ap.parse_args()
    n, trials = (20, 1) if args.quick else (60, 3)
    c = load_creature("mammoth")
    walk = c.clip("walk").values
    perf = takes.naive_user_take(c, "walk", Body(), np.random.default_rng(0), seconds=4.0)
    info = HudInfo(
        creature="mammoth",
        time_s=1.0,
        frame=1,
        num_frames=n,
        pose_seq=1,
        classes=["walk", "trunk_swing", "ear_flap"],
        fill=[0.8, 0.1, 0.0],
        active=0,
        decision=0,
        weight=0.7,
        has_state=True,
        skeleton_flags=1,
    )

    figures: dict[str, dict[str, float]] = {}
    for w, h in SIZES:
        for samples in (0, 4):
            with SceneRenderer(c, w, h, samples=samples) as r:

                def gl(k: int, r: SceneRenderer = r) -> None:
                    r.render(
                        walk[k % len(walk)], perf.positions[k % len(perf)], perf.conf[k % len(perf)]
                    )

                def gl_hud(k: int, r: SceneRenderer = r) -> None:
                    draw_hud(r.render(walk[k % len(walk)], perf.positions[k % len(perf)]), info)

                gl(0)  # shader compilation and first upload are not per-frame costs
                row = f"{w}x{h} msaa{samples}"
                figures[row] = {
                    "gl_fps": _fps(gl, n, trials),
                    "gl_hud_fps": _fps(gl_hud, n, trials),
                }

    # End to end: a recorded take rendered to MP4.
    with tempfile.TemporaryDirectory() as tmp:
        rec = Path(tmp) / "take.mcap"
        frames: list[tuple[str, f.Frame]] = []
        ds = dof_set_id(c.name, c.dof_names)
        for k, sk in enumerate(perf.to_frames(t0_ns=1_000_000_000)[:n]):
            frames.append(("capture.skeleton", sk))
            frames.append(
                (
                    "creature.pose",
                    f.CreaturePose(
                        seq=k, t_ns=sk.t_ns, dof_set=ds, values=walk[k % len(walk)].tolist()
                    ),
                )
            )
        write_frames(rec, frames)
        take = read_take(rec)
        binding = resolve_rig(take)
        for w, h in SIZES:
            for samples in (0, 4):
                opts = RenderOptions(width=w, height=h, fps=30.0, samples=samples)
                rep = render_take(take, binding, Path(tmp) / "out.mp4", opts, progress=False)
                figures[f"{w}x{h} msaa{samples}"]["mp4_fps"] = round(rep.render_fps, 1)

    print_table(figures, "offline renderer, mammoth + performer (frames per second)")
    path = write_result(
        "render",
        {
            "figures": figures,
            "params": {
                "frames": n,
                "trials": trials,
                "creature": "mammoth",
                "vertices": c.mesh.num_vertices,
                "triangles": int(c.mesh.triangles.shape[0]),
            },
        },
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
