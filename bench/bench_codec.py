"""Encode and validating-decode cost per frame, for every frame type at realistic sizes.

- encode: ``protocol.codec.encode(frame)`` (msgspec msgpack encoder, tagged struct).
- decode: ``FrameDecoder.decode(topic, payload)`` as services run it: size check, topic lookup,
  typed msgspec decode and the frame's ``__post_init__`` validation (finite values, lengths).
- For comparison: plain ``msgpack.packb`` / ``msgpack.unpackb`` of the Skeleton as a dict with the
  same keys and values (no types, no validation).

Each figure is the median over rounds of the mean per-call time in microseconds, single process,
no I/O. Usage: ``.venv/bin/python bench/bench_codec.py [--quick]``
"""

from __future__ import annotations

import argparse
import functools
import statistics
import sys
import time
from collections.abc import Callable
from typing import Any

import common
import msgspec
from common import print_table, write_result
from relay import make_skeleton

from protocol import codec
from protocol import frames as f

N_DOF = 30
N_SERVO = 20


class _PlainSkeleton(msgspec.Struct, tag_field="kind", tag="skeleton", kw_only=True):
    """Skeleton's fields and types without ``__post_init__`` (reference only)."""

    seq: int = 0
    t_ns: int = 0
    src_t_ns: int = 0
    performer: int = 0
    source: str = ""
    pos: list[float] = []
    conf: list[float] = []
    flags: int = 0


def sample_frames() -> list[tuple[str, str, f.Frame]]:
    """``(label, topic, frame)`` for each frame type, with realistic sizes and values."""
    skel = make_skeleton()
    skel.seq, skel.t_ns, skel.src_t_ns = 123456, 987654321012345, 987654321000000
    vals = [0.01 * i - 0.15 for i in range(N_DOF)]
    stamp = {"seq": 123456, "t_ns": 987654321012345, "src_t_ns": 987654321000000}
    dof_set = "dragon-7f3a9c2e"
    ids = list(range(1, N_SERVO + 1))
    return [
        ("Skeleton (15 joints)", "capture.skeleton", skel),
        ("DirectPose (30 DOF)", "mapping.direct", f.DirectPose(dof_set=dof_set, values=vals, flags=1, **stamp)),
        (
            "CoupledPose (30 DOF + mask)",
            "classify.coupled",
            f.CoupledPose(dof_set=dof_set, values=vals, active=1, weight=0.6, mask=[1.0] * N_DOF,
                          frame_index=42, **stamp),
        ),
        ("CreaturePose (30 DOF)", "creature.pose", f.CreaturePose(dof_set=dof_set, values=vals, flags=0, **stamp)),
        (
            "ClassifierState (3 classes)",
            "classify.state",
            f.ClassifierState(classes=["walk", "wave", "jump"], fill=[0.2, 0.75, 0.0], decision=1, active=1,
                              weight=0.6, frame_index=42, **stamp),
        ),
        (
            "ServoCommand (20 servos)",
            "servo.command",
            f.ServoCommand(ids=ids, goal=[2048 + 10 * i for i in ids], torque=True, **stamp),
        ),
        (
            "ServoState (20 servos)",
            "servo.state",
            f.ServoState(ids=ids, position=[2048 + 10 * i for i in ids], load=[-30 + i for i in ids],
                         temperature_c=[38] * N_SERVO, voltage_dv=[118] * N_SERVO, hw_error=[0] * N_SERVO,
                         state="running", bus_errors=0, **stamp),
        ),
        (
            "Heartbeat",
            "sys.heartbeat",
            f.Heartbeat(service="mapping", pid=4242, state="running", protocol_version=1, frames_in=3600,
                        frames_out=3600, rejected=0, dropped=2, loop_lag_ms=0.4, rate_hz=30.0,
                        latency_ms=1.2, **stamp),
        ),
    ]


def per_call_us(fn: Callable[[], Any], n: int, rounds: int) -> tuple[float, float]:
    """Median and minimum over ``rounds`` of the mean time of one ``fn()`` call, in us."""
    fn()  # warm
    times = []
    for _ in range(rounds):
        t0 = time.perf_counter_ns()
        for _ in range(n):
            fn()
        times.append((time.perf_counter_ns() - t0) / n / 1000.0)
    return statistics.median(times), min(times)


def main(argv: list[str] | None = None) -> int:
    """Time every frame type, print the table, write bench/results/codec.json."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer iterations")
    args = ap.parse_args(argv)
    n, rounds = (2000, 5) if args.quick else (20000, 9)
    t_start = time.monotonic()
    decoder = codec.FrameDecoder()
    figures: dict[str, dict[str, Any]] = {}
    minima: dict[str, dict[str, float]] = {}
    for label, topic, frame in sample_frames():
        data = codec.encode(frame)
        back = decoder.decode(topic, data)
        if back != frame:
            raise SystemExit(f"bench_codec: {label} does not round-trip (rejected: {dict(decoder.reasons)})")
        enc, enc_min = per_call_us(functools.partial(codec.encode, frame), n, rounds)
        dec, dec_min = per_call_us(functools.partial(decoder.decode, topic, data), n, rounds)
        figures[label] = {"bytes": len(data), "encode_us": round(enc, 2), "decode_us": round(dec, 2),
                          "total_us": round(enc + dec, 2)}
        minima[label] = {"encode_us": round(enc_min, 2), "decode_us": round(dec_min, 2)}

    import msgpack

    skel = sample_frames()[0][2]
    assert isinstance(skel, f.Skeleton)
    as_dict = msgspec.to_builtins(skel)
    packed = msgpack.packb(as_dict)
    assert msgpack.unpackb(packed) == as_dict
    enc, enc_min = per_call_us(lambda: msgpack.packb(as_dict), n, rounds)
    dec, dec_min = per_call_us(lambda: msgpack.unpackb(packed), n, rounds)
    label = "msgpack dict (Skeleton, untyped)"
    figures[label] = {"bytes": len(packed), "encode_us": round(enc, 2), "decode_us": round(dec, 2),
                      "total_us": round(enc + dec, 2)}
    minima[label] = {"encode_us": round(enc_min, 2), "decode_us": round(dec_min, 2)}

    # The same Skeleton struct without __post_init__: how much of decode is the validation.
    plain_dec = msgspec.msgpack.Decoder(_PlainSkeleton)
    skel_data = codec.encode(skel)
    assert plain_dec.decode(skel_data).pos == skel.pos
    dec, dec_min = per_call_us(lambda: plain_dec.decode(skel_data), n, rounds)
    label = "Skeleton typed, no validation"
    figures[label] = {"bytes": len(skel_data), "decode_us": round(dec, 2)}
    minima[label] = {"decode_us": round(dec_min, 2)}
    if decoder.rejected:
        raise SystemExit(f"bench_codec: decoder rejected frames: {dict(decoder.reasons)}")

    title = f"bench_codec: per call, median of {rounds} rounds x {n} calls (decode = FrameDecoder.decode, validated)"
    print_table(figures, title)
    path = write_result(
        "codec",
        {
            "title": title,
            "figures": figures,
            "params": {"calls": n, "rounds": rounds, "quick": args.quick},
            "minima": minima,
            "elapsed_s": round(time.monotonic() - t_start, 1),
        },
    )
    print(f"wrote {path.relative_to(common.REPO_DIR)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
