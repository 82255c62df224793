"""The bus contract: every message round-trips strictly, E2E counter and CRC, bus load."""

import random
import re
import shutil
import subprocess
import sys

import crccheck.crc
from cantools.autosar.end_to_end import compute_profile2_crc
import pytest

import dbc
from dbc import busload
from dbc.codec import AliveCounter, BadChecksum, BadLength, Codec, UnknownFrame


@pytest.fixture(scope="module")
def db():
    return dbc.load()


@pytest.fixture(scope="module")
def codec(db):
    return Codec(db)


def crc8_autosar_bitwise(data: bytes) -> int:
    """CRC-8/AUTOSAR (poly 0x2F, init 0xFF, no reflection, xorout 0xFF), bit by bit."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x2F) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def test_reference_crc_matches_catalogue_check_value():
    # the CRC catalogue's check value of CRC-8/AUTOSAR for "123456789"
    assert crc8_autosar_bitwise(b"123456789") == 0xDF


def random_values(message, rnd):
    values = {}
    for sig in message.signals:
        if sig.name.endswith(("_CRC", "_Counter", "_FV", "_MAC")):
            continue
        lo, hi = sig.minimum, sig.maximum
        raw = rnd.uniform(lo, hi)
        values[sig.name] = round((raw - sig.offset) / sig.scale) * sig.scale + sig.offset
        values[sig.name] = min(hi, max(lo, values[sig.name]))
    return values


def test_every_message_round_trips_strictly_with_counter_and_crc(db, codec):
    rnd = random.Random(1)
    for message in db.messages:
        if message.name.startswith("ETC_SECOC_"):           # the sync messages carry no E2E
            with pytest.raises(UnknownFrame):
                codec.decode(message.frame_id, bytes(message.length))
            with pytest.raises(KeyError):
                codec.spec(message.name)
            continue
        spec = codec.spec(message.name)
        for counter in range(16):
            values = random_values(message, rnd)
            data = codec.encode(message.name, values, counter)
            assert len(data) == message.length
            # cantools itself, strict, decodes what the codec encoded
            decoded = db.decode_message(message.frame_id, data, decode_choices=False)
            assert decoded[spec.counter_signal] == counter
            for name, value in values.items():
                assert decoded[name] == pytest.approx(value, abs=message.get_signal_by_name(name).scale / 2)
            # the CRC is AUTOSAR profile 2: CRC8 over bytes 1..n-1 and the DataID
            assert data[0] == crc8_autosar_bitwise(data[1:] + bytes([spec.data_id]))
            assert data[0] == compute_profile2_crc(data, spec.data_id)      # cantools' helper
            _, back = codec.decode(message.frame_id, data)
            assert back[spec.counter_signal] == counter


def test_strict_encoding_rejects_out_of_range_and_missing_signals(codec):
    with pytest.raises(dbc.FrameError, match="DutyCycle_pct"):
        codec.encode(dbc.MOTOR_CMD, {"MotorEnable": 1, "DutyCycle_pct": 150.0, "CMD_Step": 0}, 0)
    with pytest.raises(dbc.FrameError, match="TrueAngle_deg"):
        codec.encode(dbc.TRUTH, {"TrueAngle_deg": -25.0, "TrueVelocity_degps": 0.0}, 0)
    with pytest.raises(KeyError):
        codec.encode(dbc.MOTOR_CMD, {"MotorEnable": 1, "CMD_Step": 0}, 0)


def test_every_single_bit_error_is_detected(codec):
    data = codec.encode(dbc.TPS, {"TPS1_Voltage": 1.5, "TPS2_Voltage": 3.5}, 7)
    for bit in range(8 * len(data)):
        bad = bytearray(data)
        bad[bit // 8] ^= 1 << (bit % 8)
        with pytest.raises(BadChecksum):
            codec.decode(0xB0, bytes(bad))


def test_wrong_length_and_unknown_id_are_rejected(codec):
    data = codec.encode(dbc.TPS, {"TPS1_Voltage": 1.5, "TPS2_Voltage": 3.5}, 0)
    with pytest.raises(BadLength):
        codec.decode(0xB0, data[:-1])
    with pytest.raises(BadLength):
        codec.decode(0xB0, data + b"\x00")
    with pytest.raises(UnknownFrame):
        codec.decode(0x555, data)


def test_alive_counter_states():
    ac = AliveCounter(max_delta=2)
    seq = [15, 0, 0, 2, 3, 9]
    assert [ac.check(c) for c in seq] == ["INITIAL", "OK", "REPEATED", "OK_SOME_LOST", "OK", "WRONG_SEQUENCE"]


def test_contract_cycle_times_counters_and_bitrate(db):
    assert dbc.bitrate(db) == 1_000_000
    for message in db.messages:
        names = [s.name for s in message.signals]
        if message.name.startswith("ETC_SECOC_"):            # event-driven sync, MAC-protected
            assert not message.cycle_time and not any(n.endswith(("_Counter", "_CRC")) for n in names)
            assert [n.split("_", 1)[1] for n in names] == ["Kind", "Stream", "Value", "MAC"]
            continue
        assert message.cycle_time, message.name
        assert sum(n.endswith("_Counter") for n in names) == 1
        assert sum(n.endswith("_CRC") for n in names) == 1
    truth = db.get_message_by_name(dbc.TRUTH)
    status = db.get_message_by_name(dbc.STATUS)
    assert "TRUTH" in truth.name and "STATUS" in status.name
    assert [s.name for s in truth.signals if "Angle" in s.name] == ["TrueAngle_deg"]
    assert [s.name for s in status.signals if "Target" in s.name] == ["TargetAngle_deg"]


def test_cantools_dump_works():
    exe = shutil.which("cantools") or None
    cmd = [exe] if exe else [sys.executable, "-m", "cantools"]
    out = subprocess.run(cmd + ["dump", str(dbc.DBC_PATH)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "ETC_ECU_STATUS" in out.stdout


def test_loader_errors_are_one_line(tmp_path):
    with pytest.raises(dbc.DbcError, match="not found"):
        dbc.load(tmp_path / "none.dbc")
    bad = tmp_path / "bad.dbc"
    bad.write_text('VERSION ""\nBO_ x\n')
    with pytest.raises(dbc.DbcError, match="malformed") as err:
        dbc.load(bad)
    assert "\n" not in str(err.value)
    overlap = tmp_path / "overlap.dbc"
    overlap.write_text(dbc.DBC_PATH.read_text().replace("SG_ TPS2_Voltage : 24|12", "SG_ TPS2_Voltage : 20|12"))
    with pytest.raises(dbc.DbcError, match="overlapping"):  # strict mode catches overlapping signals
        dbc.load(overlap)
    partial = tmp_path / "partial.dbc"
    text = dbc.DBC_PATH.read_text()
    partial.write_text(text.replace("BO_ 1008 ETC_PLANT_TRUTH", "BO_ 1008 SOMETHING_ELSE"))
    with pytest.raises(dbc.DbcError, match="lacks"):
        dbc.load(partial)
    renamed = tmp_path / "renamed.dbc"                     # a signal the ECU reads, renamed
    renamed.write_text(text.replace("TPS1_Voltage", "TPS1_Volt"))
    with pytest.raises(dbc.DbcError, match=r"lacks signal\(s\): ETC_TPS.TPS1_Voltage$"):
        dbc.load(renamed)
    moved = tmp_path / "moved.dbc"                         # another ID is the user's to choose
    moved.write_text(text.replace("BO_ 1008 ETC_PLANT_TRUTH", "BO_ 1009 ETC_PLANT_TRUTH")
                     .replace("BO_TX_BU_ 1008 ", "BO_TX_BU_ 1009 ").replace(" 1008 ", " 1009 "))
    assert dbc.load(moved).get_message_by_name(dbc.TRUTH).frame_id == 1009


def test_loader_refuses_a_dbc_whose_secoc_the_nodes_cannot_run(tmp_path):
    """The SecOC part of the contract: before, each of these loaded and the nodes then died with
    a traceback (no sync message: KeyError; a 16-bit MAC: the plant's ValueError; a 32-bit sync
    Value: the ECU's loop, cantools' EncodeError on its first request), or ran a secured
    message unauthenticated (no SecOCDataID)."""
    text = dbc.DBC_PATH.read_text()
    sync_ecu = text[text.index("BO_ 992 ETC_SECOC_ECU"):text.index("BO_ 1000 ETC_SECOC_PLANT")]
    for name, edited, needle in (
            ("nosync", text.replace(sync_ecu, ""), "lacks message(s): ETC_SECOC_ECU"),
            ("sync32", text.replace("SYE_Value : 4|36@1+ (1,0) [0|68719476735]", "SYE_Value : 4|32@1+ (1,0) [0|4294967295]"),
             "ETC_SECOC_ECU is not laid out as in etc.dbc"),
            ("syncid", text.replace('BA_ "SecOCDataID" BO_ 1000 17;\n', ""), "ETC_SECOC_PLANT is not laid out as in etc.dbc"),
            ("mac16", text.replace("TPS_MAC : 40|24@1+ (1,0) [0|16777215]", "TPS_MAC : 40|16@1+ (1,0) [0|65535]"),
             "ETC_TPS: the MAC must be whole bytes, at least 24 bits, Intel byte order (TPS_MAC is 16 bits from bit 40)"),
            ("unsecured", text.replace('BA_ "SecOCDataID" BO_ 176 2;\n', ""), "ETC_TPS not secured (no SecOCDataID")):
        path = tmp_path / f"{name}.dbc"
        path.write_text(edited)
        assert edited != text, name
        with pytest.raises(dbc.DbcError, match=re.escape(needle)) as err:
            dbc.load(path)
        assert "\n" not in str(err.value)
    (tmp_path / "copy.dbc").write_text(text)
    dbc.load(tmp_path / "copy.dbc")                        # the shipped file elsewhere: fine


def test_the_command_says_its_step_in_cmd_step_and_only_a_4_bit_step_loads(tmp_path, codec):
    """ETC_MOTOR_CMD's alive counter counts its frames, so the step it answers, by which the
    plant and the log reader pair it with its ETC_TPS frame, is its 4-bit CMD_Step; the other
    messages' step is their alive counter."""
    assert {s.name: s.step_signal for s in codec.specs} == {
        dbc.MOTOR_CMD: "CMD_Step", dbc.TPS: "TPS_Counter", dbc.PEDAL: "APP_Counter",
        dbc.SUPPLY: "SUP_Counter", dbc.STATUS: "STS_Counter", dbc.TRUTH: "TRU_Counter"}
    data = codec.encode(dbc.MOTOR_CMD, {"MotorEnable": 1, "DutyCycle_pct": -12.34, "CMD_Step": 9}, 4)
    assert data[1] == 0x94                               # byte 1: step in the high nibble, counter low
    text = dbc.DBC_PATH.read_text()
    two = ('BO_ 1008 ETC_PLANT_TRUTH: 8 PLANT\n SG_ TRU_A_Step : 32|4@1+ (1,0) [0|15] "" BENCH\n'
           ' SG_ TRU_B_Step : 36|4@1+ (1,0) [0|15] "" BENCH\n')
    for name, edited, message in (
            ("step3", text.replace("CMD_Step : 12|4@1+ (1,0) [0|15]", "CMD_Step : 12|3@1+ (1,0) [0|7]"), dbc.MOTOR_CMD),
            ("two", text.replace("BO_ 1008 ETC_PLANT_TRUTH: 4 PLANT\n", two), dbc.TRUTH)):
        path = tmp_path / f"{name}.dbc"
        path.write_text(edited)
        assert edited != text, name
        with pytest.raises(dbc.DbcError, match=re.escape(f"{message}: at most one *_Step signal, 4 bits")):
            dbc.load(path)
    one = tmp_path / "one.dbc"                           # a step of its own on another message: fine
    one.write_text(text.replace("BO_ 1008 ETC_PLANT_TRUTH: 4 PLANT\n", two.replace(' SG_ TRU_B_Step : 36|4@1+ (1,0) [0|15] "" BENCH\n', "")))
    assert dbc.Codec(dbc.load(one)).spec(dbc.TRUTH).step_signal == "TRU_A_Step"


def test_loader_refuses_two_messages_on_one_id(tmp_path):
    # cantools only warns and keeps the last: the DBC loaded, and the nodes decoded ETC_ECU_STATUS
    # frames as ETC_PLANT_TRUTH (or, for the secured ones, said a message was not secured)
    text = dbc.DBC_PATH.read_text()
    path = tmp_path / "same-id.dbc"
    path.write_text(text.replace("BO_ 1008 ETC_PLANT_TRUTH", "BO_ 416 ETC_PLANT_TRUTH")
                    .replace("BO_TX_BU_ 1008 ", "BO_TX_BU_ 416 ").replace(" BO_ 1008 ", " BO_ 416 "))
    with pytest.raises(dbc.DbcError, match=re.escape(f"DBC file {path}: ETC_ECU_STATUS and ETC_PLANT_TRUTH "
                                                     "have the same ID 0x1A0")):
        dbc.load(path)
    # and that error is all a node says: not cantools' own "Overwriting message ..." line before it
    for node in ("plant", "ecu"):
        proc = subprocess.run([sys.executable, "-m", node, "--dbc", str(path)], capture_output=True, text=True,
                              timeout=60)
        assert proc.returncode == 1
        assert proc.stderr.splitlines() == [f"{node}: error: DBC file {path}: ETC_ECU_STATUS and ETC_PLANT_TRUTH "
                                            "have the same ID 0x1A0"], proc.stderr


def test_loader_refuses_two_messages_of_one_name_and_leaves_cantools_logging_as_it_was(tmp_path, caplog):
    # a second ETC_ECU_STATUS (on ETC_PLANT_TRUTH's ID): cantools keeps the last of the name
    path = tmp_path / "same-name.dbc"
    path.write_text(dbc.DBC_PATH.read_text().replace("BO_ 1008 ETC_PLANT_TRUTH", "BO_ 1008 ETC_ECU_STATUS"))
    proc = subprocess.run([sys.executable, "-m", "plant", "--dbc", str(path)], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 1
    assert proc.stderr.splitlines() == [f"plant: error: DBC file {path}: two messages named ETC_ECU_STATUS"]
    # the silence is the loader's alone: cantools itself still warns, after a load here
    import cantools

    with pytest.raises(dbc.DbcError):
        dbc.load(path)
    with caplog.at_level("WARNING", logger="cantools"):
        cantools.database.load_file(str(path), database_format="dbc", strict=True)
    assert [r.getMessage() for r in caplog.records] == [
        "Overwriting message 'ETC_ECU_STATUS' with 'ETC_ECU_STATUS' in the name to message dictionary."]


# -- bus load -----------------------------------------------------------------------------

def bits_msb(value, width):
    return [(value >> i) & 1 for i in range(width - 1, -1, -1)]


def test_crc15_matches_crccheck():
    # leading zero bits do not change a CRC with initial value 0, so pad to whole bytes
    rnd = random.Random(3)
    for _ in range(50):
        n = rnd.randrange(0, 9)
        data = bytes(rnd.randrange(256) for _ in range(n))
        ident = rnd.randrange(0x800)
        stream = busload.unstuffed_bits(ident, data)[:-15]
        pad = (-len(stream)) % 8
        bits = [0] * pad + stream
        as_bytes = bytes(int("".join(map(str, bits[i:i + 8])), 2) for i in range(0, len(bits), 8))
        assert busload.crc15(stream) == crccheck.crc.Crc15Can.calc(as_bytes)


def test_frame_bits_hand_examples():
    # all-dominant frame: 34 zero bits (SOF, ID 0, RTR, IDE, r0, DLC 0, CRC 0): a stuff bit after
    # every 5 equal bits -> 6, plus the 13-bit tail
    assert busload.frame_bits(0x000, b"") == 34 + 6 + 13
    # ID 0x7FF: 0 1111 1111 111 0 0 0 0000 ... the stuffing of the ones is counted by hand
    bits = busload.unstuffed_bits(0x7FF, b"")
    manual, run_bit, run = 0, None, 0
    for b in bits:
        run = run + 1 if b == run_bit else 1
        run_bit = b
        if run == 5:
            manual += 1
            run_bit, run = 1 - b, 1
    assert busload.frame_bits(0x7FF, b"") == len(bits) + manual + 13


def test_worst_case_bound_holds_and_is_tight_enough():
    rnd = random.Random(5)
    for dlc in range(9):
        worst = busload.worst_case_bits(dlc)
        seen = max(busload.frame_bits(rnd.randrange(0x800), bytes(rnd.choice((0, 0xFF, 0x0F, 0xF0, rnd.randrange(256)))
                                                                     for _ in range(dlc)))
                   for _ in range(300))
        assert seen <= worst
        assert busload.worst_case_bits(dlc) == 47 + 8 * dlc + (34 + 8 * dlc - 1) // 4


def test_schedule_load_within_the_budget(db):
    rows, rate = busload.schedule_load(db)
    total = sum(r.load_pct for r in rows)
    # by hand: sum over messages of worst-case bits / cycle time / bitrate
    hand = sum(busload.worst_case_bits(m.length) * 1000.0 / m.cycle_time for m in db.messages
               if m.cycle_time) / rate * 100
    assert total == pytest.approx(hand)
    assert total <= 60.0                     # the budget with SecOC (issue 15)


def test_secured_messages_fit_classic_frames_with_24_bit_macs(db):
    for name, fv_bits in ((dbc.MOTOR_CMD, 8), (dbc.TPS, 4), (dbc.PEDAL, 4)):
        m = db.get_message_by_name(name)
        assert m.length == 8 and m.dbc.attributes["SecOCDataID"].value in range(1, 8)
        fv = [s for s in m.signals if s.name.endswith("_FV")]
        mac = [s for s in m.signals if s.name.endswith("_MAC")]
        assert len(fv) == len(mac) == 1 and fv[0].length == fv_bits
        assert (mac[0].start, mac[0].length) == (40, 24)    # frame bytes 5, 6, 7
        ends = sorted((s.start, s.start + s.length) for s in m.signals)
        assert all(a[1] <= b[0] for a, b in zip(ends, ends[1:])) and ends[-1][1] <= 64   # no overlap


def test_busload_command_prints_the_table():
    out = subprocess.run([sys.executable, "-m", "bench", "busload"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "total" in out.stdout and "ETC_TPS" in out.stdout


class P02Check:
    """AUTOSAR E2E_P02Check (SWS E2E Library, R4.2.2) written out from the specification's
    rules, for the counter only (every frame here has a valid CRC: NewDataAvailable, no
    WRONGCRC), with MaxNoNewOrRepeatedData 15 (never reached) and SyncCounterInit 1: after a
    WRONGSEQUENCE the receiver takes the received counter as its LastValidCounter, as
    dbc.codec.AliveCounter does, and reports the next valid frames SYNC, which
    E2E_P02MapStatusToSM maps to E2E_P_OK (profile behaviour R4.2.2). MaxDeltaCounter goes up by
    one at every call (at most to 15) and back to MaxDeltaCounterInit on a valid frame."""

    def __init__(self, max_delta_init: int, sync_init: int = 1):
        self.init, self.sync_init = max_delta_init, sync_init
        self.wait_first, self.last, self.mdc, self.sync = True, 0, 0, 0

    def check(self, counter: int) -> str:
        if self.mdc < 15:
            self.mdc += 1
        if self.wait_first:
            self.wait_first, self.mdc, self.last = False, self.init, counter
            return "INITIAL"
        delta = (counter - self.last) % 16
        if delta == 0:
            return "REPEATED"
        if delta <= self.mdc:                  # 1: OK, 2..MaxDeltaCounter: OKSOMELOST
            self.mdc, self.last = self.init, counter
            if self.sync > 0:
                self.sync -= 1
                return "SYNC"
            return "OK" if delta == 1 else "OKSOMELOST"
        self.sync = self.sync_init
        if self.sync > 0:
            self.mdc, self.last = self.init, counter
        return "WRONGSEQUENCE"

    def wrong_crc(self) -> str:
        """A call whose data fails the CRC: MaxDeltaCounter goes up (every call's increment), and
        the check ends there, the state otherwise untouched."""
        if self.mdc < 15:
            self.mdc += 1
        return "WRONGCRC"


@pytest.mark.parametrize("max_delta", [1, 2, 3])
def test_alive_counter_agrees_with_e2e_p02check_state_for_state(max_delta):
    """AliveCounter(max_delta) against E2E_P02Check with MaxDeltaCounterInit = max_delta - 1
    (the first call after a valid frame allows MaxDeltaCounterInit + 1), over seeded random
    counter sequences rich in repeats, small gaps and jumps. Before, AliveCounter allowed a
    fixed max_delta: after a REPEATED frame E2E_P02Check allows one more (5, 5, 8 is OKSOMELOST
    with MaxDeltaCounterInit 1; AliveCounter(2) said WRONG_SEQUENCE)."""
    import random

    same = {"INITIAL": "INITIAL", "OK": "OK", "OKSOMELOST": "OK_SOME_LOST", "REPEATED": "REPEATED",
            "WRONGSEQUENCE": "WRONG_SEQUENCE"}
    rng = random.Random(20240 + max_delta)
    for _ in range(300):
        ref, ac = P02Check(max_delta - 1), AliveCounter(max_delta=max_delta)
        c = rng.randrange(16)
        for _ in range(60):
            if rng.random() < 0.15:            # a frame whose CRC fails (its counter unread)
                ref.wrong_crc(), ac.wrong_crc()
            else:
                want, got = ref.check(c), ac.check(c)
                if want == "SYNC":             # mapped to E2E_P_OK: new data, a valid frame
                    assert got in ("OK", "OK_SOME_LOST"), (want, got)
                else:
                    assert got == same[want], (want, got)
            c = (c + rng.choice([0, 0, 1, 1, 1, 1, 2, 3, 4, rng.randrange(16)])) % 16
    ac = AliveCounter(max_delta=2)
    assert [ac.check(c) for c in (5, 5, 8, 8, 8, 12)] == ["INITIAL", "REPEATED", "OK_SOME_LOST", "REPEATED",
                                                         "REPEATED", "OK_SOME_LOST"]
    # two frames with a wrong CRC between 5 and 8: E2E_P02Check's MaxDeltaCounter is 1 + 3 at 8
    ac = AliveCounter(max_delta=2)
    assert ac.check(5) == "INITIAL"
    ac.wrong_crc(), ac.wrong_crc()
    assert ac.check(8) == "OK_SOME_LOST" and ac.check(12) == "WRONG_SEQUENCE"
