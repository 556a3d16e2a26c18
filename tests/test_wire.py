"""The physical CAN wire model (bridge/wire.py) and ``hdd-hil busload``.

Known answers come from two independent implementations, run on the same frames:
classic CAN from can-utils' ``canframelen.c`` (``cfl_exact``, the code behind
``canbusload -e``; tests/vcan/test_canbusload.py also checks the live tool), CAN FD from
Pierre Molinaro's ``CANFDFrameGenerator.h`` (codes-can, ISO CAN FD frame generator whose
frames a CAN FD controller accepts), which agreed with this model bit for bit on 20 000
random frames of every length, 11- and 29-bit, with and without BRS.
"""
from __future__ import annotations

import json
import re

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge import codec, wire
from bridge.wire import (CRC15, CRC17, CRC21, FD_LENGTHS, arbitration_winner, classic_frame, crc, fd_frame,
                         frame_bits, parse_wire, stuff, unstuffed_bits, worst_bits)
from hdd_hil.cli import main
from hdd_core.errors import EXIT_VERDICT, UserError


def bitstr(data: bytes) -> str:
    return "".join(f"{b:08b}" for b in data)


def destuff(bits: str) -> str:
    """Remove the bit after every 5 equal bits (what a receiver does)."""
    out, last, run, i = [], "", 0, 0
    while i < len(bits):
        b = bits[i]
        out.append(b)
        run = run + 1 if b == last else 1
        last = b
        i += 1
        if run == 5 and i < len(bits):
            assert bits[i] != b, f"stuff bit at {i} equals the run"
            last, run = bits[i], 1
            i += 1
    return "".join(out)


def longest_run(bits: str) -> int:
    return max(len(m.group()) for m in re.finditer(r"0+|1+", bits))


# --- CRCs: the catalogue check values (CRC RevEng: CRC-15/CAN, CRC-17/CAN-FD, CRC-21/CAN-FD) ----------
@pytest.mark.parametrize("spec, check", [((15, 0x4599, 0), 0x059E), ((17, 0x1685B, 0), 0x04F03),
                                         ((21, 0x102899, 0), 0x0ED841)])
def test_crc_check_values(spec, check) -> None:
    assert crc(bitstr(b"123456789"), spec) == check


@given(st.text(alphabet="01", max_size=200), st.sampled_from([CRC15, CRC17, CRC21]))
def test_crc_remainder_of_message_and_crc_is_zero(bits, spec) -> None:
    """A receiver's check: the CRC register over message + CRC ends at 0 (init 0)."""
    width, poly, _ = spec
    c = crc(bits, (width, poly, 0))
    assert crc(bits + format(c, f"0{width}b"), (width, poly, 0)) == 0


# --- the classic arithmetic (platform-facts.md; can-utils canframelen.h) ---------------------------------
def test_classic_eight_bytes_111_unstuffed_135_at_most() -> None:
    assert unstuffed_bits(8) == 111          # incl. the 3-bit IFS
    assert worst_bits(8) == 135
    assert wire.IFS_BITS == 3


@pytest.mark.parametrize("n", range(9))
def test_classic_bounds_match_canbusload_formulas(n) -> None:
    assert unstuffed_bits(n) == 47 + 8 * n and unstuffed_bits(n, extended=True) == 67 + 8 * n
    assert worst_bits(n) == 55 + 10 * n and worst_bits(n, extended=True) == 80 + 10 * n


# --- known frames --------------------------------------------------------------------------------------
#: (id, payload hex, total bits, stuff bits, CRC-15): totals from can-utils' cfl_exact
CLASSIC = [
    (0x110, "0000000000000100", 125, 14, 0x04A7),   # PositionSample seq 0, 0 m, realtime (codec)
    (0x100, "0000000000000300", 125, 14, 0x3D5B),   # CurrentCommand seq 0, 0 A, track-follow (codec)
    (0x000, "0000000000000000", 127, 16, 0x145B),   # all dominant
    (0x32E, "cca55aa5332a5554", 111, 0, 0x2CA5),    # best case: not one stuff bit
    (0x000, "1f0f0f83e0ffc1e0", 130, 19, 0x5F06),   # the most found in 200 000 random tries
]


@pytest.mark.parametrize("can_id, hexdata, total, stuffed, crc15", CLASSIC)
def test_classic_known_frames(can_id, hexdata, total, stuffed, crc15) -> None:
    f = classic_frame(can_id, bytes.fromhex(hexdata))
    assert (f.total, f.stuff_bits, f.crc, f.unstuffed) == (total, stuffed, crc15, 111)
    assert f.nominal_bits == total and f.data_bits == 0
    assert f.bits.endswith("1" + "0" + "1" + "1" * 10)        # CRC del, ACK (acknowledged), ACK del, EOF, IFS


def test_the_model_takes_the_codecs_frames() -> None:
    """servo_messages() encodes with the codec of the running bus (v2, E2E): the same bytes
    as a ServoCodec with the default data ID, 8 bytes each."""
    cdc = codec.ServoCodec()
    msgs = {m.name: m for m in wire.servo_messages()}
    assert msgs["PositionSample"].encode(0) == cdc.encode_position_sample(0, 0.0, codec.PS_REALTIME)
    assert msgs["CurrentCommand"].encode(0) == codec.ServoCodec().encode_current_command(0, 0.0, codec.MODE_TRACK_FOLLOW, 0)
    assert all(len(m.encode(k)) == 8 for m in msgs.values() for k in (0, 1, 77))


#: (id, payload hex or length of zeros, extended, brs, total, CRC, stuff count, nominal, data):
#: from Molinaro's ISO CAN FD generator
FD = [
    (0x110, "0000000000000100", False, True, 139, 0x1C824, 13, 30, 109),
    (0x100, "0000000000000300", False, True, 140, 0x0D3CA, 14, 31, 109),
    (0x7FF, "", False, True, 64, 0x1363E, 2, 31, 33),
    (0x1ABCDEF, "00" * 64, True, True, 702, 0x1050B0, 104, 50, 652),
    (0x010, "ff" * 32, False, True, 376, 0x7580D, 53, 31, 345),
    (0x123, "deadbeefcafef00d", False, False, 130, 0x1831E, 4, 130, 0),
]


@pytest.mark.parametrize("can_id, hexdata, ext, brs, total, crc_, n_stuff, nominal, data", FD)
def test_fd_known_frames(can_id, hexdata, ext, brs, total, crc_, n_stuff, nominal, data) -> None:
    payload = bytes.fromhex(hexdata)
    f = fd_frame(can_id, payload, extended=ext, brs=brs)
    assert (f.total, f.crc, f.stuff_bits, f.nominal_bits, f.data_bits) == (total, crc_, n_stuff, nominal, data)
    assert f.crc_width == (21 if len(payload) > 16 else 17)
    assert f.fixed_stuff_bits == (7 if len(payload) > 16 else 6)
    assert f.unstuffed == unstuffed_bits(len(payload), fd=True, extended=ext)


def test_fd_frame_time_at_1_and_8_mbit() -> None:
    f = fd_frame(0x110, bytes.fromhex(FD[0][1]))
    assert f.time_s(1e6, 8e6) == pytest.approx(30e-6 + 109 / 8e6)


def test_fd_without_brs_runs_at_the_nominal_rate() -> None:
    f = fd_frame(0x110, bytes(8), brs=False)
    assert f.data_bits == 0 and f.time_s(1e6, 8e6) == pytest.approx(f.total / 1e6)


# --- properties --------------------------------------------------------------------------------------------
ids = st.integers(0, 0x7FF)
ext_ids = st.integers(0, (1 << 29) - 1)


@settings(max_examples=300)
@given(st.booleans(), st.data())
def test_classic_stuffing_properties(extended, data) -> None:
    can_id = data.draw(ext_ids if extended else ids)
    payload = data.draw(st.binary(max_size=8))
    f = classic_frame(can_id, payload, extended=extended)
    n = len(payload)
    assert unstuffed_bits(n, extended=extended) <= f.total <= worst_bits(n, extended=extended)
    assert f.total == f.unstuffed + f.stuff_bits
    region = f.bits[:f.stuffed_end]
    assert longest_run(region) <= 5, region
    plain = destuff(region)                        # the receiver gets back SOF .. CRC
    assert len(plain) == (39 if extended else 19) + 8 * n + 15
    assert plain[-15 - 8 * n:-15] == bitstr(payload)
    assert crc(plain, CRC15) == 0                  # and the CRC checks


@settings(max_examples=300)
@given(st.booleans(), st.booleans(), st.data())
def test_fd_stuffing_properties(extended, brs, data) -> None:
    can_id = data.draw(ext_ids if extended else ids)
    n = data.draw(st.sampled_from(FD_LENGTHS))
    payload = data.draw(st.binary(min_size=n, max_size=n))
    f = fd_frame(can_id, payload, extended=extended, brs=brs)
    assert unstuffed_bits(n, fd=True, extended=extended) + f.fixed_stuff_bits <= f.total
    assert f.total <= worst_bits(n, fd=True, extended=extended)
    region = f.bits[:f.stuffed_end]
    assert longest_run(region) <= 5, region
    # the CRC field: 4 + CRC width bits with a fixed stuff bit before every 4th, each the complement
    width = 21 if n > 16 else 17
    field = region[-(4 + width + f.fixed_stuff_bits):]
    for i in range(0, len(field), 5):
        assert field[i] != (region[-len(field) - 1] if i == 0 else field[i - 1])
    body = "".join(b for i, b in enumerate(field) if i % 5)
    sc, parity, crc_bits = body[:3], body[3], body[4:]
    gray = [0, 1, 3, 2, 6, 7, 5, 4]
    assert gray[f.stuff_bits % 8] == int(sc, 2) and (sc + parity).count("1") % 2 == 0
    assert int(crc_bits, 2) == f.crc
    dyn = region[:-len(field)]
    assert crc(dyn + sc + parity + crc_bits, (width, CRC17[1] if width == 17 else CRC21[1], 1 << (width - 1))) == 0
    plain = destuff(dyn)                           # SOF .. DATA as the receiver gets it back
    assert len(plain) == (41 if extended else 22) + 8 * n and len(dyn) == len(plain) + f.stuff_bits
    assert plain[len(plain) - 8 * n:] == bitstr(payload)
    assert f.nominal_bits + f.data_bits == f.total
    if not brs:
        assert f.data_bits == 0


@given(st.text(alphabet="01", max_size=120))
def test_stuff_then_destuff_is_identity(bits) -> None:
    stuffed, n = stuff(bits)
    assert len(stuffed) == len(bits) + n
    assert destuff(stuffed) == bits
    no_tail, m = stuff(bits, after_last=False)
    assert no_tail == (stuffed[:-1] if stuffed != bits and len(stuffed) > len(no_tail) else stuffed)
    assert m == n - (len(stuffed) - len(no_tail))
    assert longest_run(stuffed or "0") <= 5


# --- python-can messages and arbitration --------------------------------------------------------------------
def test_frame_bits_of_python_can_messages() -> None:
    data = bytes.fromhex(CLASSIC[0][1])
    assert frame_bits(can.Message(arbitration_id=0x110, data=data, is_extended_id=False)).total == 125
    fd = can.Message(arbitration_id=0x110, data=data, is_extended_id=False, is_fd=True, bitrate_switch=True)
    assert frame_bits(fd).total == 139
    remote = frame_bits(can.Message(arbitration_id=0x110, is_extended_id=False, is_remote_frame=True, dlc=8))
    assert remote.remote and remote.data == b"" and remote.dlc == 8 and remote.unstuffed == 47


def test_lower_id_wins_arbitration() -> None:
    cmd, pos = classic_frame(codec.ID_CURRENT_COMMAND, bytes(8)), classic_frame(codec.ID_POSITION_SAMPLE, bytes(8))
    assert arbitration_winner(pos, cmd) is cmd and arbitration_winner(cmd, pos) is cmd
    run = classic_frame(codec.ID_RUN_CONTROL, bytes(8))
    assert arbitration_winner(cmd, run) is run
    std, ext = classic_frame(0x100, bytes(8)), classic_frame(0x100 << 18, bytes(8), extended=True)
    assert arbitration_winner(ext, std) is std          # SRR recessive loses to RTR dominant
    remote = classic_frame(0x100, b"", remote=True, dlc=8)
    assert arbitration_winner(remote, std) is std       # a data frame beats a remote one
    with pytest.raises(ValueError, match="same arbitration"):
        arbitration_winner(std, classic_frame(0x100, b"\x01"))


# --- the wire spec ------------------------------------------------------------------------------------------
def test_parse_wire_builds_python_can_timings() -> None:
    w = parse_wire("can:1000000")
    assert isinstance(w.timing, can.BitTiming) and w.nominal_bitrate == 1e6 and not w.fd and not w.brs
    fd = parse_wire("canfd:1000000:8000000")
    assert isinstance(fd.timing, can.BitTimingFd) and (fd.nominal_bitrate, fd.data_bitrate) == (1e6, 8e6)
    assert fd.brs and fd.spec == "canfd:1000000:8000000"
    assert not parse_wire("canfd:500000:500000").brs
    assert parse_wire("can:500000", f_clock=16_000_000).timing.f_clock == 16_000_000
    assert wire.wire_from_timing(fd.timing).data_bitrate == 8e6


@pytest.mark.parametrize("text, what", [
    ("can", "expected can:BITRATE"), ("can:1M", "not a positive whole number"), ("can:0", "not a positive"),
    ("can:2000000", "above 1000000"), ("canfd:1000000:500000", "below the arbitration"),
    ("canfd:1000000", "expected can:BITRATE"), ("lin:19200", "expected can:BITRATE"),
    ("can:1000000:2", "expected can:BITRATE"),
])
def test_parse_wire_refuses_with_one_line(text, what) -> None:
    with pytest.raises(UserError, match=what) as err:
        parse_wire(text)
    assert "\n" not in str(err.value) and repr(text) in str(err.value)


def test_parse_wire_refuses_rates_no_clock_can_make() -> None:
    with pytest.raises(UserError, match="no bit timing"):
        parse_wire("can:1000000", f_clock=7_000_000)


def test_a_rate_off_the_clock_is_modelled_at_the_timing_s_rate_and_said() -> None:
    w = parse_wire("can:999999")
    assert w.nominal_bitrate == 1e6 and "asked for 999999 bit/s" in w.describe()


def test_fd_pads_payloads_and_classic_refuses_long_ones() -> None:
    fd = parse_wire("canfd:1000000:8000000")
    assert len(fd.frame(0x110, bytes(10)).data) == 12
    assert fd.worst_bits(10) == worst_bits(12, fd=True)
    with pytest.raises(ValueError, match="use CAN FD"):
        parse_wire("can:1000000").worst_bits(10)


# --- the servo exchange -----------------------------------------------------------------------------------------
def test_two_classic_frames_do_not_fit_19_9_khz() -> None:
    doc = wire.servo_bus_load(parse_wire("can:1000000"), 19900.0, samples=200)
    ex = doc["exchange"]
    w = ex["worst"]
    assert ex["arbitration"]["winner"] == "CurrentCommand" and ex["arbitration"]["loser"] == "PositionSample"
    assert (w["exchange_us"], w["wait_us"], w["budget_us"]) == pytest.approx((270.0, 135.0, 405.0))
    assert not w["fits"] and not w["fits_without_wait"] and not ex["max"]["fits"]
    assert w["servo_load_pct"] == pytest.approx(100 * 19900 * 270e-6)
    assert w["max_rate_hz"] == pytest.approx(1e6 / 405)
    pos = next(f for f in doc["frames"] if f["name"] == "PositionSample")
    assert pos["bits"]["unstuffed"] == 111 and pos["bits"]["worst"] == 135
    assert 111 <= pos["bits"]["min"] <= pos["bits"]["max"] <= 135
    first = classic_frame(codec.ID_POSITION_SAMPLE, codec.ServoCodec().encode_position_sample(0, 0.0, codec.PS_REALTIME))
    assert pos["bits"]["min"] <= first.total <= pos["bits"]["max"]


def test_the_exchange_fits_when_the_period_allows() -> None:
    ex = wire.servo_bus_load(parse_wire("can:1000000"), 2000.0, samples=50)["exchange"]
    assert ex["worst"]["fits"] and ex["worst"]["budget_us"] == pytest.approx(405.0)


def test_can_fd_at_1_and_8_mbit_does_not_fit_19_9_khz_either() -> None:
    ex = wire.servo_bus_load(parse_wire("canfd:1000000:8000000"), 19900.0, samples=200)["exchange"]
    nominal, data = wire.worst_split(8)
    one = nominal / 1e6 + data / 8e6
    assert ex["worst"]["exchange_us"] == pytest.approx(2e6 * one)
    assert not ex["worst"]["fits"] and ex["worst"]["budget_us"] > 50.25
    assert ex["worst"]["exchange_us"] < 270.0 / 2   # but far shorter than classic's


def test_worst_time_bounds_every_modelled_frame() -> None:
    for spec in ("can:500000", "canfd:1000000:8000000", "canfd:500000:2000000"):
        doc = wire.servo_bus_load(parse_wire(spec), 10000.0, samples=300)
        for f in doc["frames"]:
            assert f["time_us"]["min"] <= f["time_us"]["max"] <= f["time_us"]["worst"], (spec, f)
            assert f["bits"]["max"] <= f["bits"]["worst"]


def test_the_model_follows_the_codec_s_frame_length() -> None:
    """A layout that grows past 8 bytes (e.g. an E2E CRC and counter) is padded on CAN FD and
    refused on classic CAN, by name."""
    longer = [wire.MessageType("PositionSample", codec.ID_POSITION_SAMPLE, lambda k: bytes(10), True),
              wire.MessageType("CurrentCommand", codec.ID_CURRENT_COMMAND, lambda k: bytes([k & 0xFF]) * 10, True)]
    doc = wire.servo_bus_load(parse_wire("canfd:1000000:8000000"), 10000.0, samples=20, messages=longer)
    assert [(f["bytes"], f["wire_bytes"]) for f in doc["frames"]] == [(10, 12), (10, 12)]
    with pytest.raises(UserError, match="PositionSample.*use CAN FD"):
        wire.servo_bus_load(parse_wire("can:1000000"), 10000.0, samples=20, messages=longer)


# --- the command ---------------------------------------------------------------------------------------------------
def test_busload_command_says_it_does_not_fit(capsys) -> None:
    assert main(["busload", "--rate", "19900", "--wire", "can:1000000", "--samples", "100"]) == EXIT_VERDICT
    out = capsys.readouterr().out
    assert "DOES NOT FIT" in out and "405.0 us" in out and "PositionSample" in out and "0x110" in out


def test_busload_json_and_exit_0_when_it_fits(capsys) -> None:
    assert main(["busload", "--rate", "1000", "--wire", "canfd:1000000:8000000", "--samples", "50", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["fits"] is True and doc["verdict"].startswith("FITS")
    assert doc["wire"]["kind"] == "canfd" and doc["wire"]["bit_timing"]["f_clock"] == 80_000_000
    assert {f["name"] for f in doc["frames"]} == {"PositionSample", "CurrentCommand", "Heartbeat_plant",
                                                   "Heartbeat_controller", "RunControl"}
    assert set(doc["exchange"]) >= {"rate_hz", "period_us", "arbitration", "max", "worst", "mean", "blocking"}


def test_busload_bad_wire_is_a_user_error(capsys) -> None:
    assert main(["busload", "--rate", "19900", "--wire", "can:fast"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "wire 'can:fast'" in err
