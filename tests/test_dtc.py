"""DTC memory: debounce, healing and the UDS status byte against ISO 14229-1 Annex D.2.

The reference below is written from the standard's definitions of the eight status bits (and
the debounce the ECU documents), as plain bookkeeping of what happened: which qualified results
occurred in which operation cycle and since which clear. It shares no code with ecu.diagnostics.dtc; the
property test drives both with the same random histories and compares every status byte.
"""

from __future__ import annotations

import random

import pytest
from hypothesis import given, settings, strategies as st

from ecu.diagnostics.dtc import (CDTC, INITIAL_STATUS, PDTC, TF, TFSLC, TFTOC, TNCSLC, TNCTOC, WIR, DtcConfig,
                     DtcMemory, debounce, dtc_code, dtc_number)

N, M = 3, 2            # confirm after N consecutive failed checks, heal after M passed ones
AGING, WIR_OFF = 4, 2  # operation cycles


class IsoReference:
    """One DTC per ISO 14229-1 D.2, event by event.

    Definitions used (ISO 14229-1:2020, Table D.x, "DTC status bit definitions"):

    * testFailed (bit 0): the most recent (qualified) result of the test is "failed";
      0 after ClearDiagnosticInformation.
    * testFailedThisOperationCycle (bit 1): a failed result occurred in the current operation
      cycle (since it started or since the last clear).
    * pendingDTC (bit 2): a failed result occurred in the current or the last completed
      operation cycle; it goes to 0 when an operation cycle ends in which the test completed
      and did not fail (a cycle in which the test never completed leaves it as it was).
    * confirmedDTC (bit 3): the fault was confirmed (here at its first failed cycle) and has not
      aged out: it goes to 0 after AGING completed operation cycles without a failure, or by a
      clear.
    * testNotCompletedSinceLastClear (bit 4): no result since the last clear.
    * testFailedSinceLastClear (bit 5): a failed result since the last clear (also forgotten
      when the DTC ages out).
    * testNotCompletedThisOperationCycle (bit 6): no result in the current operation cycle.
    * warningIndicatorRequested (bit 7): the lamp is requested from the failure until WIR_OFF
      completed operation cycles without a failure, or a clear.

    Debounce (the ECU's documented rule): a result is "failed" after N consecutive failed
    checks and "passed" after M consecutive passed ones, counted within one operation cycle.
    """

    def __init__(self, lamp: bool = True):
        self.lamp = lamp
        self.clear()

    def clear(self):
        self.latest_failed = False
        self.result_since_clear = False
        self.failed_since_clear = False
        self.start_cycle_fresh()
        self.pending = False
        self.confirmed = False
        self.lamp_on = False
        self.good_cycles = 0              # completed cycles without failure since the last failure

    def start_cycle_fresh(self):
        self.result_this_cycle = False
        self.failed_this_cycle = False
        self.run = (None, 0)              # (kind of the current run of checks, its length)

    def check(self, failed: bool):
        kind, length = self.run
        length = length + 1 if kind == failed else 1
        self.run = (failed, length)
        if failed and length >= N:
            self.latest_failed = True
            self.result_since_clear = self.result_this_cycle = True
            self.failed_since_clear = self.failed_this_cycle = True
            self.pending = self.confirmed = True
            self.lamp_on = self.lamp_on or self.lamp
            self.good_cycles = 0
        elif not failed and length >= M:
            self.latest_failed = False
            self.result_since_clear = self.result_this_cycle = True

    def new_cycle(self):
        completed = self.result_this_cycle
        if self.failed_this_cycle:
            self.good_cycles = 0
        elif completed:
            self.pending = False
            self.good_cycles += 1
            if self.confirmed and self.good_cycles >= AGING:
                self.confirmed = False
                self.failed_since_clear = False
            if self.lamp_on and self.good_cycles >= WIR_OFF:
                self.lamp_on = False
        self.start_cycle_fresh()

    @property
    def status(self) -> int:
        return ((TF if self.latest_failed else 0) | (TFTOC if self.failed_this_cycle else 0)
                | (PDTC if self.pending else 0) | (CDTC if self.confirmed else 0)
                | (0 if self.result_since_clear else TNCSLC) | (TFSLC if self.failed_since_clear else 0)
                | (0 if self.result_this_cycle else TNCTOC) | (WIR if self.lamp_on else 0))


def memory(lamp=True) -> DtcMemory:
    return DtcMemory([DtcConfig("P2135", "correlation", N, M, warning_indicator=lamp)], AGING, WIR_OFF)


def test_never_tested_reads_0x50():
    assert memory().status("P2135") == 0x50 == INITIAL_STATUS == TNCSLC | TNCTOC


def test_debounce_confirms_after_n_consecutive_failures_only():
    m = memory()
    m.report("P2135", True)
    m.report("P2135", True)
    m.report("P2135", False)                 # the run is broken: start again
    m.report("P2135", True)
    m.report("P2135", True)
    assert not m.failed("P2135") and m.status("P2135") == 0x50
    m.report("P2135", True)                  # the third in a row
    assert m.status("P2135") == TF | TFTOC | PDTC | CDTC | TFSLC | WIR == 0xAF
    assert m.active_count() == 1


def test_debounce_counter_by_hand():
    # confirm 3, heal 2 (module docstring): up from max(c, 0), down from min(c, 0), held at the ends
    results = [True, True, False, True, True, True, True, False, False, False, True]
    want = [1, 2, -1, 1, 2, 3, 3, -1, -2, -2, 1]
    c, got = 0, []
    for failed in results:
        c = debounce(c, failed, 3, 2)
        got.append(c)
    assert got == want
    assert debounce(7, True, 3, 2) == 3 and debounce(-7, False, 3, 2) == -2   # a lowered count


def test_healing_after_m_passes_keeps_the_history_bits():
    m = memory()
    for _ in range(N):
        m.report("P2135", True)
    m.report("P2135", False)
    assert m.failed("P2135")                 # one pass is not enough
    m.report("P2135", False)
    assert m.status("P2135") == TFTOC | PDTC | CDTC | TFSLC | WIR
    assert m.active_count() == 0             # confirmed but no longer active


def failed_healed_next_cycle():
    """A memory whose P2135 confirmed and healed in one cycle, then a new operation cycle."""
    m = memory()
    for _ in range(N):
        m.report("P2135", True)
    for _ in range(M):
        m.report("P2135", False)
    m.start_operation_cycle()
    return m


def test_operation_cycles_pending_aging_and_lamp():
    m = failed_healed_next_cycle()
    assert m.status("P2135") == PDTC | CDTC | TFSLC | WIR | TNCTOC   # pending until a good cycle
    m.start_operation_cycle()                # a cycle without any result: nothing changes
    assert m.status("P2135") == PDTC | CDTC | TFSLC | WIR | TNCTOC
    for cycle in range(AGING):
        for _ in range(M):
            m.report("P2135", False)
        m.start_operation_cycle()
        s = m.status("P2135")
        assert not s & PDTC
        assert bool(s & WIR) == (cycle + 1 < WIR_OFF)
        assert bool(s & CDTC) == (cycle + 1 < AGING)
    assert m.status("P2135") == TNCTOC


def test_clear_one_or_all_and_refuse_unknown():
    m = DtcMemory([DtcConfig("P2135", "a", 1, 1), DtcConfig("U0107", "b", 1, 1)])
    m.report("P2135", True)
    m.report("U0107", True)
    assert m.clear(dtc_number("U0107"))
    assert m.status("U0107") == 0x50 and m.failed("P2135")
    assert not m.clear(0x123456)
    assert m.clear(0xFFFFFF)
    assert {m.status(c) for c in m.codes} == {0x50}


def test_persistence_round_trip():
    m = memory()
    for _ in range(N):
        m.report("P2135", True)
    image = m.to_dict()
    other = memory()
    other.load_dict(image)
    assert other.status("P2135") == m.status("P2135") and other.occurrences("P2135") == 1
    with pytest.raises(ValueError):
        other.load_dict({"format": 9})


@pytest.mark.parametrize("code, number", [("P2135", 0x213500), ("P0122", 0x012200), ("U0107", 0xC10700),
                                          ("C1234", 0x523400), ("B0001", 0x800100)])
def test_sae_dtc_numbers(code, number):
    # SAE J2012: system letter in the top two bits (P 00, C 01, B 10, U 11), then the digits
    assert dtc_number(code) == number and dtc_code(number) == code


@pytest.mark.parametrize("bad", ["P9000", "X0100", "P01", "P01G2"])
def test_malformed_codes_are_refused(bad):
    with pytest.raises(ValueError):
        dtc_number(bad)


EVENTS = st.lists(st.one_of(st.tuples(st.just("check"), st.booleans()),
                            st.just(("cycle", None)), st.just(("clear", None))), max_size=120)


@settings(max_examples=600, derandomize=True, deadline=None)
@given(events=EVENTS, lamp=st.booleans())
def test_status_byte_follows_the_iso_definitions(events, lamp):
    m, ref = memory(lamp), IsoReference(lamp)
    for i, (kind, value) in enumerate(events):
        if kind == "check":
            m.report("P2135", value)
            ref.check(value)
        elif kind == "cycle":
            m.start_operation_cycle()
            ref.new_cycle()
        else:
            m.clear()
            ref.clear()
        assert m.status("P2135") == ref.status, f"after event {i} {kind} {value}: " \
            f"0x{m.status('P2135'):02X} != 0x{ref.status:02X}"


def power_up(image: dict, lamp: bool) -> DtcMemory:
    m = memory(lamp)
    m.load_dict(image)
    m.start_operation_cycle()
    return m


@settings(max_examples=300, derandomize=True, deadline=None)
@given(events=EVENTS, lamp=st.booleans())
def test_a_power_cut_restores_what_a_clean_exit_would(events, lamp):
    """The node writes its file when ``stored_revision`` changes (rate-limited, and at a clean
    exit). Killed at any point, the last image so written must power up to the same statuses
    and occurrence counts as a clean exit's: a testFailed that healed, a testNotCompleted-
    SinceLastClear that a result ended (ISO 14229-1 D.2: it spans power cycles) must not come
    back."""
    m = memory(lamp)
    written, revision = m.to_dict(), m.stored_revision
    for i, (kind, value) in enumerate(events):
        if kind == "check":
            m.report("P2135", value)
        elif kind == "cycle":
            m.start_operation_cycle()
        else:
            m.clear()
        if m.stored_revision != revision:
            written, revision = m.to_dict(), m.stored_revision
        cut, clean = power_up(written, lamp), power_up(m.to_dict(), lamp)
        assert (cut.status("P2135"), cut.occurrences("P2135")) == \
            (clean.status("P2135"), clean.occurrences("P2135")), f"after event {i} {kind} {value}"


def test_a_test_completed_in_a_cycle_a_power_cut_ends_still_clears_pending():
    """ISO 14229-1 D.2, pendingDTC: reset at the end of an operation cycle in which the test
    completed and did not fail (a power cycle ends one). The test failed in cycle 1 (healed
    there), so the DTC is pending in cycle 2; in cycle 2 the test completes and passes, which
    changes no bit but testNotCompletedThisOperationCycle (1 -> 0). The node writes its image
    when ``stored_revision`` changes; killed after that pass, the image it wrote must say the
    test completed, so that power-up ends cycle 2 as a completed, passed one: pendingDTC 0,
    and the cycle counted for aging and the lamp (here as a clean exit's image does)."""
    m = failed_healed_next_cycle()
    assert m.status("P2135") == PDTC | CDTC | TFSLC | WIR | TNCTOC        # cycle 2: pending
    written, revision = m.to_dict(), m.stored_revision
    for _ in range(M):
        m.report("P2135", False)                                          # completed, passed
    assert m.status("P2135") == PDTC | CDTC | TFSLC | WIR
    if m.stored_revision != revision:
        written = m.to_dict()
    after_cut = power_up(written, True).status("P2135")
    assert not after_cut & PDTC, hex(after_cut)
    assert after_cut == CDTC | TFSLC | WIR | TNCTOC == power_up(m.to_dict(), True).status("P2135")


def test_active_count_follows_every_status_change():
    """Asked after every operation (the ECU asks once a step; the count is kept between status
    changes), it equals the count of the DTCs whose status reads confirmed and failed."""
    configs = [DtcConfig(code, code, 2, 2) for code in ("P0122", "P0123", "P2135")]
    m = DtcMemory(configs, AGING, WIR_OFF)
    rnd = random.Random(4)
    ops = []
    for _ in range(400):
        r = rnd.random()
        if r < 0.85:
            ops.append(("report", rnd.choice(m.codes), rnd.random() < 0.5))
        elif r < 0.92:
            ops.append(("cycle",))
        elif r < 0.96:
            ops.append(("clear",))
        else:
            ops.append(("load",))
    for op in ops:
        if op[0] == "report":
            m.report(op[1], op[2])
        elif op[0] == "cycle":
            m.start_operation_cycle()
        elif op[0] == "clear":
            m.clear()
        else:
            image = m.to_dict()
            for rec in image["dtcs"].values():
                rec["status"] = TF | CDTC
            m.load_dict(image)
        assert m.active_count() == sum(m.status(c) & (TF | CDTC) == TF | CDTC for c in m.codes)
