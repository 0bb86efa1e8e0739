"""The servo output: puppet file, mapping/rate limits, the safety state machine, and the service
through the real dynamixel-sdk against the fake servo bus (a separate process on a pty)."""

from __future__ import annotations

import json
import logging
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hw.dynamixel.bus import (
    ADDR_BUS_WATCHDOG,
    ADDR_GOAL_POSITION,
    ADDR_TORQUE_ENABLE,
)
from hw.dynamixel.fake import fakebus_for, fakebus_toml
from hw.dynamixel.portlock import PortBusyError, lock_holder
from hw.dynamixel.puppet_file import PuppetFileError, load_puppet, update_servo_limits
from hw.dynamixel.sdk_bus import DynamixelBus
from protocol import frames as f
from puppetry.creatures import load_creature
from puppetry.rig.dofs import dof_set_id
from services.servo.core import ServoCore
from services.servo.node import ServoNode, ServoServiceConfig
from tests.helpers import short_run_dir, wait_for

REPO = Path(__file__).resolve().parents[1]
MAMMOTH = REPO / "hw" / "dynamixel" / "puppets" / "mammoth.toml"
CREATURE = load_creature("mammoth")
NAMES = list(CREATURE.dof_names)
DOF_SET = dof_set_id("mammoth", NAMES)
LO, HI = np.asarray(CREATURE.lower()), np.asarray(CREATURE.upper())


def puppet_text(**safety: object) -> str:
    """The mammoth puppet file with some [safety]/[loop] values replaced."""
    text = MAMMOTH.read_text()
    for key, value in safety.items():
        text, n = re.subn(rf"(?m)^{key} = [^#\n]*", f"{key} = {json.dumps(value)}", text)
        assert n == 1, key
    return text


def write_puppet(tmp_path: Path, **safety: object) -> Path:
    p = tmp_path / "puppet.toml"
    p.write_text(puppet_text(**safety))
    return p


def pose(seq: int, values: list[float], t_ns: int = 0, flags: int = 0) -> f.CreaturePose:
    return f.CreaturePose(seq=seq, t_ns=t_ns, src_t_ns=t_ns, dof_set=DOF_SET, values=values, flags=flags)


def core_for(path: Path = MAMMOTH, interpolate: bool = True) -> ServoCore:
    return ServoCore(load_puppet(path), NAMES, DOF_SET, LO, HI, interpolate=interpolate)


# -- puppet file ------------------------------------------------------------------------------------


def test_mammoth_puppet_loads_and_maps_dofs() -> None:
    p = load_puppet(MAMMOTH)
    assert 8 <= len(p.servos) <= 12
    dofs = {s.dof for s in p.servos}
    assert {"head_pitch", "head_yaw", "trunk_base_pitch", "trunk_mid_pitch", "trunk_tip_curl",
            "left_ear_flap", "right_ear_flap", "tail_swing"} <= dofs
    for s in p.servos:  # every DOF's whole range fits inside the servo's limits
        d = CREATURE.dofs[NAMES.index(s.dof)]
        ends = sorted((s.ticks(d.lower), s.ticks(d.upper)))
        assert s.min_ticks <= ends[0] and ends[1] <= s.max_ticks


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda t: t.replace("[safety]\n", "[safety]\nhold_after = 1\n"), "unknown key(s) 'hold_after'"),
        (lambda t: t.replace("id = 2\n", "id = 1\n", 1), "duplicate id 1"),
        (lambda t: t.replace('dof = "tail_lift"', 'dof = "tail_wag"'), "unknown DOF 'tail_wag'"),
        (lambda t: t.replace("min_ticks = 1784", "min_ticks = 2300"), "min_ticks (2300) must be below max_ticks"),
        (lambda t: t.replace("rest_ticks = 2048", "rest_ticks = 100", 1), "rest_ticks (100) must lie within"),
        (lambda t: t.replace('estop = "torque_off"', 'estop = "explode"'), "estop must be"),
        (lambda t: t.replace('model = "XL430-W250"', 'model = "AX-12A"', 1), "unknown model 'AX-12A'"),
        (lambda t: t.replace("direction = 1\n", "direction = 2\n", 1), "direction must be +1 or -1"),
    ],
)
def test_puppet_file_errors_name_the_problem(tmp_path: Path, edit, message: str) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(edit(MAMMOTH.read_text()))
    with pytest.raises(PuppetFileError) as err:
        load_puppet(p)
    assert message in str(err.value) and str(p) in str(err.value)


def test_update_servo_limits_keeps_comments(tmp_path: Path) -> None:
    p = tmp_path / "m.toml"
    p.write_text(MAMMOTH.read_text())
    update_servo_limits(p, 4, 1800, 2700)
    text = p.read_text()
    assert "# trunk root: lifts the trunk" in text
    s = load_puppet(p).servo(4)
    assert (s.min_ticks, s.max_ticks, s.rest_ticks) == (1800, 2700, 2048)
    assert load_puppet(p).servo(3).min_ticks == load_puppet(MAMMOTH).servo(3).min_ticks
    with pytest.raises(PuppetFileError):
        update_servo_limits(p, 4, 2100, 2000)  # invalid: file left untouched
    assert load_puppet(p).servo(4).min_ticks == 1800


# -- mapping, rate limits: property test ------------------------------------------------------------

_value = st.one_of(
    st.floats(-2.0, 2.0),
    st.just(math.nan), st.just(math.inf), st.just(-math.inf),
    st.floats(-1e12, 1e12),
)
#: A pose the core takes, as fractions of each DOF's range: every value within one range of the
#: limits, so goals at, over and between the limits; "flip" mirrors it (a reversal).
_good_value = st.one_of(st.floats(-0.9, 1.9), st.sampled_from([-0.9, 0.0, 0.5, 1.0, 1.9]))
_event = st.one_of(
    st.tuples(st.just("pose"), st.lists(_value, min_size=20, max_size=20), st.integers(-3, 3), st.booleans()),
    st.tuples(st.just("good"), st.lists(_good_value, min_size=20, max_size=20), st.integers(1, 2), st.just(False)),
    st.tuples(st.just("flip"), st.lists(_good_value, min_size=20, max_size=20), st.integers(1, 2), st.just(False)),
    st.tuples(st.just("short"), st.lists(_value, min_size=0, max_size=25), st.integers(0, 3), st.booleans()),
    st.tuples(st.just("ticks"), st.integers(1, 40), st.just(0), st.just(False)),
    st.tuples(st.just("estop"), st.booleans(), st.just(0), st.just(False)),
)


def _check_step(core: ServoCore, prev_pos: np.ndarray, prev_goals: list[int], goals: list[int]) -> None:
    m = core.map
    g = np.asarray(goals, dtype=float)
    assert np.all(g >= m.lo) and np.all(g <= m.hi), "goal outside the servo's limits"
    step = np.abs(core.limiter.pos - prev_pos)
    assert np.all(step <= m.vmax * core.dt + 1e-6), "step above the speed limit"
    # integer goals: rounding can add at most one tick
    assert np.all(np.abs(g - np.asarray(prev_goals)) <= np.floor(m.vmax * core.dt) + 1)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(events=st.lists(_event, min_size=1, max_size=40), interpolate=st.booleans())
def test_no_pose_sequence_breaks_limits_or_rate_limit(events, interpolate: bool) -> None:
    core = core_for(interpolate=interpolate)
    dt_ns = int(core.dt * 1e9)
    now = 1_000_000_000
    core.start(now, np.full(len(core.map), 4000.0))  # found far outside: the limiter pulls it in
    seq = 0
    prev_pos = core.limiter.pos.copy()
    prev_goals = core.limiter.goals()
    prev_step = np.zeros(len(core.map))
    prev_gstep = np.zeros(len(core.map))
    for kind, a, b, hold in events:
        stop = False  # an E-stop engaged: stopping at once is the point
        if kind in ("pose", "short", "good", "flip"):
            seq += b  # jumps, repeats and reordering of seq
            p = pose(max(seq, 0), [0.0] * 20, t_ns=now if b > 0 else now - 10**9)
            p.values = list(a)  # bypass frame validation: the core must defend itself
            if kind in ("good", "flip"):
                u = np.asarray(a) if kind == "good" else 1.0 - np.asarray(a)
                p.values = (LO + u * (HI - LO)).tolist()
            if hold:
                p.flags = f.POSE_HOLD
            if kind == "short":
                p.dof_set = DOF_SET if b % 2 else "shark-0000"
            core.on_pose(p, now)
            n_ticks = 1
        elif kind == "estop":
            stop = a and not core.estop_engaged
            core.engage_estop(a, now)
            n_ticks = 1
        else:
            n_ticks = a
        for _ in range(n_ticks):
            now += dt_ns
            res = core.tick(now)
            _check_step(core, prev_pos, prev_goals, res.goals)
            # Acceleration on the motion really commanded (the step, not the limiter's internal
            # velocity): at most a dt^2 per cycle, reversals, arrivals and limits included.
            step = core.limiter.pos - prev_pos
            gstep = np.asarray(res.goals, dtype=float) - np.asarray(prev_goals, dtype=float)
            a_step = core.map.amax * core.dt * core.dt
            if not stop:
                assert np.all(np.abs(step - prev_step) <= a_step + 1e-6), "acceleration above the limit"
                assert np.all(np.abs(gstep - prev_gstep) <= a_step + 2 + 1e-6), "goal step change above the limit"
            stop = False
            prev_pos, prev_goals, prev_step, prev_gstep = core.limiter.pos.copy(), res.goals, step, gstep


# -- the limiter alone: speed *and* acceleration under hostile goals --------------------------------

_goal = st.one_of(
    st.sampled_from(["lo", "hi", "rest", "over_lo", "over_hi", "near_lo", "near_hi"]),
    st.floats(-1e5, 1e5),
    st.floats(0.0, 1.0),  # a fraction of the servo's range
)
_goal_event = st.tuples(
    st.lists(_goal, min_size=1, max_size=3),  # the goal, for 1..3 servos' patterns
    st.integers(1, 30),  # cycles it is held (1: a reversal every cycle)
    st.one_of(st.none(), st.floats(1.0, 2000.0)),  # speed cap (ease to rest) or none
)


def _goal_ticks(m, spec: object, i: int) -> float:
    lo, hi, rest = float(m.lo[i]), float(m.hi[i]), float(m.rest[i])
    named = {"lo": lo, "hi": hi, "rest": rest, "over_lo": lo - 500.0, "over_hi": hi + 500.0,
             "near_lo": lo + 1.5, "near_hi": hi - 1.5}
    if isinstance(spec, str):
        return named[spec]
    assert isinstance(spec, float)
    return lo + spec * (hi - lo) if 0.0 <= spec <= 1.0 else spec


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(events=st.lists(_goal_event, min_size=1, max_size=40), start=st.floats(0.0, 1.0))
def test_limiter_keeps_speed_and_acceleration_under_hostile_goals(events, start: float) -> None:
    """Issue 17 item 9: at reversals the goal step changed by 4-6 ticks a cycle (1.2-2.0 allowed)."""
    core = core_for()
    lim, m = core.limiter, core.map
    dt = core.dt
    lim.reset(m.lo + start * (m.hi - m.lo))
    pos = [lim.pos.copy()]
    goals = [np.asarray(lim.goals(), dtype=float)]
    for specs, n, cap in events:
        target = np.array([_goal_ticks(m, specs[i % len(specs)], i) for i in range(len(m))])
        for _ in range(n):
            lim.step(target, None if cap is None else np.full(len(m), cap))
            pos.append(lim.pos.copy())
            goals.append(np.asarray(lim.goals(), dtype=float))
    for _ in range(400):  # then a goal held long enough is reached exactly and at rest (no limit cycle)
        lim.step(target)
        pos.append(lim.pos.copy())
        goals.append(np.asarray(lim.goals(), dtype=float))
    assert np.array_equal(lim.pos, m.clamp(target)) and np.all(lim.vel == 0.0), "goal not reached exactly"
    p, g = np.asarray(pos), np.asarray(goals)
    assert np.all(g >= m.lo) and np.all(g <= m.hi), "goal outside the servo's limits"
    step = np.diff(p, axis=0)
    assert np.all(np.abs(step) <= m.vmax * dt + 1e-6), "step above the speed limit"
    # acceleration: the step changes by at most a dt^2 per cycle (the servo's real motion)
    dstep = np.abs(np.diff(step, axis=0))
    worst = float(np.max(dstep - m.amax * dt * dt)) if len(dstep) else 0.0
    assert worst <= 1e-6, f"step changed by {worst:.3f} ticks more than the acceleration limit allows"
    # the integer goals written: rounding adds at most 2 ticks to the change of a step
    gstep = np.diff(g, axis=0)
    assert np.all(np.abs(np.diff(gstep, axis=0)) <= m.amax * dt * dt + 2 + 1e-6), "goal step change above the limit"


def test_bad_poses_are_refused_and_counted() -> None:
    core = core_for()
    core.start(0)
    good = [0.1] * 20
    assert core.on_pose(pose(5, good, t_ns=100), 100)
    nan = pose(6, good, t_ns=200)
    nan.values = [math.nan] * 20
    assert not core.on_pose(nan, 200)
    assert not core.on_pose(pose(7, [1e9] * 20, t_ns=300), 300)
    assert not core.on_pose(pose(4, good, t_ns=50), 400)  # older seq and older time
    assert not core.on_pose(pose(8, good[:5], t_ns=500), 500)
    other = pose(9, good, t_ns=600)
    other.dof_set = "shark-12345678"
    assert not core.on_pose(other, 600)
    assert core.on_pose(pose(0, good, t_ns=700), 700)  # publisher restart: seq back, time on
    c = core.counters
    assert (c.non_finite, c.out_of_range, c.stale, c.wrong_rig, c.restarts, c.accepted) == (1, 1, 1, 2, 1, 2)


def test_mapping_direction_offset_and_clamp() -> None:
    core = core_for(interpolate=False)
    core.start(0)
    values = [0.0] * 20
    values[NAMES.index("right_ear_flap")] = 0.5
    values[NAMES.index("left_ear_flap")] = 0.5
    values[NAMES.index("head_yaw")] = 5.0  # beyond the DOF's range (within sanity): clamped
    t = core.map.targets(np.asarray(values))
    p = core.puppet
    assert t[p.ids.index(7)] == pytest.approx(2048 + 651.9 * 0.5)
    assert t[p.ids.index(8)] == pytest.approx(2048 - 651.9 * 0.5)  # mirrored mounting
    assert t[p.ids.index(2)] == p.servo(2).max_ticks


# -- watchdog timings on a fake clock ---------------------------------------------------------------


def test_watchdog_hold_after_t1_rest_after_t2(tmp_path: Path) -> None:
    core = core_for(write_puppet(tmp_path, hold_after_s=0.2, rest_after_s=1.0, rest_speed_tps=300))
    dt = int(core.dt * 1e9)
    now = 0
    core.start(now)
    v = [0.0] * 20
    v[NAMES.index("head_yaw")] = 0.4
    i_yaw = core.puppet.ids.index(2)
    seq = 0
    for k in range(60):  # 0.6 s of 30 Hz poses, 100 Hz ticks
        now += dt
        if k % 3 == 0:
            core.on_pose(pose(seq, v, t_ns=now), now)
            seq += 1
        assert core.tick(now).state == "running"
    last_pose = now - dt * (59 % 3)
    goal_at_hold = None
    while now < last_pose + int(1.5e9):
        now += dt
        res = core.tick(now)
        age = now - last_pose
        if age <= 0.2e9:
            assert res.state == "running"
        elif age <= 1.0e9:
            assert res.state == "hold"
            goal_at_hold = goal_at_hold or res.goals[i_yaw]
            assert res.goals[i_yaw] == pytest.approx(2048 + 651.9 * 0.4, abs=1)  # kept
        else:
            assert res.state == "resting"
    assert goal_at_hold is not None
    # eased toward rest at the rest speed: 0.5 s at 300 ticks/s covers at most 150 ticks
    moved = goal_at_hold - res.goals[i_yaw]
    assert 100 < moved <= 150 + 1
    # a fresh pose wakes it up again
    now += dt
    core.on_pose(pose(seq, v, t_ns=now), now)
    assert core.tick(now + dt).state == "running"


def test_pose_hold_flag_holds_at_once_and_does_not_feed_t2(tmp_path: Path) -> None:
    core = core_for(write_puppet(tmp_path, hold_after_s=0.2, rest_after_s=0.5))
    dt = int(core.dt * 1e9)
    now = 0
    core.start(now)
    v = [0.2] * 20
    core.on_pose(pose(0, v, t_ns=1), 1)
    for _ in range(5):
        now += dt
        core.tick(now)
    states = []
    seq = 1
    for k in range(100):  # 1 s of held poses
        now += dt
        if k % 3 == 0:
            assert core.on_pose(pose(seq, [0.05] * 20, t_ns=now, flags=f.POSE_HOLD), now)
            seq += 1
        states.append(core.tick(now).state)
    assert states[0] == "hold"
    assert "resting" in states and states.index("resting") <= 50  # T2 counted from the last fresh pose
    assert core.counters.held > 0


def test_estop_hold_freezes_goals_and_torque_off_stops_writes(tmp_path: Path) -> None:
    for mode in ("hold", "torque_off"):
        core = core_for(write_puppet(tmp_path, estop=mode))
        dt = int(core.dt * 1e9)
        core.start(0)
        v = [0.0] * 20
        v[NAMES.index("trunk_yaw")] = 0.6
        core.on_pose(pose(0, v, t_ns=1), 1)
        now = 0
        for _ in range(10):  # moving at speed now
            now += dt
            core.tick(now)
        core.engage_estop(True, now)
        frozen = core.tick(now + dt)
        later = [core.tick(now + k * dt) for k in range(2, 20)]
        assert frozen.state == "estop"
        if mode == "hold":
            assert frozen.torque and frozen.write and all(r.goals == frozen.goals for r in later)
        else:
            assert not frozen.torque and not frozen.write
        core.engage_estop(False, now + 20 * dt)
        assert core.tick(now + 21 * dt).state == "waiting"  # a pose from before is not followed


# -- through the SDK on the fake bus ----------------------------------------------------------------


def _goal_registers(node: ServoNode) -> dict[int, int]:
    assert node.bus is not None
    got, _ = node.bus._group_read(node.puppet.ids, *ADDR_GOAL_POSITION)  # type: ignore[attr-defined]
    return {sid: int.from_bytes(d, "little", signed=True) for sid, (_, d) in got.items()}


def _node(puppet: Path, port: str, **cfg: object) -> ServoNode:
    return ServoNode("servo", ServoServiceConfig(puppet=str(puppet), port=port, latency_timer_ms=8, **cfg))  # type: ignore[arg-type]


def test_service_on_fakebus_keeps_goal_registers_within_limits(tmp_path: Path) -> None:
    path = write_puppet(tmp_path, rest_after_s=5.0)
    puppet = load_puppet(path)
    rng = np.random.default_rng(0)
    with fakebus_for(puppet) as fb:
        node = _node(path, fb.port)
        now = time.monotonic_ns()
        node.start(now)
        m = node.core.map
        prev = _goal_registers(node)
        checked = 0
        seq = 0
        for k in range(150):
            now = time.monotonic_ns()
            if k % 3 == 0:
                kind = rng.integers(0, 5)
                values = list(rng.uniform(LO - 0.5 * (HI - LO), HI + 0.5 * (HI - LO)))
                if kind == 0:
                    values = list(rng.uniform(-1e6, 1e6, 20))  # garbage
                seq += int(rng.integers(-2, 4))
                p = pose(max(seq, 0), values, t_ns=now)
                node.on_frame("creature.pose", p, now)
            node.on_tick(now)
            regs = _goal_registers(node)
            for i, sid in enumerate(m.ids):
                if sid in regs and sid in prev:
                    assert m.lo[i] <= regs[sid] <= m.hi[i]
                    # one register read per tick: at most one step of the rate limit in between
                    assert abs(regs[sid] - prev[sid]) <= math.floor(m.vmax[i] * node.core.dt) + 1
                    checked += 1
            prev = regs
        node.close(time.monotonic_ns())
    assert checked > 150 * 10
    assert node.core.counters.accepted > 20


def _run_loop(node: ServoNode, seconds: float, poses: bool = True) -> int:
    """Drive the node like the runner would for ``seconds``; returns the number of ticks."""
    period = 1.0 / node.puppet.loop.rate_hz
    end = time.monotonic() + seconds
    k = 0
    seq = 0
    while time.monotonic() < end:
        now = time.monotonic_ns()
        if poses and k % 3 == 0:
            v = [0.0] * 20
            v[NAMES.index("head_yaw")] = 0.3 * math.sin(k / 30)
            node.on_frame("creature.pose", pose(seq, v, t_ns=now), now)
            seq += 1
        node.on_tick(now)
        k += 1
        time.sleep(max(0.0, period - (time.monotonic_ns() - now) / 1e9))
    return k


@pytest.mark.parametrize(
    "fault, expect_log",
    [
        ({"fault_crc_rate": 0.15}, None),
        ({"fault_drop_rate": 0.15}, None),
        ({"fault_absent": [5]}, "servo 5 (trunk_mid_pitch) does not answer"),
        ({"fault_overheat": {3: 0.3}}, "servo 3 (trunk_yaw): hardware error overheating"),
    ],
    ids=["crc", "dropped", "absent", "overheat"],
)
def test_injected_faults_are_survived_and_reported(tmp_path: Path, caplog, fault, expect_log) -> None:
    path = write_puppet(tmp_path, reboot_delay_s=0.2)
    puppet = load_puppet(path)
    caplog.set_level(logging.INFO, logger="services.servo")
    with fakebus_for(puppet, **fault) as fb:
        node = _node(path, fb.port)
        node.start(time.monotonic_ns())
        ticks = _run_loop(node, 1.6)
        stats = node.bus.stats  # type: ignore[union-attr]
        state = node._state_frame(time.monotonic_ns())
        errors_then = stats.errors
        # With injected drops a single read may lose servo 2's reply: a few reads, bounded.
        goals_y = next((g for g in (_goal_registers(node).get(2) for _ in range(10)) if g is not None), None)
        node.close(time.monotonic_ns())
    assert ticks > 60  # the loop went on
    assert node._cmd_seq > 0.8 * ticks  # goals were written nearly every cycle
    assert goals_y is not None  # a healthy servo still follows the pose
    text = caplog.text
    if "fault_crc_rate" in fault or "fault_drop_rate" in fault:
        assert stats.errors + stats.fast_read_fallbacks > 0  # the faults were seen and counted
        assert state.bus_errors == errors_then
    if expect_log:
        assert expect_log in text
    if "fault_absent" in fault:
        assert state.hw_error[state.ids.index(5)] == -1 and state.state == "fault"
    if "fault_overheat" in fault:
        assert "servo 3 (trunk_yaw): rebooting (attempt 1 of 3)" in text
        assert "servo 3 (trunk_yaw) recovered after reboot" in text  # policy: reboot, re-enable


def test_estop_torque_off_and_release(tmp_path: Path) -> None:
    path = write_puppet(tmp_path)
    puppet = load_puppet(path)
    with fakebus_for(puppet) as fb:
        node = _node(path, fb.port)
        node.start(time.monotonic_ns())
        _run_loop(node, 0.2)
        outs = node.on_frame("sys.estop", f.EStop(engage=True, origin="test"), time.monotonic_ns())
        assert [(t, fr.state) for t, fr in outs] == [("servo.state", "estop")]  # published at once
        assert node.bus is not None
        assert all(node.bus.read(i, ADDR_TORQUE_ENABLE) == 0 for i in puppet.ids)
        n = node._cmd_seq
        _run_loop(node, 0.2)
        assert node._cmd_seq == n and node.core.state == "estop"  # nothing written meanwhile
        node.on_frame("sys.estop", f.EStop(engage=False, origin="test"), time.monotonic_ns())
        assert all(node.bus.read(i, ADDR_TORQUE_ENABLE) == 1 for i in puppet.ids)
        _run_loop(node, 0.2)
        assert node._cmd_seq > n
        node.close(time.monotonic_ns())


def _spawn_service(run_dir: Path, puppet: Path, port: str, log: Path) -> subprocess.Popen[bytes]:
    """The servo service as its own process, its output written to ``log``."""
    spec = {"name": "servo", "type": "servo", "run_dir": str(run_dir),
            "config": {"puppet": str(puppet), "port": port, "latency_timer_ms": 8}}
    sp = run_dir / "servo.json"
    sp.write_text(json.dumps(spec))
    env = dict(os.environ, PYTHONPATH=str(REPO))
    with log.open("wb") as out:
        return subprocess.Popen([sys.executable, "-m", "services.node", str(sp)], cwd=REPO, env=env,
                                stdout=out, stderr=subprocess.STDOUT)


def _driving_all(log: Path, n: int) -> bool:
    """Whether the service has brought up all ``n`` servos and armed their watchdogs: it logs
    "driving n of n servos" only after that (holding the port comes long before)."""
    return f"driving {n} of {n} servos" in log.read_text(errors="replace")


def _holding_port(port: str, pid: int) -> bool:
    """Whether ``pid`` holds the port's lock, read from /proc/locks without opening the port:
    a probing open() that won the race would itself lock the service out of its port."""
    holder = lock_holder(port)
    return holder is not None and holder.startswith(f"pid {pid} ")


def _assert_open_refused_naming(port: str, pid: int) -> None:
    with pytest.raises(PortBusyError, match=f"pid {pid} "):
        DynamixelBus(port).open()


def test_sigkill_servos_stop_by_bus_watchdog_and_sigterm_leaves_torque_off(tmp_path: Path) -> None:
    path = write_puppet(tmp_path, rest_after_s=0.3, rest_speed_tps=200)
    puppet = load_puppet(path)
    cfg = tmp_path / "fb.toml"
    # servos found off rest: the service eases them toward rest, so they are moving when killed
    cfg.write_text(fakebus_toml(puppet).replace("start_position = 2048", "start_position = 2200"))
    from hw.fakebus.launcher import running_fakebus

    with running_fakebus(servos=len(puppet.ids), config=str(cfg)) as fb, short_run_dir() as run:
        log = tmp_path / "servo-1.log"
        proc = _spawn_service(run, path, fb.port, log)
        try:
            # a second process cannot open the port; the error names the holder
            wait_for(lambda: _holding_port(fb.port, proc.pid), 10.0, "the service to hold the port")
            _assert_open_refused_naming(fb.port, proc.pid)
            # Killed before every watchdog is armed, the unarmed servos would read 0, not expired.
            n = len(puppet.ids)
            wait_for(lambda: _driving_all(log, n), 10.0, "the service to drive every servo")
            time.sleep(0.5)  # T2 (0.3 s) passed: easing to rest at 200 ticks/s
            proc.kill()
            proc.wait(5)
            t_kill = time.monotonic()
        finally:
            if proc.poll() is None:
                proc.kill()
        with DynamixelBus(fb.port, latency_timer_ms=8) as bus:
            # Wait out the watchdog period without touching the bus: any packet addressed to a
            # servo restarts its watchdog, so polling would keep it from ever expiring.
            wd_s = puppet.safety.bus_watchdog_ms / 1000.0
            time.sleep(max(0.0, wd_s + 0.15 - (time.monotonic() - t_kill)))
            wd = [bus.read(i, ADDR_BUS_WATCHDOG) for i in puppet.ids]
            p1 = bus.read_positions(puppet.ids)
            time.sleep(0.2)
            p2 = bus.read_positions(puppet.ids)
            torque = [bus.read(i, ADDR_TORQUE_ENABLE) for i in puppet.ids]
        assert wd == [0xFF] * len(puppet.ids)  # every watchdog expired (reads -1)
        assert p1 == p2  # stopped where they were
        assert any(2048 < p < 2200 for p in p1.values())  # killed mid-motion, not at rest
        assert torque == [1] * len(puppet.ids)  # they hold (torque stays on)

        # normal shutdown: SIGTERM -> ease to rest, torque off
        log = tmp_path / "servo-2.log"
        proc = _spawn_service(run, path, fb.port, log)
        try:
            wait_for(lambda: _driving_all(log, n), 10.0, "the restarted service to drive every servo")
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(10) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
        with DynamixelBus(fb.port, latency_timer_ms=8) as bus:
            torque = [bus.read(i, ADDR_TORQUE_ENABLE) for i in puppet.ids]
            pos = bus.read_positions(puppet.ids)
        assert torque == [0] * len(puppet.ids)
        assert all(abs(p - 2048) <= 3 for p in pos.values())  # eased to rest first
