"""``puppet creature list | show NAME``: the built-in creatures and their contact sheets."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from puppetry.creatures import CreatureUnavailableError, list_creatures, load_creature


def cmd_list(args: argparse.Namespace) -> int:
    """A table of every built-in creature: DOFs, cycles, vertices, joints."""
    print(f"{'name':<10} {'DOFs':>4} {'vertices':>8} {'joints':>6}  cycles")
    for name in list_creatures():
        try:
            c = load_creature(name)
        except (CreatureUnavailableError, FileNotFoundError) as exc:
            # One creature's missing data must not hide the others.
            print(f"{name:<10} {'-':>4} {'-':>8} {'-':>6}  unavailable: {exc}")
            continue
        cycles = ", ".join(clip.name for clip in c.cycles) or "-"
        print(
            f"{name:<10} {c.num_dofs:>4} {c.mesh.num_vertices:>8} {c.rig.num_joints:>6}  {cycles}"
        )
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    """Render NAME's contact sheet; optionally export it as glTF + sidecar."""
    try:
        creature = load_creature(args.name)
    except KeyError as exc:
        print(exc.args[0], file=sys.stderr)
        return 2
    except (CreatureUnavailableError, FileNotFoundError) as exc:  # e.g. the Fox without Fox.glb
        print(exc, file=sys.stderr)
        return 1
    # matplotlib is imported only when a sheet is drawn: `creature list` stays light.
    from tools.viz.contact_sheet import draw_contact_sheet

    output = args.output or f"{args.name}.png"
    out = draw_contact_sheet(creature, output, frames_per_cycle=args.frames)
    print(
        f"{creature.name}: {creature.num_dofs} DOFs, cycles "
        f"{', '.join(c.name for c in creature.cycles)}; sheet {out}"
    )
    if args.export is not None:
        from puppetry.rig.sidecar import save_creature

        out_dir = Path(args.export)
        out_dir.mkdir(parents=True, exist_ok=True)
        glb, toml = save_creature(creature, out_dir / f"{creature.name}.glb")
        print(f"exported {glb} and {toml}")
    return 0


def register(subparsers: Any) -> None:
    """Add ``creature list`` and ``creature show`` to the ``puppet`` parser."""
    p = subparsers.add_parser("creature", help="built-in creatures: list, contact sheets, export")
    sub = p.add_subparsers(dest="creature_command", metavar="ACTION", required=True)
    lp = sub.add_parser("list", help="name, DOFs, vertices, joints and cycles of each creature")
    lp.set_defaults(func=cmd_list)
    sp = sub.add_parser("show", help="draw a creature's contact sheet (PNG)")
    sp.add_argument("name", help=f"one of: {', '.join(list_creatures())}")
    sp.add_argument("-o", "--output", default=None, help="PNG path (default: NAME.png)")
    sp.add_argument("--frames", type=int, default=6, help="frames shown per cycle")
    sp.add_argument(
        "--export",
        metavar="DIR",
        default=None,
        help="also write DIR/NAME.glb and DIR/NAME.toml (glTF + sidecar)",
    )
    sp.set_defaults(func=cmd_show)
