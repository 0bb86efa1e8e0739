"""``puppet synth``: write synthetic performer recordings (MCAP) for tests and the demo.

- ``puppet synth designer CREATURE -o DIR``: the designer's takes, one recording per clip, named
  ``<creature>-<clip>.mcap``;
- ``puppet synth user CREATURE CYCLE -o FILE``: a naive user mimicking one cycle (body, tempo,
  amplitude, style, distance, offset, yaw to the sensor);
- ``puppet synth free -o FILE``: free motion mimicking nothing;
- ``puppet synth rest -o FILE``: standing at rest.

Every take is seeded (``--seed``, default 0), so a command line reproduces its file's frames.
Frames go on ``capture.skeleton``, as a live capture service would publish them.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any

import numpy as np

from puppetry.performance import write_performance
from puppetry.rig.model import Creature
from puppetry.synth import body as synth_body
from puppetry.synth import takes

log = logging.getLogger("puppet.synth")

def _load_creature(name: str) -> Creature:
    """The named built-in creature (imported late: the registry is heavy and optional here)."""
    try:
        from puppetry.creatures import load_creature  # type: ignore[attr-defined]
    except ImportError as exc:
        raise SystemExit(f"puppet synth: no creature registry to load {name!r} from: {exc}") from exc
    return load_creature(name)  # type: ignore[no-any-return]


def _body(args: argparse.Namespace) -> synth_body.Body:
    b = synth_body.preset(args.body)
    return b.scaled(args.height) if args.height else b


def _common(p: argparse.ArgumentParser, default_body: str) -> None:
    p.add_argument("--body", default=default_body, choices=sorted(synth_body.PRESETS),
                   help=f"body preset (default {default_body})")
    p.add_argument("--height", type=float, default=None, help="override the stature, metres")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")


def _cmd_designer(args: argparse.Namespace) -> int:
    creature = _load_creature(args.creature)
    rng = np.random.default_rng(args.seed)
    out = Path(args.output)
    for clip, perf in takes.designer_takes(creature, _body(args), rng,
                                           repetitions=args.repetitions).items():
        path = out / f"{creature.name}-{clip}.mcap"
        n = write_performance(path, perf, {"synth": "designer", "seed": str(args.seed)})
        log.info("wrote %s (%d frames)", path, n)
    return 0


def _cmd_user(args: argparse.Namespace) -> int:
    creature = _load_creature(args.creature)
    rng = np.random.default_rng(args.seed)
    perf = takes.naive_user_take(
        creature, args.cycle, _body(args), rng, tempo=args.tempo, amplitude=args.amplitude,
        style=args.style, seconds=args.seconds, distance_m=args.distance, offset_m=args.offset,
        yaw_deg=args.yaw,
    )
    n = write_performance(Path(args.output), perf, {"synth": "user", "seed": str(args.seed)})
    log.info("wrote %s (%d frames)", args.output, n)
    return 0


def _cmd_free(args: argparse.Namespace) -> int:
    rng = np.random.default_rng(args.seed)
    perf = takes.free_motion_take(_body(args), args.seconds, rng, distance_m=args.distance)
    n = write_performance(Path(args.output), perf, {"synth": "free", "seed": str(args.seed)})
    log.info("wrote %s (%d frames)", args.output, n)
    return 0


def _cmd_rest(args: argparse.Namespace) -> int:
    rng = np.random.default_rng(args.seed)
    perf = takes.rest_take(_body(args), args.seconds, rng, distance_m=args.distance)
    n = write_performance(Path(args.output), perf, {"synth": "rest", "seed": str(args.seed)})
    log.info("wrote %s (%d frames)", args.output, n)
    return 0


def register(subparsers: Any) -> None:
    """Add ``puppet synth {designer,user,free,rest}``."""
    p = subparsers.add_parser("synth", help="write synthetic performer recordings",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="synth_command", metavar="KIND", required=True)

    d = sub.add_parser("designer", help="the designer's takes of a creature, one file per clip")
    d.add_argument("creature")
    d.add_argument("-o", "--output", required=True, help="output directory")
    d.add_argument("--repetitions", type=int, default=4, help="cycle repetitions per take")
    _common(d, "designer")
    d.set_defaults(func=_cmd_designer)

    u = sub.add_parser("user", help="a naive user mimicking one cycle")
    u.add_argument("creature")
    u.add_argument("cycle")
    u.add_argument("-o", "--output", required=True, help="output .mcap file")
    u.add_argument("--tempo", type=float, default=1.0, help="speed relative to the clip")
    u.add_argument("--amplitude", type=float, default=1.0, help="size relative to the designer")
    u.add_argument("--style", type=float, default=0.3, help="idiosyncrasy 0..1")
    u.add_argument("--seconds", type=float, default=5.0)
    u.add_argument("--distance", type=float, default=synth_body.DEFAULT_DISTANCE_M,
                   help="metres from the sensor")
    u.add_argument("--offset", type=float, default=0.0, help="metres to the side (+ = +x)")
    u.add_argument("--yaw", type=float, default=0.0, help="degrees turned to the user's left")
    _common(u, "slim")
    u.set_defaults(func=_cmd_user)

    for name, helptext, func, secs in (
        ("free", "free motion mimicking nothing", _cmd_free, 60.0),
        ("rest", "standing at rest", _cmd_rest, 10.0),
    ):
        q = sub.add_parser(name, help=helptext)
        q.add_argument("-o", "--output", required=True, help="output .mcap file")
        q.add_argument("--seconds", type=float, default=secs)
        q.add_argument("--distance", type=float, default=synth_body.DEFAULT_DISTANCE_M)
        _common(q, "designer")
        q.set_defaults(func=func)
