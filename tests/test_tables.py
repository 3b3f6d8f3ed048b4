"""Tests for servoflow.drivers.control_table: table sanity, lookups, value codecs."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from servoflow.drivers import control_table as t
from servoflow.drivers.control_table import Register

CANONICAL = [
    "model_number", "firmware_version", "id", "baud_rate", "return_delay_time",
    "status_return_level", "homing_offset", "min_position_limit", "max_position_limit",
    "torque_enable", "goal_position", "present_position", "present_velocity",
    "present_input_voltage", "present_temperature", "moving",
]  # fmt: skip


@pytest.mark.parametrize("model", t.models(), ids=lambda m: f"{m.family}:{m.name}")
def test_registers_sane_and_disjoint(model: t.Model) -> None:
    regs = sorted(model.registers.values(), key=lambda r: r.address)
    for r in regs:
        assert r.size in (1, 2, 4), r
        assert not (r.signed and r.sign_bit is not None), r
        if r.sign_bit is not None:
            assert r.sign_bit < 8 * r.size, r
        t.to_raw(r, r.default)  # every default fits its register
        assert r.eeprom == (r.address < t.get_family(model.family).eeprom_end)
    for a, b in zip(regs, regs[1:]):
        assert a.end <= b.address, f"{a.name} overlaps {b.name}"
    for _addr, data, count in model.indirect:
        assert not model.registers_in(data, count)
    assert model.reg("model_number").default == model.number
    assert model.centre * 2 == model.resolution
    assert model.max_speed_dps > 0 and model.velocity_unit_dps > 0
    assert model.baud_codes[model.reg("baud_rate").default] > 0


@pytest.mark.parametrize("model", t.models(), ids=lambda m: f"{m.family}:{m.name}")
def test_canonical_names_present(model: t.Model) -> None:
    for name in CANONICAL:
        if name == "homing_offset" and model.family in ("dynamixel1", "feetech-scs"):
            continue
        assert model.has(name), name


def test_family_specific_names() -> None:
    for m in t.models("dynamixel2"):
        for name in ("hardware_error_status", "shutdown", "profile_velocity", "profile_acceleration"):
            assert m.has(name)
    for m in t.models("dynamixel1"):
        assert m.has("moving_speed") and m.has("torque_limit") and m.has("lock")
    for fam in ("feetech-sts", "feetech-scs"):
        for m in t.models(fam):
            assert m.has("goal_speed") and m.has("acceleration") and m.has("lock")
    assert t.get_model("SCS0009").reg("lock").address == 48
    assert t.get_model("STS3215").reg("lock").address == 55
    assert not t.get_model("SCS0009").has("homing_offset")
    assert not t.get_model("SCS0009").has("operating_mode")


def test_model_numbers_unique_per_family() -> None:
    for fam in t.FAMILIES:
        numbers = [m.number for m in t.models(fam)]
        assert len(numbers) == len(set(numbers)), fam
        for m in t.models(fam):
            assert t.model_by_number(fam, m.number) is m
    assert t.model_by_number("dynamixel2", 12345) is None


def test_expected_models() -> None:
    expected = {
        ("dynamixel2", "XL430-W250"): 1060, ("dynamixel2", "XM430-W350"): 1020,
        ("dynamixel2", "XM430-W210"): 1030, ("dynamixel2", "XL330-M288"): 1200,
        ("dynamixel2", "MX-28"): 30, ("dynamixel1", "AX-12A"): 12, ("dynamixel1", "MX-28"): 29,
        ("feetech-sts", "STS3215"): 777, ("feetech-sts", "STS3250"): 2825,
        ("feetech-scs", "SCS0009"): 1284,
    }  # fmt: skip
    for (fam, name), number in expected.items():
        assert t.get_model(name, fam).number == number


def test_models_hashable_and_firmware() -> None:
    assert len({m for m in t.models()} | set(t.models())) == len(t.models())
    assert hash(t.get_family("dynamixel2")) == hash(t.get_family("dynamixel2"))
    assert t.get_model("STS3215").firmware == t.get_model("STS3215").reg("firmware_version").default == 3
    assert t.get_model("XL430-W250").firmware == 46


def test_get_model_lookup() -> None:
    assert t.get_model("xl430_w250").name == "XL430-W250"
    assert t.get_model("sts3215").family == "feetech-sts"
    mx1 = t.get_model("MX-28", "dynamixel1")
    mx2 = t.get_model("mx-28", "dynamixel2")
    assert (mx1.number, mx1.resolution, mx1.range_deg) == (29, 4096, 360.0)
    assert (mx2.number, mx2.reg("goal_position").address) == (30, 116)
    assert mx1.reg("goal_position").address == 30
    with pytest.raises(t.UnknownModel, match="several families"):
        t.get_model("MX-28")
    with pytest.raises(t.UnknownModel, match="XL999"):
        t.get_model("XL999")
    with pytest.raises(ValueError, match="protocol family"):
        t.models("dynamixel3")


def test_unknown_register_names_model() -> None:
    with pytest.raises(t.UnknownRegister, match=r"AX-12A.*profile_velocity"):
        t.get_model("AX-12A").reg("profile_velocity")
    with pytest.raises(LookupError):
        t.get_model("AX-12A").reg("nope")


def test_resolution_and_range() -> None:
    ax = t.get_model("AX-12A")
    assert (ax.resolution, ax.range_deg, ax.centre) == (1024, 300.0, 512)
    assert t.get_model("SCS0009").resolution == 1024
    assert t.get_model("STS3215").centre == 2048


def test_baud_codes() -> None:
    x = t.get_model("XL430-W250")
    assert x.baud_codes[0] == 9600 and x.baud_codes[3] == 1_000_000 and x.baud_codes[7] == 4_500_000
    assert 7 not in t.get_model("XL330-M288").baud_codes
    assert max(t.get_model("XL330-M288").baud_codes) == 6
    ax = t.get_model("AX-12A")
    assert ax.baud_codes[1] == 1_000_000 and ax.reg("baud_rate").default == 1
    assert ax.baud_code(57_600) == 34
    for code, bps in ax.baud_codes.items():  # BPS = 2 Mbps / (code + 1), within 3 %
        assert abs(2_000_000 / (code + 1) - bps) / bps < 0.03
    assert t.get_model("MX-28", "dynamixel1").reg("baud_rate").default == 34
    sts = t.get_model("STS3215")
    assert sts.baud_codes[0] == 1_000_000 and sts.baud_codes[5] == 76_800
    with pytest.raises(ValueError, match="supported"):
        x.baud_code(12345)


def test_error_bits() -> None:
    x = t.get_model("XM430-W350")
    assert x.decode_hardware_error(0b100101) == ("input_voltage", "overheating", "overload")
    assert x.decode_hardware_error(0x02) == ("bit_1",)
    p2 = t.get_family("dynamixel2")
    assert p2.decode_status_error(0x80) == ("alert",)
    assert p2.decode_status_error(0x07) == ("access",)
    assert p2.decode_status_error(0x00) == ()
    assert t.status_error_bits("dynamixel1")[5] == "overload"
    assert t.get_family("dynamixel1").decode_status_error(0x24) == ("overheating", "overload")
    assert t.status_error_bits("feetech-sts") == {
        0: "input_voltage", 1: "angle_sensor", 2: "overheating", 3: "overcurrent", 5: "overload"
    }  # fmt: skip


def test_factory_defaults() -> None:
    x = t.get_model("XL430-W250")
    assert x.reg("return_delay_time").default == 250
    assert x.reg("id").default == 1 and x.reg("baud_rate").default == 1
    assert x.reg("operating_mode").default == 3 and x.operating_modes["position"] == 3
    assert t.get_model("STS3215").operating_modes["position"] == 0
    mem = x.default_memory()
    assert mem[0:2] == bytes([0x24, 0x04]) and mem[7] == 1 and mem[9] == 250
    scs = t.get_model("SCS0009").default_memory()
    assert scs[3:5] == bytes([0x05, 0x04])  # series, model: big-endian 1284
    assert t.get_model("STS3215").default_memory()[3:5] == bytes([0x09, 0x03])


def test_signs() -> None:
    sts = t.get_model("STS3215")
    assert sts.reg("present_load").sign_bit == 10
    assert sts.reg("homing_offset").sign_bit == 11
    assert sts.reg("goal_position").sign_bit == 15
    assert sts.reg("present_current").sign_bit == 15
    assert t.get_model("SCS0009").reg("goal_speed").sign_bit == 15
    assert t.get_model("AX-12A").reg("present_load").sign_bit == 10
    x = t.get_model("XM430-W350")
    assert x.reg("homing_offset").signed and x.reg("present_velocity").signed
    assert not x.reg("profile_velocity").signed


# --- value codecs ----------------------------------------------------------------


def test_sign_magnitude_and_twos_complement() -> None:
    sts = t.get_model("STS3215")
    assert sts.encode("goal_position", -100) == bytes([0x64, 0x80])
    assert sts.decode("present_position", bytes([0x64, 0x80])) == -100
    assert sts.encode("present_load", -5) == (5 | 1 << 10).to_bytes(2, "little")
    assert sts.encode("homing_offset", -2047) == (2047 | 1 << 11).to_bytes(2, "little")
    with pytest.raises(t.RegisterValueError, match="homing_offset"):
        sts.encode("homing_offset", -2048)
    scs = t.get_model("SCS0009")
    assert scs.encode("goal_position", 512) == bytes([0x02, 0x00])
    assert scs.encode("goal_speed", -1000) == bytes([0x83, 0xE8])
    x = t.get_model("XL430-W250")
    assert x.encode("homing_offset", -131073) == bytes([0xFF, 0xFF, 0xFD, 0xFF])
    assert x.decode("present_velocity", bytes([0xFF, 0xFF, 0xFF, 0xFF])) == -1
    with pytest.raises(t.RegisterValueError, match="out of range"):
        x.encode("goal_position", 2**31)
    with pytest.raises(t.RegisterValueError):
        x.encode("profile_velocity", -1)


def test_four_byte_word_order() -> None:
    assert t.pack_raw(0x11223344, 4, "little") == bytes([0x44, 0x33, 0x22, 0x11])
    # SDK MAKEDWORD(MAKEWORD(b0,b1), MAKEWORD(b2,b3)) with big-endian words: low word first
    assert t.pack_raw(0x11223344, 4, "big") == bytes([0x33, 0x44, 0x11, 0x22])
    assert t.unpack_raw(bytes([0x33, 0x44, 0x11, 0x22]), "big") == 0x11223344


def test_matches_scservo_sdk_word_helpers() -> None:
    import scservo_sdk.scservo_def as d

    saved = d.SCS_END
    try:
        for end, order in ((0, "little"), (1, "big")):
            d.SCS_END = end  # the SDK's global; restored below
            v = 0x12345678
            sdk = [d.SCS_LOBYTE(d.SCS_LOWORD(v)), d.SCS_HIBYTE(d.SCS_LOWORD(v)),
                   d.SCS_LOBYTE(d.SCS_HIWORD(v)), d.SCS_HIBYTE(d.SCS_HIWORD(v))]  # fmt: skip
            assert t.pack_raw(v, 4, order) == bytes(sdk)
            assert d.SCS_TOSCS(-100, 15) == t.to_raw(t.get_model("STS3215").reg("goal_position"), -100)
    finally:
        d.SCS_END = saved


registers = st.builds(
    Register,
    name=st.just("r"),
    address=st.just(0),
    size=st.sampled_from([1, 2, 4]),
    writable=st.just(True),
    eeprom=st.just(False),
    sign_bit=st.none(),
    signed=st.booleans(),
).flatmap(
    lambda r: st.one_of(
        st.just(r),
        st.integers(1, 8 * r.size - 1).map(
            lambda b: Register(r.name, 0, r.size, True, False, b, False, 0)
        ),
    )
)


@given(registers, st.data(), st.sampled_from(["little", "big"]))
def test_value_round_trip(reg: Register, data: st.DataObject, order: t.ByteOrder) -> None:
    value = data.draw(st.integers(reg.min_value, reg.max_value))
    raw = t.to_raw(reg, value)
    assert 0 <= raw < 1 << (8 * reg.size)
    assert t.from_raw(reg, raw) == value
    assert t.unpack_value(reg, t.pack_value(reg, value, order), order) == value


# --- agreement with the installed dynamixel_easy_sdk .model files ----------------

EASY_FILES = {
    "XL430-W250": "xl430_w250.model",
    "XM430-W350": "xm430_w350.model",
    "XM430-W210": "xm430_w210.model",
    "XL330-M288": "xl330_m288_fw52.model",
    "MX-28": "mx_28.model",
}


def _easy_rows(filename: str) -> list[tuple[int, int, str]]:
    import dynamixel_easy_sdk

    path = Path(dynamixel_easy_sdk.__file__).parent / "control_table" / filename
    rows, in_table = [], False
    for line in path.read_text().splitlines():
        if line.startswith("["):
            in_table = line.strip() == "[control table]"
            continue
        parts = line.split("\t")
        if in_table and len(parts) == 3 and parts[0].isdigit():
            rows.append((int(parts[0]), int(parts[1]), parts[2]))
    return rows


def _snake(name: str) -> str:
    # "Secondary(Shadow) ID" -> secondary_id, "BUS Watchdog" -> bus_watchdog
    return re.sub(r"\(.*?\)", "", name).strip().lower().replace(" ", "_")


@pytest.mark.parametrize("model_name", sorted(EASY_FILES))
def test_p2_tables_match_easy_sdk(model_name: str) -> None:
    model = t.get_model(model_name, "dynamixel2")
    for address, size, name in _easy_rows(EASY_FILES[model_name]):
        if name.startswith("Indirect"):
            if name == "Indirect Data 1":
                assert address == model.indirect[0][1]
            continue
        reg = model.reg(_snake(name))
        assert (reg.address, reg.size) == (address, size), name
    assert t.model_by_number("dynamixel2", model.number) is model
