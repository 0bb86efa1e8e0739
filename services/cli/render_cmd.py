"""``puppet render RECORDING`` (video/PNG frames) and ``puppet export RECORDING`` (glTF take)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from protocol.recording import RecordingError


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must look like 1280x720, not {text!r}") from None
    if w < 32 or h < 32 or w % 2 or h % 2:
        raise argparse.ArgumentTypeError(f"size must be even and at least 32x32, not {text!r}")
    return w, h


def _fps(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"fps must be a number, not {text!r}") from None
    if not 0 < v <= 1000:
        raise argparse.ArgumentTypeError(f"fps must lie in (0, 1000], not {text!r}")
    return v


def _seconds(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"seconds must be a number, not {text!r}") from None
    if not (v >= 0 and v < float("inf")):
        raise argparse.ArgumentTypeError(f"seconds must be 0 or more, not {text!r}")
    return v


def _load(args: argparse.Namespace, prog: str) -> tuple[Any, Any] | int:
    from tools.render.take import TakeError, read_take, resolve_rig

    try:
        take = read_take(args.recording, namespace=args.namespace)
        binding = resolve_rig(take, creature=args.creature, profile=args.profile)
    except (TakeError, RecordingError, FileNotFoundError) as exc:
        print(f"puppet {prog}: error: {exc}", file=sys.stderr)
        return 2
    return take, binding


def cmd_render(args: argparse.Namespace) -> int:
    """Render the take to MP4 and/or PNG frames."""
    from tools.render.gl import RenderUnavailableError
    from tools.render.video import RenderOptions, render_take

    loaded = _load(args, "render")
    if isinstance(loaded, int):
        return loaded
    take, binding = loaded
    output = args.output
    if output is None and args.png is None:
        output = Path(args.recording).with_suffix(".mp4")
    w, h = args.size
    fps, samples = args.fps, args.samples
    if args.preview:  # half size, every other frame, no multisampling: about 4-8x faster
        w, h = max(32, w // 4 * 2), max(32, h // 4 * 2)
        fps, samples = fps / 2, 0
    opts = RenderOptions(width=w, height=h, fps=fps, hud=not args.no_hud, samples=samples,
                         start_s=args.start, duration_s=args.duration)
    try:
        report = render_take(
            take, binding, output, opts, png_dir=args.png, progress=not args.no_progress
        )
    except RenderUnavailableError as exc:
        print(f"puppet render: error: {exc}", file=sys.stderr)
        return 1
    except ValueError as exc:  # --start past the end of the take
        print(f"puppet render: error: {exc}", file=sys.stderr)
        return 2
    wrote = [str(p) for p in (report.output, report.png_dir) if p is not None]
    span = report.frames / fps
    part = f"{span:.2f} s from {args.start:g} s of a {report.take_duration_s:.2f} s take" if (
        args.start or args.duration) else f"{report.take_duration_s:.2f} s of take"
    print(
        f"{report.frames} frames ({part}, {w}x{h} at {fps:g} fps, {binding.creature.name} "
        f"via {binding.source}) in {report.seconds:.1f} s ({report.render_fps:.1f} fps, "
        f"{span / report.seconds if report.seconds > 0 else 0:.2f} s of take per second) -> "
        f"{', '.join(wrote)}"
    )
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    """Write the take as a glTF animation on the creature's rig."""
    from tools.render.export import export_take

    loaded = _load(args, "export")
    if isinstance(loaded, int):
        return loaded
    take, binding = loaded
    output = Path(args.output or Path(args.recording).with_suffix(".glb"))
    output.parent.mkdir(parents=True, exist_ok=True)
    path, clip = export_take(
        take, binding, output, fps=args.fps, name=args.name, with_clips=args.with_clips
    )
    print(
        f"{path}: animation {clip.name!r}, {clip.num_frames} keyframes at {clip.fps:g} fps "
        f"({clip.duration_s:.2f} s) on {binding.creature.name} ({binding.creature.num_dofs} DOFs)"
    )
    return 0


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", help="a recording (.mcap) holding creature.pose frames")
    p.add_argument(
        "--creature",
        default=None,
        help="built-in creature name, or a .glb with its sidecar .toml (default: from the "
        "profile or the recording)",
    )
    p.add_argument("--profile", default=None, help="the profile the stack ran with")
    p.add_argument(
        "--namespace", default=None, help="topic namespace (needed when several hold poses)"
    )


def register(subparsers: Any) -> None:
    """Add ``render`` and ``export`` to the ``puppet`` parser."""
    rp = subparsers.add_parser(
        "render",
        help="render a recorded take to video: creature beside the performer, with a HUD",
        description=(
            "Render a recording's creature.pose (creature, left) and capture.skeleton "
            "(performer, right) offscreen with OpenGL (EGL), with the classifier state as a "
            "HUD. The creature comes from --profile/--creature, else from the recording. "
            "Speed: 9-10 frames/s at 1280x720 on a loaded 2-core machine with software GL "
            "(83 s of take in about 4 minutes); --preview is about 7x faster, --start and "
            "--duration render a part."
        ),
    )
    _common(rp)
    rp.add_argument("-o", "--output", default=None, help="MP4 file (default: RECORDING.mp4)")
    rp.add_argument("--size", type=_size, default=(1280, 720), help="WxH (default 1280x720)")
    rp.add_argument("--fps", type=_fps, default=30.0, help="video frame rate (default 30)")
    rp.add_argument("--png", metavar="DIR", default=None, help="also write every frame as PNG")
    rp.add_argument("--no-hud", action="store_true", help="no heads-up display")
    rp.add_argument("--samples", type=int, default=4, help="multisampling (0 = off; default 4)")
    rp.add_argument("--no-progress", action="store_true", help="no progress bar")
    rp.add_argument("--start", type=_seconds, default=0.0, metavar="S",
                    help="start S seconds into the take (from its first pose; default 0)")
    rp.add_argument("--duration", type=_seconds, default=0.0, metavar="S",
                    help="render S seconds of it (default: to the end)")
    rp.add_argument("--preview", action="store_true",
                    help="a quick look: half the size, every other frame, no multisampling")
    rp.set_defaults(func=cmd_render)

    ep = subparsers.add_parser(
        "export",
        help="write a recorded take as a glTF animation on the creature's rig (for Blender)",
        description=(
            "Write a recording's creature.pose as a glTF 2.0 binary (.glb): the creature's skinned "
            "mesh and rig with the performance as one keyframed animation, to edit in Blender or "
            "any glTF tool. The creature comes from --profile/--creature, else from the recording."
        ),
    )
    _common(ep)
    ep.add_argument("-o", "--output", default=None, help=".glb file (default: RECORDING.glb)")
    ep.add_argument(
        "--fps", type=_fps, default=None, help="keyframe rate (default: the recording's pose rate)"
    )
    ep.add_argument("--name", default=None, help="animation name (default: the file stem)")
    ep.add_argument(
        "--with-clips", action="store_true", help="also include the creature's own clips"
    )
    ep.set_defaults(func=cmd_export)
