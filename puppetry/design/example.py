"""``puppet design example``'s synthetic design: designer takes, a ready DESIGN.toml and a
labelled naive-user test session, to try ``puppet design fit`` and ``evaluate`` without a sensor.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from puppetry.performance import Performance, write_performance

#: Seconds of designer free motion (``mimics = "none"``) that ``design example`` writes by
#: default. Off: measured on bench/bench_design_e2e.py (--compare-none --free-s 30, 5 creatures
#: x 5 naive users), 30 s of it raised the None row (shark raw 81.6 -> 89.8 %) and frame accuracy
#: (mean +1.1 points) but not class accuracy (raw +0.2, fast-rule -0.1 points: spider's cycles
#: lost what the others gained), so the example stays as it was; ``--free-s 30`` adds it.
EXAMPLE_FREE_S = 0.0


def write_example(
    creature_name: str,
    out_dir: str | Path,
    seed: int = 0,
    cycle_s: float = 10.0,
    rest_s: float = 10.0,
    user_body: str = "slim",
    rest_noise: str = "full",
    free_s: float | None = None,
) -> dict[str, Path]:
    """Synthetic designer takes, DESIGN.toml and a labelled naive-user test in ``out_dir``.

    Each cycle take repeats its cycle for about ``cycle_s`` seconds (at least 4 times); the rest
    take lasts ``rest_s``, with ``rest_noise`` ("full" or "light") sensor noise. The test user (body ``user_body``, never the designer's) performs a
    labelled session of rest, cycles and free motion, with a separate rest recording.

    With ``free_s`` > 0 (default :data:`EXAMPLE_FREE_S`, off) the designer also records that many
    seconds of free motion mimicking nothing (``free.mcap``, light sensor noise, listed as
    ``mimics = "none"``: extra None-class data). It is drawn from its own generator (seeded by
    ``(seed, 1)``), so every other file, the test user's session included, is the same with or
    without it, and the free motion is never the test user's.

    Returns the written paths by role (``design``, ``rom``, ``rest``, ``cycle:<name>``,
    ``none`` (with a free-motion take), ``user``, ``user_rest``, ``labels``).
    """
    from puppetry.creatures import load_creature
    from puppetry.design.evaluate import naive_session
    from puppetry.synth import NoiseConfig, designer_takes, free_motion_take, preset, rest_take

    creature = load_creature(creature_name)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    designer = preset("designer")
    fps = float(creature.clips[0].fps)
    takes = designer_takes(creature, designer, rng, repetitions=4)
    for clip in creature.cycles:
        reps = max(4, math.ceil(cycle_s * clip.fps / clip.num_frames))
        if reps > 4:  # a longer take of this cycle (the ROM take above does not depend on cycle_s)
            takes[clip.name] = designer_takes(creature, designer, rng, repetitions=reps)[clip.name]
    paths: dict[str, Path] = {}
    meta = {"synth": "design example", "seed": str(seed)}
    lines = [
        f"# Synthetic design of the {creature.name} (puppet design example, seed {seed}).",
        "# Format: docs/design-toml.md",
        f'creature = "{creature.name}"',
        'designer = "synthetic designer"',
        f"seed = {seed}",
        "",
    ]
    for clip in creature.clips:
        fname = "rom.mcap" if clip.role == "rom" else f"cycle-{clip.name}.mcap"
        write_performance(out / fname, takes[clip.name], meta)
        mimics = "rom" if clip.role == "rom" else f"cycle:{clip.name}"
        paths[mimics] = out / fname
        lines += ["[[take]]", f'file = "{fname}"', f'mimics = "{mimics}"', ""]
    noise = NoiseConfig.light() if rest_noise == "light" else NoiseConfig.full()
    rest = rest_take(designer, rest_s, rng, fps=fps, noise=noise)
    write_performance(out / "rest.mcap", rest, meta)
    paths["rest"] = out / "rest.mcap"
    lines += ["[[take]]", 'file = "rest.mcap"', 'mimics = "rest"', ""]
    free = EXAMPLE_FREE_S if free_s is None else float(free_s)
    if free > 0:
        # Its own stream: drawing from ``rng`` would change the test user's session.
        free_rng = np.random.default_rng((seed, 1))
        take = free_motion_take(designer, free, free_rng, fps=fps, noise=NoiseConfig.light())
        write_performance(out / "free.mcap", take, meta)
        paths["none"] = out / "free.mcap"
        lines += ["# free motion mimicking nothing: extra None-class data",
                  "[[take]]", 'file = "free.mcap"', 'mimics = "none"', ""]
    lines += ["[classifier]", 'recipe = "robust"', ""]
    (out / "DESIGN.toml").write_text("\n".join(lines))
    paths["design"] = out / "DESIGN.toml"

    session = naive_session(creature, user_body, rng)

    def perf(p: np.ndarray, source: str) -> Performance:
        ok = np.all(np.isfinite(p), axis=-1)
        return Performance(np.arange(p.shape[0]) / session.fps, p, ok.astype(np.float64),
                           source=source, fps=session.fps)

    write_performance(out / "test-user.mcap", perf(session.positions, "synth:user-session"),
                      {**meta, "body": user_body})
    write_performance(out / "test-user-rest.mcap", perf(session.rest, "synth:user-rest"),
                      {**meta, "body": user_body})
    rows = ["# labels of test-user.mcap: seconds from its first frame (docs/design-toml.md)",
            "start_s,end_s,label"]
    rows += [f"{a:.4f},{b:.4f},{lab}" for a, b, lab in session.segments]
    (out / "test-user.labels.csv").write_text("\n".join(rows) + "\n")
    paths["user"] = out / "test-user.mcap"
    paths["user_rest"] = out / "test-user-rest.mcap"
    paths["labels"] = out / "test-user.labels.csv"
    return paths
