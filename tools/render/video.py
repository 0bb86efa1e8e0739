"""Render a recorded take to MP4 (imageio-ffmpeg) and/or PNG frames, with a progress bar.

See :mod:`tools.render.take` for the clock (sample-and-hold at the output fps on the
recorder's log time) and :mod:`tools.render.gl` for the picture. The cameras frame the
whole take: the creature's bounds are those of its skinned mesh over (a subsample of) every
pose in the take, the performer's are robust percentiles of the tracked joints, so one noisy
joint far away does not shrink the figure.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from protocol import frames as f
from puppetry.human import JOINTS
from tools.render.gl import SceneRenderer, Style
from tools.render.hud import HudInfo, draw_hud
from tools.render.take import RigBinding, Take, frame_times, latest_index

FloatArray = NDArray[np.float64]

#: At most this many poses are skinned on the CPU to find the creature's bounds.
BOUNDS_POSES = 240


@dataclass
class RenderOptions:
    """Output size, rate and switches of :func:`render_take`."""

    width: int = 1280
    height: int = 720
    fps: float = 30.0
    hud: bool = True
    samples: int = 4  # multisampling; 0 = none (faster)
    crf: int = 18  # x264 quality (lower = better, larger)
    style: Style = field(default_factory=Style)
    start_s: float = 0.0  # render from this far into the take (from its first pose)
    duration_s: float = 0.0  # this much of it (0: to the end)

    def validate(self) -> None:
        # yuv420p (what every player decodes) needs even dimensions.
        if self.width % 2 or self.height % 2 or self.width < 32 or self.height < 32:
            raise ValueError(
                f"size must be even and at least 32x32, got {self.width}x{self.height}"
            )
        if not self.fps > 0:
            raise ValueError(f"fps must be positive, got {self.fps}")
        if not (math.isfinite(self.start_s) and self.start_s >= 0):
            raise ValueError(f"start must be 0 or more seconds, got {self.start_s}")
        if not (math.isfinite(self.duration_s) and self.duration_s >= 0):
            raise ValueError(f"duration must be 0 (to the end) or more seconds, got {self.duration_s}")


def _eta(seconds: float) -> str:
    s = max(0, round(seconds))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def render_times(take: Take, opts: RenderOptions) -> FloatArray:
    """The frame times (ns) to render: every ``1 / fps`` from ``start_s`` into the take, for
    ``duration_s`` (0: to its last pose); raises ValueError for a start past the end."""
    t0, t1 = int(take.pose_t_ns[0]), int(take.pose_t_ns[-1])
    lo = t0 + round(opts.start_s * 1e9)
    if lo > t1 + 1e3:
        raise ValueError(f"start {opts.start_s:g} s is past the end of the take "
                         f"({(t1 - t0) / 1e9:.2f} s from its first pose)")
    times = frame_times(lo, t1, opts.fps)
    if opts.duration_s > 0:
        times = times[: max(1, math.ceil(opts.duration_s * opts.fps - 1e-6))]
    return times


@dataclass
class RenderReport:
    """What :func:`render_take` produced."""

    frames: int
    seconds: float  # wall time
    output: Path | None
    png_dir: Path | None
    take_duration_s: float

    @property
    def render_fps(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else float("inf")


def creature_bounds(binding: RigBinding, values: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Box around the skinned mesh over (up to :data:`BOUNDS_POSES` evenly spread) poses."""
    if len(values) > BOUNDS_POSES:
        values = values[np.linspace(0, len(values) - 1, BOUNDS_POSES).round().astype(int)]
    verts = binding.creature.skin(values)
    return verts.min(axis=(0, 1)), verts.max(axis=(0, 1))


def skeleton_bounds(take: Take) -> tuple[FloatArray, FloatArray, float] | None:
    """(lo, hi, floor_y) of the performer over the take, or None without tracked joints.

    Percentiles 1..99 of the tracked joints per axis, widened by 0.25 m sideways/depth and
    0.1 m up (arms above the head are rare); the floor is the 2nd percentile of the feet.
    """
    if take.skel_pos.shape[0] == 0:
        return None
    seen = take.skel_conf > 0.0
    pts = take.skel_pos[seen]
    if pts.shape[0] < 3:
        return None
    lo = np.percentile(pts, 1, axis=0) - (0.25, 0.0, 0.25)
    hi = np.percentile(pts, 99, axis=0) + (0.25, 0.1, 0.25)
    feet = [JOINTS.index("left_foot"), JOINTS.index("right_foot")]
    foot_y = take.skel_pos[:, feet, 1][seen[:, feet]]
    floor = float(np.percentile(foot_y, 2)) if foot_y.size else float(lo[1])
    return lo, hi, floor


def _hud_info(
    take: Take, binding: RigBinding, k: int, n: int, t_ns: float, pi: int, si: int, ci: int
) -> HudInfo:
    info = HudInfo(
        creature=binding.creature.name,
        time_s=(t_ns - float(take.pose_t_ns[0])) / 1e9,
        frame=k,
        num_frames=n,
        pose_seq=int(take.pose_seq[pi]),
        pose_flags=int(take.pose_flags[pi]),
        skeleton_flags=int(take.skel_flags[si]) if si >= 0 else None,
    )
    if ci >= 0:
        st = take.states[ci]
        info.has_state = True
        info.classes = list(st.classes)
        info.fill = list(st.fill)
        info.active = st.active
        info.decision = st.decision
        info.weight = st.weight
    return info


def render_take(
    take: Take,
    binding: RigBinding,
    output: str | Path | None,
    options: RenderOptions | None = None,
    *,
    png_dir: str | Path | None = None,
    progress: bool = True,
) -> RenderReport:
    """Render ``take`` on ``binding``'s creature to ``output`` (MP4) and/or ``png_dir``.

    One frame per ``1 / fps`` from the first to the last pose (see
    :func:`tools.render.take.frame_times`); PNGs are ``frame_00000.png``, ... .
    """
    opts = options or RenderOptions()
    opts.validate()
    if output is None and png_dir is None:
        raise ValueError("nothing to write: give an output file and/or a PNG directory")
    import imageio_ffmpeg
    from PIL import Image
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeRemainingColumn,
    )

    values = binding.full_values(take.pose_values)
    times = render_times(take, opts)
    n = len(times)
    pose_i = np.clip(latest_index(take.pose_t_ns, times), 0, None)
    skel_i = latest_index(take.skel_t_ns, times) if take.skel_t_ns.size else np.full(n, -1)
    state_i = latest_index(take.state_t_ns, times) if take.state_t_ns.size else np.full(n, -1)
    sb = skeleton_bounds(take)
    out_path = Path(output) if output is not None else None
    png_path = Path(png_dir) if png_dir is not None else None
    if png_path is not None:
        png_path.mkdir(parents=True, exist_ok=True)
    if out_path is not None:
        out_path.parent.mkdir(parents=True, exist_ok=True)

    started = time.perf_counter()
    renderer = SceneRenderer(
        binding.creature,
        opts.width,
        opts.height,
        samples=opts.samples,
        style=opts.style,
        creature_bounds=creature_bounds(binding, values),
        skeleton_bounds=None if sb is None else (sb[0], sb[1]),
        floor_y=None if sb is None else sb[2],
    )
    writer = None
    try:
        if out_path is not None:
            writer = imageio_ffmpeg.write_frames(
                str(out_path),
                (opts.width, opts.height),
                fps=opts.fps,
                codec="libx264",
                pix_fmt_in="rgb24",
                pix_fmt_out="yuv420p",
                quality=None,
                macro_block_size=2,
                output_params=["-crf", str(opts.crf), "-preset", "veryfast"],
            )
            writer.send(None)  # start ffmpeg
        columns = (
            TextColumn("[bold]render"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[rate]}"),
            TimeRemainingColumn(),
        )
        with Progress(*columns, disable=not progress, transient=False) as bar:
            task = bar.add_task("render", total=n, rate="")
            # Not a terminal (a log, CI): no live bar, so a plain line with the ETA now and then.
            plain = progress and not bar.console.is_terminal
            next_line = started + 10.0
            for k in range(n):
                si = int(skel_i[k])
                skel = take.skel_pos[si] if si >= 0 else None
                conf = take.skel_conf[si] if si >= 0 else None
                lost = si >= 0 and bool(take.skel_flags[si] & f.SKEL_LOST)
                img = renderer.render(values[pose_i[k]], skel, conf, lost=lost)
                if opts.hud:
                    info = _hud_info(
                        take, binding, k, n, float(times[k]), int(pose_i[k]), si, int(state_i[k])
                    )
                    img = draw_hud(img, info, renderer.panels[1].x)
                if writer is not None:
                    writer.send(np.ascontiguousarray(img))
                if png_path is not None:
                    Image.fromarray(img).save(png_path / f"frame_{k:05d}.png", compress_level=1)
                elapsed = time.perf_counter() - started
                bar.update(
                    task, advance=1, rate=f"{(k + 1) / elapsed:.1f} fps" if elapsed > 0 else ""
                )
                if plain and (time.perf_counter() >= next_line or k + 1 == n):
                    next_line = time.perf_counter() + 10.0
                    rate = (k + 1) / elapsed if elapsed > 0 else 0.0
                    eta = _eta((n - k - 1) / rate) if rate > 0 else "?"
                    print(f"render: {k + 1}/{n} frames ({100 * (k + 1) / n:.0f} %), {rate:.1f} fps, "
                          f"ETA {eta}", file=sys.stderr, flush=True)
    finally:
        if writer is not None:
            writer.close()
        renderer.release()
    return RenderReport(
        frames=n,
        seconds=time.perf_counter() - started,
        output=out_path,
        png_dir=png_path,
        take_duration_s=take.duration_s,
    )
