"""The codec's compiled layouts (dbc.codec.Layout) against cantools itself: encoding random
physical values over every signal's range (and at the quantisation boundaries, where rounding
decides), decoding random payloads, on the packaged DBC and on a test database with what the
packaged one lacks (Motorola, signed and negative-scale signals, an integer conversion, a
float signal that keeps cantools' path); and the frame errors. Derandomized hypothesis."""

from __future__ import annotations

import math
import random

import cantools
import pytest
from cantools.autosar.end_to_end import compute_profile2_crc
from hypothesis import HealthCheck, given, settings, strategies as st

import dbc
from dbc.codec import BadChecksum, BadLength, Codec, FrameError, Layout, UnknownFrame

from support import CODEC

PROPERTY = settings(derandomize=True, deadline=None, max_examples=200,
                    suppress_health_check=[HealthCheck.too_slow])

#: What the packaged DBC lacks: Motorola signals (one across a byte boundary), signed, a
#: negative scale, an integer conversion (cantools' LinearIntegerConversion), choices, a float
#: signal and a multiplexed message (those two keep cantools' encode and decode).
TEST_DBC = '''VERSION ""

NS_ :

BS_:

BU_: A B

BO_ 256 T_MOTO: 8 A
 SG_ MOT_CRC : 0|8@1+ (1,0) [0|255] "" B
 SG_ MOT_Counter : 8|4@1+ (1,0) [0|15] "" B
 SG_ Flag : 12|1@1+ (1,0) [0|1] "" B
 SG_ Big12 : 23|12@0+ (0.5,-100) [-100|1947.5] "" B
 SG_ Low3 : 24|3@1- (1,0) [-4|3] "" B
 SG_ BigSigned : 39|16@0- (0.01,0) [-327.68|327.67] "" B
 SG_ IntScale : 48|8@1+ (2,10) [10|520] "" B
 SG_ NegScale : 56|8@1- (-0.25,1) [-30.75|33] "" B

BO_ 257 T_FLOAT: 8 A
 SG_ FLT_CRC : 0|8@1+ (1,0) [0|255] "" B
 SG_ FLT_Counter : 8|4@1+ (1,0) [0|15] "" B
 SG_ FloatSig : 32|32@1- (1,0) [-1000|1000] "" B

BO_ 258 T_MUX: 4 A
 SG_ MUX_CRC : 0|8@1+ (1,0) [0|255] "" B
 SG_ MUX_Counter : 8|4@1+ (1,0) [0|15] "" B
 SG_ Sel M : 12|2@1+ (1,0) [0|3] "" B
 SG_ M0 m0 : 16|16@1+ (0.1,0) [0|6553.5] "" B
 SG_ M1 m1 : 16|16@1- (1,0) [-32768|32767] "" B

BA_DEF_ BO_  "E2EDataID" INT 0 255;
BA_DEF_DEF_  "E2EDataID" 0;
BA_ "E2EDataID" BO_ 256 7;
BA_ "E2EDataID" BO_ 257 9;
BA_ "E2EDataID" BO_ 258 11;
VAL_ 256 Flag 0 "Off" 1 "On" ;
SIG_VALTYPE_ 257 FloatSig : 1;
'''

TEST_DB = cantools.database.load_string(TEST_DBC, database_format="dbc", strict=True)
TEST_CODEC = Codec(TEST_DB)

#: (codec, message name) of every message the tests encode and decode
CASES = [(CODEC, spec.name) for spec in CODEC.specs] + [(TEST_CODEC, "T_MOTO"), (TEST_CODEC, "T_FLOAT")]


def physical_values(spec):
    """Values for the data signals of ``spec``: anywhere in the DBC range, the range's ends, and
    the midpoints between two raw steps (with their neighbouring floats), where cantools' round
    half to even decides."""
    fields = {}
    for name, lo, hi in spec.ranges:
        sig = spec.message.get_signal_by_name(name)
        scale = float(sig.scale)
        if sig.conversion.is_float:
            fields[name] = st.floats(lo, hi, allow_nan=False)
            continue
        steps = round((hi - lo) / abs(scale))
        half = st.integers(0, steps - 1).map(lambda k, lo=lo, s=abs(scale): lo + (k + 0.5) * s)
        near = st.tuples(half, st.sampled_from((-math.inf, 0.0, math.inf))).map(
            lambda t: math.nextafter(t[0], t[1]) if t[1] else t[0])
        fields[name] = st.one_of(st.floats(lo, hi, allow_nan=False), st.sampled_from((lo, hi)),
                                 near.filter(lambda x, lo=lo, hi=hi: lo <= x <= hi),
                                 st.integers(math.ceil(lo), math.floor(hi)))
    return st.fixed_dictionaries(fields)


def cantools_frame(spec, values, counter):
    """The frame as cantools encodes it (CRC byte 0, counter, SecOC fields 0), then cantools'
    own E2E profile 2 CRC."""
    full = dict(values)
    full[spec.counter_signal] = counter
    full[spec.crc_signal] = 0
    for name in spec.security_signals:
        full[name] = 0
    data = bytearray(spec.message.encode(full, scaling=True, strict=False))
    data[0] = compute_profile2_crc(data, spec.data_id)
    return bytes(data)


def typed(values):
    return {name: (type(v), v) for name, v in values.items()}


def test_the_cyclic_frames_and_the_test_messages_have_compiled_layouts():
    for name in dbc.REQUIRED_MESSAGES:
        assert CODEC.spec(name).layout is not None, name
    assert TEST_CODEC.spec("T_MOTO").layout is not None
    assert TEST_CODEC.spec("T_MOTO").layout.big_endian
    assert TEST_CODEC.spec("T_FLOAT").layout is None            # cantools' path
    assert TEST_CODEC.spec("T_MUX").layout is None


@pytest.mark.parametrize("codec, name", CASES, ids=[n for _, n in CASES])
@PROPERTY
@given(data=st.data())
def test_encode_equals_cantools(codec, name, data):
    spec = codec.spec(name)
    values = data.draw(physical_values(spec))
    counter = data.draw(st.integers(0, 15))
    assert codec.encode(name, values, counter) == cantools_frame(spec, values, counter)


@pytest.mark.parametrize("codec, name", CASES, ids=[n for _, n in CASES])
@PROPERTY
@given(data=st.data())
def test_decode_equals_cantools(codec, name, data):
    spec = codec.spec(name)
    payload = bytearray(data.draw(st.binary(min_size=spec.length, max_size=spec.length)))
    payload[0] = compute_profile2_crc(payload, spec.data_id)
    if spec.layout is None and name == "T_FLOAT":
        ieee = int.from_bytes(payload[4:8], "little")
        if (ieee >> 23) & 0xFF == 0xFF:               # NaN and infinities: not equal to themselves
            return
    got_spec, got = codec.decode(spec.frame_id, bytes(payload))
    assert got_spec is spec
    want = spec.message.decode(bytes(payload), decode_choices=False, scaling=True)
    assert typed(got) == typed(want)
    assert list(got) == list(want)                     # the message's signal order
    _, from_bytearray = codec.decode(spec.frame_id, payload)
    assert typed(from_bytearray) == typed(want)


def test_hand_example_motorola_and_signed_signals():
    """Bits worked out by hand from the DBC's definitions, independently of both codecs."""
    spec = TEST_CODEC.spec("T_MOTO")
    values = {"Flag": 1, "Big12": 1947.5, "Low3": -1, "BigSigned": -0.02, "IntScale": 12, "NegScale": -30.75}
    data = TEST_CODEC.encode("T_MOTO", values, 5)
    # Flag bit 12; counter 5 in bits 8..11 -> byte 1 = 0x15
    # Big12 raw (1947.5 + 100) / 0.5 = 4095: MSB at byte 2 bit 7 -> byte 2 = 0xFF, byte 3 high nibble 0xF
    # Low3 raw -1 -> 0b111 in bits 24..26 -> byte 3 low bits 0x7
    # BigSigned raw -2 -> 0xFFFE, big-endian in bytes 4, 5
    # IntScale raw (12 - 10) / 2 = 1; NegScale raw (-30.75 - 1) / -0.25 = 127 = 0x7F
    assert data[1:] == bytes([0x15, 0xFF, 0xF7, 0xFF, 0xFE, 0x01, 0x7F])
    assert data[0] == compute_profile2_crc(data, spec.data_id)
    _, back = TEST_CODEC.decode(spec.frame_id, data)
    assert back["Big12"] == 1947.5 and back["Low3"] == -1 and back["BigSigned"] == pytest.approx(-0.02)
    assert back["IntScale"] == 12 and back["NegScale"] == -30.75 and back["MOT_Counter"] == 5


@pytest.mark.parametrize("name", [s.name for s in CODEC.specs])
def test_out_of_range_and_missing_values_are_refused(name):
    spec = CODEC.spec(name)
    for sig, lo, hi in spec.ranges:
        ok = {s: lo_ for s, lo_, _ in spec.ranges}
        for bad in (math.nextafter(lo, -math.inf), math.nextafter(hi, math.inf), math.nan, math.inf, -math.inf):
            with pytest.raises(FrameError, match=sig):
                CODEC.encode(name, {**ok, sig: bad}, 0)
        missing = dict(ok)
        del missing[sig]
        with pytest.raises(KeyError):
            CODEC.encode(name, missing, 0)


@pytest.mark.parametrize("codec, name", CASES, ids=[n for _, n in CASES])
@PROPERTY
@given(data=st.data())
def test_wrong_length_and_wrong_crc_are_rejected(codec, name, data):
    spec = codec.spec(name)
    n = data.draw(st.integers(0, 8).filter(lambda n: n != spec.length))
    with pytest.raises(BadLength):
        codec.decode(spec.frame_id, bytes(data.draw(st.binary(min_size=n, max_size=n))))
    payload = bytearray(data.draw(st.binary(min_size=spec.length, max_size=spec.length)))
    payload[0] = compute_profile2_crc(payload, spec.data_id) ^ data.draw(st.integers(1, 255))
    with pytest.raises(BadChecksum):
        codec.decode(spec.frame_id, bytes(payload))


def test_unknown_id_is_rejected():
    with pytest.raises(UnknownFrame):
        CODEC.decode(0x555, bytes(8))


def test_a_range_wider_than_the_bits_is_refused_at_load():
    text = TEST_DBC.replace("IntScale : 48|8@1+ (2,10) [10|520]", "IntScale : 48|8@1+ (2,10) [10|522]")
    db = cantools.database.load_string(text, database_format="dbc", strict=True)
    with pytest.raises(ValueError, match="IntScale"):
        Layout.of(db.get_message_by_name("T_MOTO"))


def test_a_dbc_whose_layout_the_codec_refuses_is_a_one_line_load_error(tmp_path):
    path = tmp_path / "wide.dbc"
    path.write_text(dbc.DBC_PATH.read_text().replace(
        "SupplyVoltage_V : 12|12@1+ (0.01,0) [0|40.95]", "SupplyVoltage_V : 12|12@1+ (0.01,0) [0|50]"))
    with pytest.raises(dbc.DbcError, match="SupplyVoltage_V") as info:
        dbc.load(path)
    assert "\n" not in str(info.value)


def test_the_e2e_crc_is_crc_8_autosar_by_two_independent_crc_libraries():
    """E2E profile 2's CRC is AUTOSAR's Crc_CalculateCRC8H2F (polynomial 0x2F, initial value
    and final XOR 0xFF: the catalogue's CRC-8/AUTOSAR, check value 0xDF), over bytes 1..n-1
    and then the DataID. crccheck and fastcrc compute it here for encoded frames of every E2E
    message; SAE J1850's CRC-8 (polynomial 0x1D) is another CRC, which the DBC's comment
    named: it gives other bytes for the same frames."""
    from crccheck.crc import Crc8Autosar, Crc8SaeJ1850
    import fastcrc

    assert Crc8Autosar.calc(b"123456789") == 0xDF == fastcrc.crc8.autosar(b"123456789")
    rnd = random.Random(5)
    differs = 0
    for spec in CODEC.specs:
        for _ in range(50):
            values = {name: rnd.uniform(lo, hi) for name, lo, hi in spec.ranges}
            data = CODEC.encode(spec.name, values, counter=rnd.randrange(16))
            covered = data[1:] + bytes((spec.data_id,))
            assert data[0] == Crc8Autosar.calc(covered) == fastcrc.crc8.autosar(covered)
            differs += data[0] != Crc8SaeJ1850.calc(covered)
    assert differs > 0
    text = dbc.DBC_PATH.read_text(encoding="utf-8")
    assert "SAE-J1850" not in text and "CRC-8/AUTOSAR" in text
