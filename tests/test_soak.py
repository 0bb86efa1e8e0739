"""The soak in CI: half a minute of the whole pipeline (``bench/soak.py`` runs it for 30).

Replay looping -> mapping, classify, blend -> recorder, with the servo service on the fake bus
and the stage, under the supervisor. After the warm-up (the first 20 %), no process's RSS grows
by 5 % or more; the recording holds exactly what each service published (final heartbeats'
``frames_out`` against the recorded counts per topic); a subscriber misses no ``seq`` on the
pipeline's topics beyond the drops the services counted; nothing restarts.
"""

from __future__ import annotations

import pytest

from bench.soak import MAX_GROWTH_PCT, WATCHED, run_soak


@pytest.mark.slow
def test_half_minute_soak_memory_flat_and_no_uncounted_loss() -> None:
    # Half a minute (CI's 15 minutes on 2 cores are tight); `make bench` runs the long soak.
    minutes = 0.5
    res = run_soak(minutes, sample_s=1.0, warmup_frac=0.2, servo=True, stage=True, log=lambda _: None)
    assert res["ok"], "; ".join(res["failures"])
    # The verdict rests on real data: every process sampled all along, every stream flowing.
    mem = res["memory"]
    for name in ("supervisor", "recorder", "mapping", "classify", "blend", "servo", "stage", "replay"):
        assert mem[name]["samples"] >= 20, (name, mem[name])
        assert mem[name]["growth_pct"] < MAX_GROWTH_PCT, (name, mem[name])
    assert "servo.child" in mem  # the fake bus emulator, sampled too
    loss = res["loss"]
    for topic in WATCHED:
        assert loss[topic]["received"] > 0.9 * 30 * 60 * minutes * 0.9, (topic, loss[topic])
        assert loss[topic]["missing"] <= loss[topic]["counted_drops"], (topic, loss[topic])
    for service in ("replay", "mapping", "classify", "blend", "servo"):
        assert loss[service]["published"] == loss[service]["recorded"] > 0, (service, loss[service])
