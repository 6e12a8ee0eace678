"""The BNO055 protocol module against the datasheet (BST-BNO055-DS000-14): addresses, values,
scales, framing, status codes; round trips with hypothesis."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from handctl.devices import bno055_protocol as proto


def test_register_addresses_match_the_datasheet_page0_map() -> None:
    expected = {
        "CHIP_ID": 0x00, "ACC_ID": 0x01, "MAG_ID": 0x02, "GYR_ID": 0x03, "SW_REV_ID_LSB": 0x04,
        "SW_REV_ID_MSB": 0x05, "BL_REV_ID": 0x06, "PAGE_ID": 0x07, "ACC_DATA": 0x08,
        "MAG_DATA": 0x0E, "GYR_DATA": 0x14, "EUL_DATA": 0x1A, "QUA_DATA": 0x20,
        "LIA_DATA": 0x28, "GRV_DATA": 0x2E, "TEMP": 0x34, "CALIB_STAT": 0x35,
        "ST_RESULT": 0x36, "INT_STA": 0x37, "SYS_CLK_STATUS": 0x38, "SYS_STATUS": 0x39,
        "SYS_ERR": 0x3A, "UNIT_SEL": 0x3B, "OPR_MODE": 0x3D, "PWR_MODE": 0x3E,
        "SYS_TRIGGER": 0x3F, "TEMP_SOURCE": 0x40, "AXIS_MAP_CONFIG": 0x41,
        "AXIS_MAP_SIGN": 0x42, "SIC_MATRIX": 0x43, "ACC_OFFSET": 0x55, "MAG_OFFSET": 0x5B,
        "GYR_OFFSET": 0x61, "ACC_RADIUS": 0x67, "MAG_RADIUS": 0x69,
    }  # fmt: skip
    assert {r.name: int(r) for r in proto.Reg} == expected
    assert proto.PAGE0_LAST == 0x6A
    assert (proto.CHIP_ID_VALUE, proto.ACC_ID_VALUE, proto.MAG_ID_VALUE, proto.GYR_ID_VALUE) == (
        0xA0, 0xFB, 0x32, 0x0F,
    )  # fmt: skip
    assert int(proto.Reg1.ACC_CONFIG) == 0x08 and int(proto.Reg1.UNIQUE_ID) == 0x50


def test_operation_modes_status_codes_and_timings() -> None:
    assert int(proto.OperationMode.CONFIG) == 0x00
    assert int(proto.OperationMode.IMU) == 0x08
    assert int(proto.OperationMode.NDOF_FMC_OFF) == 0x0B
    assert int(proto.OperationMode.NDOF) == 0x0C
    assert {s.name: int(s) for s in proto.Status} == {
        "WRITE_SUCCESS": 0x01, "READ_FAIL": 0x02, "WRITE_FAIL": 0x03,
        "REGMAP_INVALID_ADDRESS": 0x04, "REGMAP_WRITE_DISABLED": 0x05,
        "WRONG_START_BYTE": 0x06, "BUS_OVER_RUN_ERROR": 0x07, "MAX_LENGTH_ERROR": 0x08,
        "MIN_LENGTH_ERROR": 0x09, "RECEIVE_CHARACTER_TIMEOUT": 0x0A,
    }  # fmt: skip
    # Table 3-6: CONFIG -> any 7 ms, any -> CONFIG 19 ms.
    assert (proto.CONFIG_TO_ANY_S, proto.ANY_TO_CONFIG_S) == (0.007, 0.019)
    assert proto.SYS_TRIGGER_RST_SYS == 0x20 and proto.SYS_TRIGGER_CLK_SEL == 0x80
    assert proto.status_name(7) == "BUS_OVER_RUN_ERROR (0x07)"
    assert "0x42" in proto.status_name(0x42)


def test_framing_of_reads_and_writes() -> None:
    assert proto.encode_read(0x00, 1) == bytes.fromhex("AA 01 00 01")
    assert proto.encode_read(proto.BURST_START, proto.BURST_LENGTH) == bytes.fromhex("AA 01 08 2E")
    assert proto.encode_write(0x3D, b"\x0c") == bytes.fromhex("AA 00 3D 01 0C")
    assert proto.encode_write(0x55, bytes(22))[:4] == bytes.fromhex("AA 00 55 16")
    for bad in ((0x80, 1), (0x00, 0), (0x00, 129)):
        with pytest.raises(ValueError):
            proto.encode_read(*bad)
    with pytest.raises(ValueError):
        proto.encode_write(0x3D, b"")


def test_burst_span_covers_accel_gyro_quaternion_and_calibration_status() -> None:
    span = range(proto.BURST_START, proto.BURST_START + proto.BURST_LENGTH)
    for reg in (proto.Reg.ACC_DATA, proto.Reg.GYR_DATA, proto.Reg.QUA_DATA, proto.Reg.CALIB_STAT):
        assert int(reg) in span
    assert proto.BURST_START == 0x08 and proto.BURST_LENGTH == 46
    assert proto.OFFSETS_START == 0x55 and proto.OFFSETS_LENGTH == 22


def test_parse_status_data_need_more_and_garbage() -> None:
    assert proto.parse_response(b"\xee\x01") == proto.Parsed("status", 2, status=1)
    assert proto.parse_response(b"\xee\x07\xbb").status == 0x07
    assert proto.parse_response(b"\xee").kind == "need_more"
    assert proto.parse_response(b"").kind == "need_more"
    reply = b"\xbb\x03\x01\x02\x03"
    assert proto.parse_response(reply) == proto.Parsed("data", 5, data=b"\x01\x02\x03")
    assert proto.parse_response(reply[:4]).kind == "need_more"
    assert proto.parse_response(reply, expected_length=3).kind == "data"
    # A length other than the outstanding read's is garbage (a corrupted length byte).
    wrong = proto.parse_response(reply, expected_length=4)
    assert wrong.kind == "garbage" and wrong.consumed == len(reply)  # no header follows
    # Garbage is skipped up to the next byte that could start a reply.
    junk = proto.parse_response(b"\x12\x34\xee\x01")
    assert junk == proto.Parsed("garbage", 2)
    assert proto.parse_response(b"\xee\x00").kind == "garbage"  # 0x00 is no status code
    assert proto.parse_response(b"\xbb\x00").kind == "garbage"  # a read is 1..128 bytes
    assert proto.parse_response(b"\x00\x00\x00") == proto.Parsed("garbage", 3)


@settings(max_examples=200, deadline=None)
@given(
    data=st.binary(min_size=1, max_size=128),
    junk=st.binary(max_size=20).filter(lambda b: 0xBB not in b and 0xEE not in b),
)
def test_parse_recovers_a_reply_after_garbage(data: bytes, junk: bytes) -> None:
    buf = bytearray(junk + bytes((0xBB, len(data))) + data)
    replies = []
    while buf:
        parsed = proto.parse_response(buf, expected_length=len(data))
        assert parsed.kind != "need_more"
        assert 0 < parsed.consumed <= len(buf)
        if parsed.kind == "data":
            replies.append(parsed.data)
        del buf[: parsed.consumed]
    assert replies == [data]


@settings(max_examples=300, deadline=None)
@given(buf=st.binary(max_size=80), expected=st.one_of(st.none(), st.integers(1, 128)))
def test_parse_never_raises_and_always_progresses_or_waits(
    buf: bytes, expected: int | None
) -> None:
    parsed = proto.parse_response(buf, expected)
    assert parsed.kind in ("data", "status", "need_more", "garbage")
    if parsed.kind == "need_more":
        assert parsed.consumed == 0
    else:
        assert 0 < parsed.consumed <= len(buf)
    if parsed.kind == "data":
        assert buf[0] == 0xBB and len(parsed.data) == buf[1]


def test_decode_scales_from_raw_registers() -> None:
    # Hand-built registers: accel 981 LSB (9.81 m/s²), gyro 900 LSB (1 rps) or 16 LSB (1 dps),
    # quaternion w = 2^14 (1.0), calibration 0b11_10_01_00.
    words = [0] * 22
    words[2] = 981  # ACC Z
    words[6] = 900  # GYR X
    words[12] = 1 << 14  # QUA W
    words[13] = -(1 << 13)  # QUA X = -0.5
    raw = struct.pack("<22hbB", *words, 23, 0b11100100)
    rps = proto.decode_burst(raw, unit_sel=proto.UNIT_GYR_RPS)
    assert rps.accel_m_s2[2] == pytest.approx(9.81)
    assert rps.gyro_rad_s[0] == pytest.approx(1.0)
    assert rps.quaternion_wxyz.tolist() == [1.0, -0.5, 0.0, 0.0]
    assert rps.temperature == 23
    assert rps.calibration == proto.CalibrationStatus(sys=3, gyr=2, acc=1, mag=0)
    dps = proto.decode_burst(raw, unit_sel=0)
    assert dps.gyro_rad_s[0] == pytest.approx(math.radians(900 / 16))
    mg = proto.decode_burst(raw, unit_sel=proto.UNIT_ACC_MG)
    assert mg.accel_m_s2[2] == pytest.approx(0.981 * proto.STANDARD_GRAVITY)
    with pytest.raises(ValueError):
        proto.decode_burst(raw[:-1])


@settings(max_examples=100, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    unit_sel=st.sampled_from(
        [0, proto.UNIT_GYR_RPS, proto.UNIT_ACC_MG, proto.UNIT_ACC_MG | proto.UNIT_GYR_RPS]
    ),
)
def test_encode_decode_round_trip_within_quantisation(seed: int, unit_sel: int) -> None:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    gyro, lin = rng.uniform(-30, 30, 3), rng.uniform(-20, 20, 3)
    grav = rng.normal(size=3)
    grav *= 9.80665 / np.linalg.norm(grav)
    accel = lin + grav
    calib = int(rng.integers(0, 256))
    raw = proto.encode_burst(
        accel_m_s2=accel, gyro_rad_s=gyro, quaternion_wxyz=q, linear_accel_m_s2=lin,
        gravity_m_s2=grav, calibration=calib, unit_sel=unit_sel,
    )  # fmt: skip
    b = proto.decode_burst(raw, unit_sel)
    a_step, g_step = proto.accel_scale(unit_sel), proto.gyro_scale(unit_sel)
    assert np.allclose(b.accel_m_s2, accel, atol=a_step / 2 + 1e-12)
    assert np.allclose(b.linear_accel_m_s2, lin, atol=a_step / 2 + 1e-12)
    assert np.allclose(b.gyro_rad_s, gyro, atol=g_step / 2 + 1e-12)
    assert np.allclose(b.quaternion_wxyz, q, atol=0.5 / 2**14 + 1e-12)
    assert b.calibration.to_byte() == calib
    assert proto.check_burst(b) == ""


def test_check_burst_catches_inconsistent_blocks() -> None:
    q = np.array([1.0, 0.0, 0.0, 0.0])
    g = np.array([0.0, 0.0, 9.80665])

    def burst(**kw: object) -> proto.Burst:
        args = dict(accel_m_s2=g + 1.0, gyro_rad_s=np.zeros(3), quaternion_wxyz=q,
                    linear_accel_m_s2=np.ones(3), gravity_m_s2=g)  # fmt: skip
        args.update(kw)
        return proto.decode_burst(proto.encode_burst(**args))  # type: ignore[arg-type]

    assert proto.check_burst(burst()) == ""
    assert "zero quaternion" in proto.check_burst(burst(quaternion_wxyz=np.zeros(4)))
    assert "norm" in proto.check_burst(burst(quaternion_wxyz=np.array([0.9, 0.0, 0.0, 0.0])))
    assert "gravity" in proto.check_burst(burst(gravity_m_s2=g * 1.2, accel_m_s2=g * 1.2 + 1))
    assert "linear" in proto.check_burst(burst(accel_m_s2=g + 2.0))


def test_placements_are_the_datasheet_table_and_proper_rotations() -> None:
    assert proto.PLACEMENTS == {
        "P0": (0x21, 0x04), "P1": (0x24, 0x00), "P2": (0x24, 0x06), "P3": (0x21, 0x02),
        "P4": (0x24, 0x03), "P5": (0x21, 0x01), "P6": (0x21, 0x07), "P7": (0x24, 0x05),
    }  # fmt: skip
    for config, sign in proto.PLACEMENTS.values():
        M = proto.remap_matrix(config, sign)
        assert np.allclose(M @ M.T, np.eye(3))
        assert np.linalg.det(M) == pytest.approx(1.0)
    assert np.array_equal(proto.remap_matrix(0x24, 0x00), np.eye(3))
    # P0: remapped X = -chip Y, remapped Y = chip X (config 0x21 swaps X/Y, sign bit 2 negates X).
    assert proto.remap_matrix(*proto.axis_remap_for_placement("p0")).tolist() == [
        [0, -1, 0], [1, 0, 0], [0, 0, 1],
    ]  # fmt: skip
    assert not proto.axis_remap_valid(0x25, 0)  # Y and X both from chip Y
    assert not proto.axis_remap_valid(0x27, 0)  # axis code 11 is invalid
    with pytest.raises(ValueError):
        proto.axis_remap_for_placement("P8")


def test_offsets_layout_and_calibration_status_bits() -> None:
    off = proto.Offsets(accel=(1, -2, 3), mag=(-4, 5, -6), gyro=(7, -8, 9), accel_radius=1000,
                    mag_radius=480)  # fmt: skip
    raw = off.to_bytes()
    assert len(raw) == 22
    assert raw[:2] == (1).to_bytes(2, "little", signed=True)  # ACC_OFFSET_X_LSB at 0x55
    assert raw[-2:] == (480).to_bytes(2, "little")  # MAG_RADIUS at 0x69..0x6A, written last
    assert proto.Offsets.from_bytes(raw) == off
    assert proto.CalibrationStatus.from_byte(0xFF).fully_calibrated
    assert proto.CalibrationStatus.from_byte(0b00110000) == proto.CalibrationStatus(0, 3, 0, 0)
    assert proto.SelfTest.from_byte(0x0F).passed and not proto.SelfTest.from_byte(0x0E).passed
