"""The fake servo bus, exercised through the real dynamixel-sdk client over a pty.

Every emulator runs in its own process (hw.fakebus.launcher), as the servo service will use it.
"""

from __future__ import annotations

import random
import statistics
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from dynamixel_sdk import port_handler as sdk_port_handler

# hardware.md: the default 16 ms latency timer times out ~0.1-0.4 % of cycles on a loaded 2-core
# machine; tests that expect a reply use 200 (tests that expect silence lower it locally)
sdk_port_handler.LATENCY_TIMER = 200

from dynamixel_sdk import (
    BROADCAST_ID,
    COMM_RX_CORRUPT,
    COMM_RX_TIMEOUT,
    COMM_SUCCESS,
    GroupBulkRead,
    GroupBulkWrite,
    GroupSyncRead,
    GroupSyncWrite,
    PacketHandler,
    PortHandler,
)

from hw.fakebus import control_table as ct
from hw.fakebus import protocol2 as p2
from hw.fakebus.config import FakeBusConfigError, config_from_dict
from hw.fakebus.launcher import FakeBusProcess, fakebus_argv, running_fakebus

N = 12
XM_ID = 12  # the config file below makes the last servo an XM430


class Sdk:
    """An opened SDK port + protocol 2.0 packet handler."""

    def __init__(self, path: str, baud: int = 1_000_000) -> None:
        self.port = PortHandler(path)
        assert self.port.openPort()
        assert self.port.setBaudRate(baud)
        self.ph = PacketHandler(2.0)

    def close(self) -> None:
        self.port.closePort()

    def w1(self, i: int, addr: int, v: int) -> tuple[int, int]:
        return self.ph.write1ByteTxRx(self.port, i, addr, v)

    def w2(self, i: int, addr: int, v: int) -> tuple[int, int]:
        return self.ph.write2ByteTxRx(self.port, i, addr, v)

    def w4(self, i: int, addr: int, v: int) -> tuple[int, int]:
        return self.ph.write4ByteTxRx(self.port, i, addr, v & 0xFFFFFFFF)

    def r1(self, i: int, addr: int) -> tuple[int, int, int]:
        return self.ph.read1ByteTxRx(self.port, i, addr)

    def r2(self, i: int, addr: int) -> tuple[int, int, int]:
        return self.ph.read2ByteTxRx(self.port, i, addr)

    def r4(self, i: int, addr: int) -> tuple[int, int, int]:
        return self.ph.read4ByteTxRx(self.port, i, addr)

    def ok(self, result: tuple[int, ...]) -> None:
        """Assert a (…, comm, error) result is clean."""
        comm, err = result[-2], result[-1]
        assert comm == COMM_SUCCESS, self.ph.getTxRxResult(comm)
        assert err == 0, self.ph.getRxPacketError(err)


def s16(v: int) -> int:
    return v - 0x10000 if v & 0x8000 else v


@pytest.fixture(scope="module")
def bus(tmp_path_factory: pytest.TempPathFactory) -> Iterator[FakeBusProcess]:
    cfg = tmp_path_factory.mktemp("fakebus") / "bus.toml"
    cfg.write_text(
        f'servos = {N}\nmodel = "xl430"\nseed = 1\nreboot_time = 0.05\n'
        f'[[servo]]\nid = {XM_ID}\nmodel = "xm430"\n'
        '[[servo]]\nid = 11\nobstacle = [1000, 2500]\n'
        '[[servo]]\nid = 7\nhand = [1000, 3000, 1.0]\n'
    )
    with running_fakebus(servos=N, config=str(cfg)) as fb:
        yield fb


@pytest.fixture
def sdk(bus: FakeBusProcess) -> Iterator[Sdk]:
    s = Sdk(bus.port)
    yield s
    s.close()


def _until(pred, timeout: float, period: float = 0.01):  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(period)
    return pred()


# -- codec -------------------------------------------------------------------------------------


def test_crc_matches_emanual_vectors_and_sdk() -> None:
    ping = p2.build_instruction(1, p2.INST_PING)
    assert ping == bytes.fromhex("ffff fd00 0103 0001 194e")
    status = p2.build_status(1, 0, bytes([0x06, 0x04, 0x26]))
    assert status[-2:] == bytes([0x65, 0x5D])
    ph = PacketHandler(2.0)
    rng = random.Random(3)
    for _ in range(50):
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 60)))
        assert p2.crc16(data) == ph.updateCRC(0, list(data), len(data))


def test_stuffing_round_trip_and_sdk_agreement() -> None:
    rng = random.Random(4)
    ph = PacketHandler(2.0)
    for _ in range(200):
        payload = bytearray(rng.randrange(256) for _ in range(rng.randrange(0, 20)))
        for _ in range(rng.randrange(0, 3)):  # plant headers inside the params
            k = rng.randrange(len(payload) + 1)
            payload[k:k] = b"\xff\xff\xfd"
        body = bytes([p2.INST_WRITE]) + bytes(payload)
        st = p2.stuff(body)
        assert p2.unstuff(st) == body
        for k in range(len(st) - 3):  # no header can appear inside a stuffed payload
            assert not (st[k: k + 3] == b"\xff\xff\xfd" and st[k + 3] != 0xFD)
        # the SDK stuffs an instruction packet exactly as we do
        raw = [0xFF, 0xFF, 0xFD, 0x00, 7, (len(body) + 2) & 0xFF, (len(body) + 2) >> 8, *body, 0, 0]
        sdk_pkt = ph.addStuffing(raw)
        ours = p2.build_instruction(7, p2.INST_WRITE, bytes(payload))
        assert bytes(sdk_pkt[:-2]) == ours[:-2]
        # and the parser gets the original params back
        (pkt,) = p2.PacketParser().feed(ours)
        assert pkt.crc_ok and pkt.dxl_id == 7 and pkt.params == bytes(payload)


def test_parser_survives_garbage_splits_and_corruption() -> None:
    rng = random.Random(5)
    good = [p2.build_instruction(i, p2.INST_WRITE, bytes([116, 0, 0xFF, 0xFF, 0xFD, i])) for i in range(1, 6)]
    bad = bytearray(good[2])
    bad[-1] ^= 0x40  # CRC corrupted
    bogus_len = b"\xff\xff\xfd\x00\x09\xf0\x03"  # a header promising 1008 bytes
    stream = b"\x00\xff\x13" + good[0] + bogus_len + good[1] + bytes(bad) + b"\xff\xff" + good[3] + good[4]
    parser = p2.PacketParser()
    out: list[p2.Packet] = []
    k = 0
    while k < len(stream):  # random split points
        n = rng.randrange(1, 9)
        out += parser.feed(stream[k: k + n])
        k += n
    assert [p.dxl_id for p in out if p.crc_ok] == [1]  # the rest waits behind the bogus length
    out += parser.expire()  # an inter-byte timeout gives up on it and rescans
    assert not parser.pending
    assert [p.dxl_id for p in out if p.crc_ok] == [1, 2, 4, 5]
    assert any(not p.crc_ok and p.dxl_id == 3 for p in out)


def test_parser_finds_packets_behind_a_bogus_length_without_timeouts() -> None:
    # a corrupt LEN swallows the next packets; after the CRC fails the parser rescans them
    good = [p2.build_instruction(i, p2.INST_PING) for i in (1, 2)]
    stream = b"\xff\xff\xfd\x00\x05\x10\x00" + good[0] + good[1] + bytes(40)
    out = p2.PacketParser().feed(stream)
    assert [p.dxl_id for p in out if p.crc_ok] == [1, 2]


def test_config_parsing_and_validation() -> None:
    cfg = config_from_dict({"ids": [3, 5], "fault": {"overheat": {"5": 1.5}, "absent_ids": [3]},
                            "servo": [{"id": 5, "model": "xm430", "obstacle": [10, 20]}]})
    assert [s.dxl_id for s in cfg.servos] == [3, 5]
    assert cfg.servos[1].model == "xm430" and cfg.servos[1].obstacle == (10, 20)
    assert cfg.fault.overheat == {5: 1.5} and cfg.fault.absent_ids == [3]
    with pytest.raises(FakeBusConfigError):
        config_from_dict({"baud": 12345})
    with pytest.raises(FakeBusConfigError):
        config_from_dict({"model": "ax12"})
    with pytest.raises(FakeBusConfigError):
        config_from_dict({"fault": {"crc_rate": 2.0}})
    assert fakebus_argv(4, simulate_wire=True, fault_absent=[2, 3], fault_overheat={5: 0.5}, log=None) == [
        "--servos", "4", "--simulate-wire", "--fault-absent", "2", "--fault-absent", "3",
        "--fault-overheat", "5=0.5"]


def test_cli_registration() -> None:
    import argparse

    from services.cli import fakebus_cmd

    parser = argparse.ArgumentParser()
    fakebus_cmd.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["fakebus", "--servos", "3", "--model", "xm430", "--fault-overload", "2=0.5"])
    from hw.fakebus.cli import config_from_args

    cfg = config_from_args(args)
    assert [s.model for s in cfg.servos] == ["xm430"] * 3 and cfg.fault.overload == {2: 0.5}


# -- through the SDK -----------------------------------------------------------------------------


def test_ping_every_id_with_model_numbers(sdk: Sdk) -> None:
    for i in range(1, N + 1):
        model, comm, err = sdk.ph.ping(sdk.port, i)
        assert comm == COMM_SUCCESS and err == 0
        assert model == (1020 if i == XM_ID else 1060)
    sdk_port_handler.LATENCY_TIMER = 16
    try:
        assert sdk.ph.ping(sdk.port, N + 1)[1] == COMM_RX_TIMEOUT
    finally:
        sdk_port_handler.LATENCY_TIMER = 200


def test_broadcast_ping_lists_every_servo(sdk: Sdk) -> None:
    found, comm = sdk.ph.broadcastPing(sdk.port)
    assert comm == COMM_SUCCESS
    assert sorted(found) == list(range(1, N + 1))
    assert found[XM_ID][0] == 1020 and found[1][0] == 1060


def test_read_write_1_2_4_byte_items(sdk: Sdk) -> None:
    sdk.ok(sdk.w1(2, ct.LED, 1))
    assert sdk.r1(2, ct.LED)[0] == 1
    sdk.ok(sdk.w2(2, ct.POSITION_P, 900))
    assert sdk.r2(2, ct.POSITION_P)[0] == 900
    sdk.ok(sdk.w4(2, ct.PROFILE_VELOCITY, 70000 % 32768))
    assert sdk.r4(2, ct.PROFILE_VELOCITY)[0] == 70000 % 32768
    assert sdk.r2(2, ct.MODEL_NUMBER)[0] == 1060
    assert sdk.r1(2, ct.ID)[0] == 2
    assert sdk.r2(2, ct.PRESENT_INPUT_VOLTAGE)[0] == 111
    assert sdk.r2(XM_ID, ct.PRESENT_INPUT_VOLTAGE)[0] == 120
    # a value outside an item's own range: data range error, nothing written
    _, err = sdk.w1(2, ct.STATUS_RETURN_LEVEL, 3)
    assert err == p2.ERR_DATA_RANGE
    # writing a read-only item: access error; half of a 4-byte item: data length error
    assert sdk.w2(2, ct.MODEL_NUMBER, 5)[1] == p2.ERR_ACCESS
    assert sdk.w2(2, ct.GOAL_POSITION, 5)[1] == p2.ERR_DATA_LENGTH
    # XL430 has no current control: mode 0 is out of range; the XM430 accepts it
    assert sdk.w1(2, ct.OPERATING_MODE, 0)[1] == p2.ERR_DATA_RANGE
    sdk.ok(sdk.w1(XM_ID, ct.OPERATING_MODE, 0))
    sdk.ok(sdk.w1(XM_ID, ct.OPERATING_MODE, 3))


def test_eeprom_locked_while_torque_on(sdk: Sdk) -> None:
    sdk.ok(sdk.w1(3, ct.TORQUE_ENABLE, 1))
    assert sdk.w1(3, ct.RETURN_DELAY, 0)[1] == p2.ERR_ACCESS
    assert sdk.w4(3, ct.MAX_POSITION, 3000)[1] == p2.ERR_ACCESS
    assert sdk.r1(3, ct.RETURN_DELAY)[0] == 250
    sdk.ok(sdk.w1(3, ct.TORQUE_ENABLE, 0))
    sdk.ok(sdk.w1(3, ct.RETURN_DELAY, 0))
    assert sdk.r1(3, ct.RETURN_DELAY)[0] == 0


def test_goal_outside_position_limits_is_a_data_limit_error(sdk: Sdk) -> None:
    sdk.ok(sdk.w4(4, ct.MAX_POSITION, 3000))
    sdk.ok(sdk.w4(4, ct.MIN_POSITION, 1000))
    sdk.ok(sdk.w1(4, ct.TORQUE_ENABLE, 1))
    before = sdk.r4(4, ct.GOAL_POSITION)[0]
    assert sdk.w4(4, ct.GOAL_POSITION, 3001)[1] == p2.ERR_DATA_LIMIT
    assert sdk.w4(4, ct.GOAL_POSITION, 999)[1] == p2.ERR_DATA_LIMIT
    assert sdk.r4(4, ct.GOAL_POSITION)[0] == before
    sdk.ok(sdk.w4(4, ct.GOAL_POSITION, 3000))
    assert sdk.r4(4, ct.GOAL_POSITION)[0] == 3000
    # velocity limit bounds goal velocity the same way (velocity mode needs torque off to set)
    sdk.ok(sdk.w1(4, ct.TORQUE_ENABLE, 0))
    assert sdk.w4(4, ct.GOAL_VELOCITY, 300)[1] == p2.ERR_DATA_LIMIT  # limit 265 on XL430


def test_sync_write_then_sync_read_fast_sync_read_and_bulk_read(sdk: Sdk) -> None:
    ids = list(range(5, 11))
    for i in ids:
        sdk.ok(sdk.w1(i, ct.TORQUE_ENABLE, 1))
    goals = {i: 1500 + 100 * i for i in ids}
    sw = GroupSyncWrite(sdk.port, sdk.ph, ct.GOAL_POSITION, 4)
    for i, g in goals.items():
        assert sw.addParam(i, list(g.to_bytes(4, "little")))
    assert sw.txPacket() == COMM_SUCCESS
    sr = GroupSyncRead(sdk.port, sdk.ph, ct.GOAL_POSITION, 4)
    for i in ids:
        sr.addParam(i)
    assert sr.txRxPacket() == COMM_SUCCESS
    assert {i: sr.getData(i, ct.GOAL_POSITION, 4) for i in ids} == goals
    # present position moves to the goal (profile velocity 0 = full speed: well under a second)
    pr = GroupSyncRead(sdk.port, sdk.ph, ct.PRESENT_POSITION, 4)
    for i in ids:
        pr.addParam(i)

    def arrived() -> bool:
        return pr.fastSyncRead() == COMM_SUCCESS and all(
            abs(pr.getData(i, ct.PRESENT_POSITION, 4) - goals[i]) <= 2 for i in ids)

    assert _until(arrived, 2.0)
    # fast sync read answers the same as sync read
    assert sr.fastSyncRead() == COMM_SUCCESS
    assert {i: sr.getData(i, ct.GOAL_POSITION, 4) for i in ids} == goals
    # bulk read: different items per servo
    br = GroupBulkRead(sdk.port, sdk.ph)
    assert br.addParam(5, ct.GOAL_POSITION, 4)
    assert br.addParam(6, ct.MODEL_NUMBER, 2)
    assert br.addParam(XM_ID, ct.PRESENT_TEMPERATURE, 1)
    assert br.txRxPacket() == COMM_SUCCESS
    assert br.getData(5, ct.GOAL_POSITION, 4) == goals[5]
    assert br.getData(6, ct.MODEL_NUMBER, 2) == 1060
    assert 20 <= br.getData(XM_ID, ct.PRESENT_TEMPERATURE, 1) <= 60
    assert br.fastBulkRead() == COMM_SUCCESS
    assert br.getData(5, ct.GOAL_POSITION, 4) == goals[5]
    assert br.getData(6, ct.MODEL_NUMBER, 2) == 1060
    # bulk write: two servos, two items
    bw = GroupBulkWrite(sdk.port, sdk.ph)
    assert bw.addParam(7, ct.LED, 1, [1])
    assert bw.addParam(8, ct.GOAL_POSITION, 4, list((2222).to_bytes(4, "little")))
    assert bw.txPacket() == COMM_SUCCESS
    assert sdk.r1(7, ct.LED)[0] == 1
    assert sdk.r4(8, ct.GOAL_POSITION)[0] == 2222
    for i in ids:
        sdk.ok(sdk.w1(i, ct.TORQUE_ENABLE, 0))


def test_reg_write_waits_for_action(sdk: Sdk) -> None:
    sdk.ok(sdk.w1(9, ct.TORQUE_ENABLE, 1))
    start = sdk.r4(9, ct.GOAL_POSITION)[0]
    target = 1234 if start != 1234 else 1300
    sdk.ok(sdk.ph.regWriteTxRx(sdk.port, 9, ct.GOAL_POSITION, 4, list(target.to_bytes(4, "little"))))
    assert sdk.r4(9, ct.GOAL_POSITION)[0] == start
    assert sdk.r1(9, ct.REGISTERED_INSTRUCTION)[0] == 1
    assert sdk.ph.action(sdk.port, BROADCAST_ID) == COMM_SUCCESS  # broadcast: no status
    assert sdk.r4(9, ct.GOAL_POSITION)[0] == target
    assert sdk.r1(9, ct.REGISTERED_INSTRUCTION)[0] == 0
    sdk.ok(sdk.w1(9, ct.TORQUE_ENABLE, 0))


def test_status_return_level_and_unknown_instruction(sdk: Sdk) -> None:
    sdk.ok(sdk.w1(10, ct.STATUS_RETURN_LEVEL, 1))
    sdk_port_handler.LATENCY_TIMER = 16
    try:
        # level 1: a write is applied but not answered; reads still are
        assert sdk.w1(10, ct.LED, 1)[0] == COMM_RX_TIMEOUT
        assert sdk.r1(10, ct.LED)[:2] == (1, COMM_SUCCESS)
        assert sdk.w1(10, ct.STATUS_RETURN_LEVEL, 0)[0] == COMM_RX_TIMEOUT
        assert sdk.r1(10, ct.LED)[1] == COMM_RX_TIMEOUT  # level 0: reads unanswered
        assert sdk.ph.ping(sdk.port, 10)[1] == COMM_SUCCESS  # ...pings always answered
        assert sdk.w1(10, ct.STATUS_RETURN_LEVEL, 2)[0] == COMM_RX_TIMEOUT
    finally:
        sdk_port_handler.LATENCY_TIMER = 200
    assert sdk.r1(10, ct.STATUS_RETURN_LEVEL)[:2] == (2, COMM_SUCCESS)
    # an undefined instruction: instruction error; a corrupted CRC: CRC error
    pkt = [0] * 10
    pkt[4], pkt[5], pkt[6], pkt[7] = 10, 3, 0, 0x7F  # ID, LEN, instruction 0x7F
    rx, comm, err = sdk.ph.txRxPacket(sdk.port, pkt)
    assert comm == COMM_SUCCESS and err == p2.ERR_INSTRUCTION
    raw = bytearray(p2.build_instruction(10, p2.INST_READ, bytes([ct.LED, 0, 1, 0])))
    raw[-1] ^= 0xFF
    sdk.port.clearPort()
    sdk.port.writePort(bytes(raw))
    sdk.port.setPacketTimeout(12)
    rx, comm = sdk.ph.rxPacket(sdk.port, False)
    assert comm == COMM_SUCCESS and rx[4] == 10 and rx[8] == p2.ERR_CRC


def test_clear_and_factory_reset(sdk: Sdk) -> None:
    assert sdk.ph.clearMultiTurn(sdk.port, 6) == (COMM_SUCCESS, 0)
    sdk.ok(sdk.w1(6, ct.RETURN_DELAY, 3))
    sdk.ok(sdk.w1(6, ct.TORQUE_ENABLE, 1))
    assert sdk.ph.factoryReset(sdk.port, 6, 0x02)[1] == p2.ERR_ACCESS  # not under torque
    sdk.ok(sdk.w1(6, ct.TORQUE_ENABLE, 0))
    sdk.ok(sdk.ph.factoryReset(sdk.port, 6, 0x02))  # all but ID and baud
    assert _until(lambda: sdk.ph.ping(sdk.port, 6)[1] == COMM_SUCCESS, 1.0)
    assert sdk.r1(6, ct.RETURN_DELAY)[0] == 250
    assert sdk.r1(6, ct.ID)[0] == 6


def test_profile_velocity_sets_the_move_time(sdk: Sdk) -> None:
    sid = 1
    sdk.ok(sdk.w1(sid, ct.TORQUE_ENABLE, 1))
    start = sdk.r4(sid, ct.PRESENT_POSITION)[0]
    sdk.ok(sdk.w4(sid, ct.PROFILE_VELOCITY, 100))  # 22.9 rpm = 1563 ticks/s
    dist = 1000
    expected = dist / (100 * 0.229 * 4096 / 60)
    t0 = time.monotonic()
    sdk.ok(sdk.w4(sid, ct.GOAL_POSITION, start + dist))
    mid = None
    while time.monotonic() - t0 < 3.0:
        pos = sdk.r4(sid, ct.PRESENT_POSITION)[0]
        if mid is None and time.monotonic() - t0 > expected / 2:
            mid = (pos, sdk.r1(sid, ct.MOVING)[0], time.monotonic() - t0)
        if abs(pos - (start + dist)) <= 3:
            break
        time.sleep(0.005)
    took = time.monotonic() - t0
    assert took == pytest.approx(expected, abs=0.12)
    assert mid is not None and mid[1] == 1
    # mid-way it is where the profile velocity puts it (within the loop's jitter)
    assert abs((mid[0] - start) - mid[2] * dist / expected) < 200
    assert _until(lambda: sdk.r1(sid, ct.MOVING)[0] == 0, 0.5)
    # with an acceleration limit the move is longer by v/a (trapezoid)
    sdk.ok(sdk.w4(sid, ct.PROFILE_ACCELERATION, 10))  # 2441 ticks/s^2
    v, a = 100 * 0.229 * 4096 / 60, 10 * 214.577 * 4096 / 3600
    expected_acc = dist / v + v / a
    t0 = time.monotonic()
    sdk.ok(sdk.w4(sid, ct.GOAL_POSITION, start))
    assert _until(lambda: abs(sdk.r4(sid, ct.PRESENT_POSITION)[0] - start) <= 3, 3.0, 0.005)
    assert time.monotonic() - t0 == pytest.approx(expected_acc, abs=0.12)
    sdk.ok(sdk.w1(sid, ct.TORQUE_ENABLE, 0))


def test_load_rises_against_an_obstacle_then_overload_latches(sdk: Sdk) -> None:
    sid = 11  # blocked outside 1000..2500 ticks by the config
    sdk.ok(sdk.w1(sid, ct.TORQUE_ENABLE, 1))
    sdk.ok(sdk.w4(sid, ct.PROFILE_VELOCITY, 60))
    sdk.ok(sdk.w4(sid, ct.GOAL_POSITION, 3500))
    loads = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < 0.9:
        loads.append(s16(sdk.r2(sid, ct.PRESENT_LOAD)[0]))
        time.sleep(0.02)
    assert sdk.r4(sid, ct.PRESENT_POSITION)[0] == 2500
    assert max(loads) == 1000 and loads[-1] == 1000  # 100.0 % in 0.1 % units
    first_high = next(k for k, v in enumerate(loads) if v == 1000)
    assert any(100 < v < 1000 for v in loads[:first_high])  # it rose, not jumped
    # sustained saturation: overload error, torque off, alert bit in every status
    assert _until(lambda: sdk.r1(sid, ct.HARDWARE_ERROR)[0] & 0x20, 1.5)
    assert sdk.r1(sid, ct.TORQUE_ENABLE)[0] == 0
    assert sdk.ph.ping(sdk.port, sid)[2] & 0x80
    assert sdk.ph.reboot(sdk.port, sid) == (COMM_SUCCESS, 0x80)  # answered before it reboots
    assert _until(lambda: sdk.ph.ping(sdk.port, sid)[1:] == (COMM_SUCCESS, 0), 1.0)
    assert sdk.r1(sid, ct.HARDWARE_ERROR)[0] == 0


def test_bus_watchdog_stops_the_servo_and_blocks_goals_until_cleared(sdk: Sdk) -> None:
    sid = 2
    sdk.ok(sdk.w1(sid, ct.TORQUE_ENABLE, 1))
    sdk.ok(sdk.w4(sid, ct.PROFILE_VELOCITY, 30))  # slow: still moving when the watchdog fires
    start = sdk.r4(sid, ct.PRESENT_POSITION)[0]
    goal = 3900 if start < 2000 else 200
    sdk.ok(sdk.w1(sid, ct.BUS_WATCHDOG, 5))  # 100 ms
    sdk.ok(sdk.w4(sid, ct.GOAL_POSITION, goal))
    time.sleep(0.3)  # the controller "died"
    assert sdk.r1(sid, ct.BUS_WATCHDOG)[0] == 0xFF  # -1: expired
    p1 = sdk.r4(sid, ct.PRESENT_POSITION)[0]
    time.sleep(0.1)
    p2_ = sdk.r4(sid, ct.PRESENT_POSITION)[0]
    assert p1 == p2_ and abs(p1 - start) > 20 and abs(p1 - goal) > 200  # stopped mid-way, holding
    assert sdk.r4(sid, ct.GOAL_POSITION)[0] == p1
    assert sdk.r1(sid, ct.TORQUE_ENABLE)[0] == 1
    assert sdk.w4(sid, ct.GOAL_POSITION, goal)[1] == p2.ERR_DATA_RANGE
    sdk.ok(sdk.w1(sid, ct.BUS_WATCHDOG, 0))
    sdk.ok(sdk.w4(sid, ct.GOAL_POSITION, goal))
    # regular traffic keeps an armed watchdog from firing
    sdk.ok(sdk.w1(sid, ct.BUS_WATCHDOG, 5))
    t0 = time.monotonic()
    while time.monotonic() - t0 < 0.4:
        sdk.ok(sdk.r4(sid, ct.PRESENT_POSITION))
        time.sleep(0.02)
    assert sdk.r1(sid, ct.BUS_WATCHDOG)[0] == 5
    sdk.ok(sdk.w1(sid, ct.BUS_WATCHDOG, 0))
    sdk.ok(sdk.w1(sid, ct.TORQUE_ENABLE, 0))


# -- fault injection -----------------------------------------------------------------------------


def test_overheating_latches_and_only_reboot_clears_it() -> None:
    with running_fakebus(servos=4, fault_overheat={3: 0.0}, reboot_time=0.05) as fb:
        s = Sdk(fb.port)
        try:
            assert _until(lambda: s.r1(3, ct.HARDWARE_ERROR)[0] == 0x04, 1.0)
            _, comm, err = s.ph.ping(s.port, 3)
            assert comm == COMM_SUCCESS and err & 0x80  # alert bit
            assert s.ph.ping(s.port, 2)[2] == 0
            comm, err = s.w1(3, ct.TORQUE_ENABLE, 1)
            assert err == (0x80 | p2.ERR_RESULT_FAIL) and s.r1(3, ct.TORQUE_ENABLE)[0] == 0
            time.sleep(0.3)  # cooled down, still latched
            assert s.r1(3, ct.HARDWARE_ERROR)[0] == 0x04
            assert s.ph.reboot(s.port, 3) == (COMM_SUCCESS, 0x80)
            assert _until(lambda: s.ph.ping(s.port, 3)[1:] == (COMM_SUCCESS, 0), 1.0)
            assert s.r1(3, ct.HARDWARE_ERROR)[0] == 0
            s.ok(s.w1(3, ct.TORQUE_ENABLE, 1))
        finally:
            s.close()


def test_crc_faults_are_seeded_and_reported_as_corrupt_packets() -> None:
    patterns = []
    for _ in range(2):
        with running_fakebus(servos=2, fault_crc_rate=0.3, seed=7) as fb:
            s = Sdk(fb.port)
            try:
                patterns.append([s.ph.ping(s.port, 1)[1] for _ in range(60)])
            finally:
                s.close()
    assert patterns[0] == patterns[1]  # same seed, same faults
    assert set(patterns[0]) == {COMM_SUCCESS, COMM_RX_CORRUPT}
    assert 8 <= patterns[0].count(COMM_RX_CORRUPT) <= 30
    with running_fakebus(servos=3, fault_crc_rate=1.0) as fb:
        s = Sdk(fb.port)
        try:
            sr = GroupSyncRead(s.port, s.ph, ct.PRESENT_POSITION, 4)
            for i in (1, 2, 3):
                sr.addParam(i)
            assert sr.fastSyncRead() == COMM_RX_CORRUPT
        finally:
            s.close()


def test_dropped_absent_and_wrong_baud_are_timeouts() -> None:
    sdk_port_handler.LATENCY_TIMER = 16
    try:
        with running_fakebus(servos=4, fault_drop_rate=1.0) as fb:
            s = Sdk(fb.port)
            try:
                assert s.ph.ping(s.port, 1)[1] == COMM_RX_TIMEOUT
                s.port.is_using = False
            finally:
                s.close()
        with running_fakebus(servos=4, fault_absent=[3]) as fb:
            s = Sdk(fb.port)
            try:
                assert s.ph.ping(s.port, 2)[1] == COMM_SUCCESS
                assert s.ph.ping(s.port, 3)[1] == COMM_RX_TIMEOUT
                sr = GroupSyncRead(s.port, s.ph, ct.PRESENT_POSITION, 4)
                for i in (1, 2, 3, 4):
                    sr.addParam(i)
                assert sr.txRxPacket() == COMM_RX_TIMEOUT  # one missing ID fails the sync read
                assert sr.fastSyncRead() in (COMM_RX_TIMEOUT, COMM_RX_CORRUPT)  # truncated chain
                sr.removeParam(3)
                assert sr.fastSyncRead() == COMM_SUCCESS
            finally:
                s.close()
        with running_fakebus(servos=2, fault_wrong_baud=True) as fb:
            s = Sdk(fb.port)
            try:
                assert s.ph.ping(s.port, 1)[1] == COMM_RX_TIMEOUT
            finally:
                s.close()
    finally:
        sdk_port_handler.LATENCY_TIMER = 200


def test_baud_mismatch_is_silence_and_baud_writes_take_effect() -> None:
    with running_fakebus(servos=2) as fb:
        s = Sdk(fb.port)
        try:
            s.ok(s.ph.ping(s.port, 1))
            s.ok(s.w1(1, ct.BAUD, 4))  # 2 Mbps, answered at the old rate
            sdk_port_handler.LATENCY_TIMER = 16
            try:
                assert s.ph.ping(s.port, 1)[1] == COMM_RX_TIMEOUT
                s.ok(s.ph.ping(s.port, 2))
                assert s.port.setBaudRate(2_000_000)
                s.ok(s.ph.ping(s.port, 1))
                assert s.ph.ping(s.port, 2)[1] == COMM_RX_TIMEOUT
                assert s.port.setBaudRate(57600)
                assert s.ph.ping(s.port, 2)[1] == COMM_RX_TIMEOUT
            finally:
                sdk_port_handler.LATENCY_TIMER = 200
        finally:
            s.close()


def _times_ms(fn, n: int = 40) -> list[float]:  # type: ignore[no-untyped-def]
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        assert fn() == COMM_SUCCESS
        ts.append((time.perf_counter() - t) * 1e3)
    return ts


def _median_ms(fn, n: int = 40) -> float:  # type: ignore[no-untyped-def]
    return statistics.median(_times_ms(fn, n))


def _sync_read_times_ms(s: Sdk, n: int, length: int, return_delay: int, calls: int) -> list[float]:
    for i in range(1, n + 1):
        s.ok(s.w1(i, ct.RETURN_DELAY, return_delay))
    sr = GroupSyncRead(s.port, s.ph, ct.PRESENT_POSITION, length)
    for i in range(1, n + 1):
        sr.addParam(i)
    return _times_ms(sr.txRxPacket, calls)


def _sync_read_median_ms(s: Sdk, n: int, length: int, return_delay: int, calls: int) -> float:
    return statistics.median(_sync_read_times_ms(s, n, length, return_delay, calls))


def test_wire_simulation_costs_the_transmission_time() -> None:
    n, length = 12, 4
    # instruction 14 + n bytes, n statuses of 11 + length bytes; 10 bits per byte
    nbytes = (14 + n) + n * (11 + length)
    with running_fakebus(servos=n) as fb:
        s = Sdk(fb.port)
        try:
            base = _sync_read_median_ms(s, n, length, 0, 40)
        finally:
            s.close()
    # at 57600 baud the wire time (36 ms) dwarfs scheduling noise: a tight check
    with running_fakebus(servos=n, simulate_wire=True, baud=57600) as fb:
        s = Sdk(fb.port, 57600)
        try:
            slow = _sync_read_median_ms(s, n, length, 0, 7)
        finally:
            s.close()
    assert slow - base == pytest.approx(nbytes * 10 / 57600 * 1e3, rel=0.2), (slow, base)
    # at 1 Mbps (2 ms) scheduling noise on a loaded machine is comparable: bound it both ways
    with running_fakebus(servos=n, simulate_wire=True) as fb:
        s = Sdk(fb.port)
        try:
            fast_times = _sync_read_times_ms(s, n, length, 0, 40)
            fast = statistics.median(fast_times)
            expected = nbytes * 10 / 1e6 * 1e3
            # never faster than the wire allows (the emulator's own work overlaps the wait); the
            # upper bound is loose because a loaded 2-core machine adds ms of scheduling delay
            assert expected * 0.95 < fast < base + 5 * expected, (fast, base, expected)
            # Return Delay is waited too: 250 -> 0.5 ms before each of the n statuses. Compared
            # by the fastest call of each: scheduling delay only ever adds time, and on a busy
            # 2-core VM it moved the medians by ms (a median difference of 1.9 ms was seen).
            delayed = min(_sync_read_times_ms(s, n, length, 250, 40))
            assert delayed - min(fast_times) == pytest.approx(n * 0.5, rel=0.5), (delayed, fast_times)
        finally:
            s.close()


def test_hand_moves_a_servo_only_with_torque_off(sdk: Sdk) -> None:
    sid = 7  # moved by hand between 1000 and 3000 ticks (period 1 s) by the config
    sdk.ok(sdk.w1(sid, ct.TORQUE_ENABLE, 0))
    seen = set()
    for _ in range(12):
        seen.add(sdk.r4(sid, ct.PRESENT_POSITION)[0])
        time.sleep(0.05)
    assert len(seen) > 6 and min(seen) >= 1000 and max(seen) <= 3000 and max(seen) - min(seen) > 800
    sdk.ok(sdk.w1(sid, ct.TORQUE_ENABLE, 1))  # torque on: it holds where it was grabbed
    held = sdk.r4(sid, ct.PRESENT_POSITION)[0]
    time.sleep(0.1)
    assert abs(sdk.r4(sid, ct.PRESENT_POSITION)[0] - held) <= 2
    sdk.ok(sdk.w1(sid, ct.TORQUE_ENABLE, 0))


def test_launcher_log_and_clean_stop(tmp_path: Path) -> None:
    log = tmp_path / "tx.jsonl"
    with running_fakebus(servos=2, log=str(log)) as fb:
        port = fb.port
        assert Path(port).exists()
        s = Sdk(port)
        try:
            s.ok(s.ph.ping(s.port, 2))
            assert s.w1(2, ct.OPERATING_MODE, 2)[1] == p2.ERR_DATA_RANGE
        finally:
            s.close()
    assert fb.proc.returncode == 0  # SIGTERM is a clean exit
    assert not Path(port).exists()  # the pty is gone with the process
    import json

    records = [json.loads(line) for line in log.read_text().splitlines()]
    assert records[0]["inst"] == "ping" and records[0]["replies"] == [2]
    assert records[-1]["inst"] == "write" and records[-1]["errors"] == {"2": p2.ERR_DATA_RANGE}


def test_garbage_on_the_line_does_not_wedge_the_bus(sdk: Sdk) -> None:
    rng = random.Random(9)
    noise = bytes(rng.randrange(256) for _ in range(3000)) + b"\xff\xff\xfd\x00\x01\xf0\x03"
    sdk.port.writePort(noise)  # ends in a header promising 1008 more bytes
    model, comm, _ = sdk.ph.ping(sdk.port, 1)  # swallowed, then found after the stall timeout
    assert (model, comm) == (1060, COMM_SUCCESS)
    sdk.ok(sdk.ph.ping(sdk.port, 2))
