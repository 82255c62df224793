"""``etc-bench analyze`` refuses to guess: steps are placed by alive counter and timestamp, every
missing step is counted, a loss is warned about and a large one refused, and the same run scores
the same from any recording (simulated or wall-clock timestamps at any speed).

The lossy logs are made from a real recorded run (test1-quick, pid, over udp_multicast) by
filtering frames out and writing the rest with python-can's own writers; the original log is the
oracle for the step count and the placement."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import can
import numpy as np
import pytest

import dbc
from bench import runner
from bench.scoring import score_record
from bench.commands.analyze import add_subparser
from bench.logs import place_steps, read_log
from bench.metrics import score
from bench.periods import analyze_periods
from bench.report import sanitize
from dbc.cli import run_main
from plant import units

pytestmark = pytest.mark.slow

TRUTH_ID = dbc.Codec(dbc.load()).spec(dbc.TRUTH).frame_id
TPS_ID = dbc.Codec(dbc.load()).spec(dbc.TPS).frame_id
PEDAL_ID = dbc.Codec(dbc.load()).spec(dbc.PEDAL).frame_id
ANSWER_IDS = {dbc.Codec(dbc.load()).spec(n).frame_id for n in (dbc.STATUS, dbc.MOTOR_CMD)}


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("analyze")
    result = runner.run(runner.RunSpec(controller="pid", scenario="test1-quick"), out)
    msgs = list(can.LogReader(result.log))     # simulated time: tick k at t0 + k ms
    return out, result.log, msgs, read_log(result.log)


def _write(path, msgs):
    with can.Logger(str(path)) as w:
        for m in msgs:
            w.on_message_received(m)
    return path


def _restamp(msgs, per_tick_s, seed=3):
    """The same frames with wall-clock-like timestamps: per_tick_s per 1 ms of simulated time,
    plus a seeded jitter of a tenth of that (order kept)."""
    rng = np.random.default_rng(seed)
    t0 = msgs[0].timestamp
    out, last = [], -np.inf
    for m in msgs:
        ts = t0 + (m.timestamp - t0) * per_tick_s / 1e-3 + abs(rng.normal(0, 0.1 * per_tick_s))
        ts = max(ts, last + 1e-7)
        last = ts
        out.append(can.Message(timestamp=ts, arbitration_id=m.arbitration_id, data=m.data,
                               is_extended_id=m.is_extended_id, dlc=m.dlc))
    return out


def _drop_ticks(msgs, orig_t0, first, last, only_truth=False, only=None):
    """Remove the frames of simulated ticks first..last (all of them, the TRUTH frames only, or
    the frames with arbitration id ``only``)."""
    only = TRUTH_ID if only_truth else only
    def tick(m):
        return int(round((m.timestamp - orig_t0) / 1e-3))
    return [m for m in msgs if not (first <= tick(m) <= last and (only is None or m.arbitration_id == only))]


def _same_placement(run, ref, demand_atol=0.0):
    """Every step of ``run`` is a step of ``ref`` at the same time, with the same values (the
    demand within ``demand_atol`` where it is known, and unknown (NaN) exactly at the steps
    inside the gaps of lost pedal frames, never interpolated across; not compared with None)."""
    idx = np.searchsorted(ref.t, run.t)
    assert np.allclose(ref.t[idx], run.t, atol=1e-12)
    for name in ("true_deg", "target_deg", "duty_pct"):
        np.testing.assert_array_equal(getattr(run, name), getattr(ref, name)[idx], err_msg=name)
    if demand_atol is not None:
        k = np.round(run.t / 1e-3).astype(int)
        gap = np.zeros(len(k), dtype=bool)
        for first, n, _ in run.pedal_gaps:
            gap |= (k >= first) & (k < first + n)
        known = np.isfinite(run.demand_deg)
        np.testing.assert_array_equal(~known, gap)
        np.testing.assert_allclose(run.demand_deg[known], ref.demand_deg[idx][known], rtol=0, atol=demand_atol)


def test_a_clean_recording_has_no_missing_step(recorded):
    _, _, _, ref = recorded
    assert ref.missing_steps == 0 and ref.gaps == []
    assert ref.missing_tps == 0 and ref.tps_gaps == []
    assert ref.steps_expected == len(ref) == 6800


@pytest.mark.parametrize("per_tick_s", [0.25e-3, 3e-3])
def test_wall_clock_timestamps_at_any_speed_score_the_same(recorded, per_tick_s):
    out, _, msgs, ref = recorded
    run = read_log(_write(out / f"wall-{per_tick_s}.log", _restamp(msgs, per_tick_s)))
    assert run.missing_steps == 0 and len(run) == len(ref)
    _same_placement(run, ref)
    assert score(run).rms_deg == score(ref).rms_deg and score(run).demand.rms_deg == score(ref).demand.rms_deg


@pytest.mark.parametrize("per_tick_s", [1e-3, 0.4e-3])
def test_dropped_frames_and_a_gap_longer_than_16_are_placed_and_counted(recorded, per_tick_s):
    out, _, msgs, ref = recorded
    t0 = msgs[0].timestamp
    lossy = _drop_ticks(msgs, t0, 3000, 3039)                    # 40 ticks: the counter wraps twice
    lossy = _drop_ticks(lossy, t0, 1000, 1002, only_truth=True)  # 3 TRUTH frames alone
    if per_tick_s != 1e-3:
        lossy = _restamp(lossy, per_tick_s)
    run = read_log(_write(out / f"lossy-{per_tick_s}.blf", lossy))
    assert run.steps_expected == ref.steps_expected               # the time axis did not shrink
    assert run.missing_steps == 43
    assert (3000, 40) in run.gaps and (1000, 3) in run.gaps
    assert run.t[-1] == ref.t[-1]
    # the pedal samples of ticks 3000-3039 are lost: the demand of step 2999, between the
    # samples of 2998 and 3040, is unknown, every other one the recording's own
    assert run.pedal_gaps == [(2999, 41, 20)]
    _same_placement(run, ref)


def _late_answers(msgs, lag_s=2.3e-3):
    """The frames as a loaded realtime run logs them: every ECU answer (STATUS, CMD) 2.3 ticks
    late, after the next ticks' TRUTH and TPS frames (log order by timestamp)."""
    out = [can.Message(timestamp=m.timestamp + (lag_s if m.arbitration_id in ANSWER_IDS else 0.0),
                       arbitration_id=m.arbitration_id, data=m.data, is_extended_id=m.is_extended_id,
                       dlc=m.dlc) for m in msgs]
    return sorted(out, key=lambda m: m.timestamp)


@pytest.mark.parametrize("late", [False, True])
@pytest.mark.parametrize("offset,length", [(1, 700), (2, 701), (3, 300), (4, 1502), (0, 350)])
def test_a_lost_burst_cut_at_any_frame_is_counted_whole(recorded, late, offset, length):
    # a burst of frames lost from an arbitrary frame on (not at a TRUTH frame): what is left of
    # the tick the burst ends in (its TPS, STATUS, CMD frames) is evidence of the gap, not an
    # answer to the tick before it; every TRUTH frame cut is a missing step, the time axis whole
    out, _, msgs, ref = recorded
    t0 = msgs[0].timestamp
    msgs = _late_answers(msgs) if late else msgs
    first = next(i for i, m in enumerate(msgs) if m.arbitration_id == TRUTH_ID
                 and round((m.timestamp - t0) / 1e-3) == 3000) + offset
    cut = msgs[first:first + length]
    truth_cut = [round((m.timestamp - t0) / 1e-3) for m in cut if m.arbitration_id == TRUTH_ID]
    run = read_log(_write(out / f"burst-{late}-{offset}-{length}.blf", msgs[:first] + msgs[first + length:]))
    assert run.steps_expected == ref.steps_expected
    assert run.gaps == [(truth_cut[0], len(truth_cut))]
    assert run.missing_steps >= len(truth_cut)
    _same_placement(run, ref, demand_atol=None)     # (the pedal samples of 60-300 ticks lost)


def _cantools_steps(path):
    """Per tick (a lockstep log's simulated millisecond): the true angle, the ECU's target and
    the APP1 voltage of the ETC_PEDAL frame sent in it, from python-can's reader and cantools'
    decode alone (the answers 0.25 ms after their tick)."""
    import cantools

    db = cantools.database.load_file(str(dbc.DBC_PATH))
    true, target, pedal = {}, {}, {}
    t0 = None
    with can.LogReader(path) as reader:
        for msg in reader:
            name = db.get_message_by_frame_id(msg.arbitration_id).name
            if name not in ("ETC_PLANT_TRUTH", "ETC_ECU_STATUS", "ETC_PEDAL"):
                continue
            t0 = msg.timestamp if t0 is None else t0
            k = round((msg.timestamp - t0) / 1e-3 - 0.1)
            v = db.decode_message(msg.arbitration_id, msg.data, decode_choices=False)
            if name == "ETC_PLANT_TRUTH":
                true[k] = v["TrueAngle_deg"]
            elif name == "ETC_ECU_STATUS":
                target.setdefault(k, v["TargetAngle_deg"])
            else:
                pedal[k] = v["APP1_Voltage"]
    return true, target, pedal


def test_lost_pedal_frames_leave_the_demand_unknown_never_interpolated(recorded, analyze):
    # the ETC_PEDAL frames alone of ticks 1300-1500 lost, across the top corner of the ramp at
    # 1.4 s (10 -> 50 deg from 1.0 s): the pedal there is unknown, and a straight line from the
    # sample at 1298 to the one at 1502 would cut the corner by up to about 1.3 deg. The demand
    # scores are those of the steps whose demand the log holds, by an oracle of cantools and
    # numpy: linear only between samples one pedal period (2 ms) apart
    out, _, msgs, ref = recorded
    lossy = _drop_ticks(msgs, msgs[0].timestamp, 1300, 1500, only=PEDAL_ID)
    removed = len(msgs) - len(lossy)
    assert removed == 101                                  # ticks 1300, 1302, ..., 1500
    path = _write(out / "pedal-lost.blf", lossy)
    run = read_log(path)
    true, target, pedal = _cantools_steps(path)
    ticks = np.array(sorted(set(true) & set(target)))
    ks = np.array(sorted(pedal))
    angle = np.clip((np.array([pedal[k] for k in ks]) - 0.5) / 4.0 * 90.0, 2.0, 88.0)
    demand = np.full(len(ticks), np.nan)
    for i, k in enumerate(ticks):
        j = np.searchsorted(ks, k, side="right") - 1       # ks[j] <= k
        if ks[j] == k:
            demand[i] = angle[j]
        elif j + 1 < len(ks) and ks[j + 1] - ks[j] == 2:
            demand[i] = angle[j] + (angle[j + 1] - angle[j]) * (k - ks[j]) / 2.0
        elif j + 1 == len(ks) and k - ks[j] <= 2:         # held for a period after the last sample
            demand[i] = angle[j]
    ok = np.isfinite(demand)
    assert (~ok).sum() == 1501 - 1299 + 1                  # steps 1299..1501
    theta, d = np.array([true[k] for k in ticks])[ok], demand[ok]
    start = np.nonzero(np.abs(d - d[0]) > 0.5)[0][0]
    eps = (theta - d)[start:]
    s = score(run)
    assert s.demand.max_deg == pytest.approx(np.abs(eps).max(), rel=1e-12)
    assert s.demand.rms_deg == pytest.approx(np.sqrt(np.mean(eps ** 2)), rel=1e-12)
    # the ECU's side is the recording's own: the target scores are the clean log's
    assert (s.max_deg, s.rms_deg) == (score(ref).max_deg, score(ref).rms_deg)
    assert run.missing_steps == 0 and run.missing_pedal == removed and run.demand_unknown_steps == 203
    assert run.pedal_gaps == [(1299, 203, 101)]
    proc = analyze(path, "--json", out / "pedal-lost.json", "--max-missing", "5")
    assert proc.returncode == 0, proc.stderr
    warning = [ln for ln in proc.stderr.splitlines() if "ETC_PEDAL" in ln]
    assert len(warning) == 1 and warning[0].startswith("etc-bench: warning: ")
    assert "101 ETC_PEDAL frame(s) missing" in warning[0] and "unknown at 203 scored step(s)" in warning[0]
    rec = json.loads((out / "pedal-lost.json").read_text())
    assert (rec["missing_pedal"], rec["demand_unknown_steps"]) == (101, 203)
    assert rec["demand_rms_deg"] == pytest.approx(np.sqrt(np.mean(eps ** 2)), rel=1e-12)
    # 203 of 6800 steps (3 %) without the demand: refused at the default 1 %, as missing steps are
    proc = analyze(path)
    assert proc.returncode == 1 and "demand is unknown at 203 of 6800 steps" in proc.stderr


def test_lost_truth_frames_of_50_ticks_are_50_missing_steps(recorded):
    # the TRUTH frames alone of ticks 3000-3049 lost: their TPS frames and the ECU's answers are
    # there (counters of other ticks: never the excuse of a slow answer) and show every step
    out, _, msgs, ref = recorded
    run = read_log(_write(out / "truth50.blf", _drop_ticks(msgs, msgs[0].timestamp, 3000, 3049, only_truth=True)))
    assert run.steps_expected == ref.steps_expected
    assert run.gaps == [(3000, 50)] and run.missing_steps == 50
    _same_placement(run, ref)


def test_a_replayed_block_is_out_of_order_never_new_steps(recorded, analyze):
    # 500 frames (about 108 ticks) logged twice, the copy after the original: its timestamps go
    # back 0.1 s. Its TRUTH frames are no new steps and its answers overwrite no row: the run
    # scores as the original, and analyze warns with the count of the frames skipped
    out, _, msgs, ref = recorded
    n = 20000
    path = _write(out / "replay.blf", msgs[:n] + msgs[n - 500:n] + msgs[n:])
    run = read_log(path)
    assert run.steps_expected == ref.steps_expected and run.missing_steps == 0 and run.gaps == []
    assert len(run) == len(ref)
    _same_placement(run, ref)
    assert score(run).rms_deg == score(ref).rms_deg and score(run).max_deg == score(ref).max_deg
    # skipped: every replayed frame of a tick before the last original TRUTH frame's (tick K),
    # and every replayed answer stamped before the latest TRUTH frame with its counter (ticks
    # before K - 15: an answer to one of the last 16 ticks could be late); the rest is the
    # replay of tick K and answers already read: duplicates
    t0 = msgs[0].timestamp
    def tick(m):
        return round((m.timestamp - t0) / 1e-3)
    last = max(tick(m) for m in msgs[:n] if m.arbitration_id == TRUTH_ID)
    late = sum(1 for m in msgs[n - 500:n]
               if (m.arbitration_id in (TRUTH_ID, TPS_ID, PEDAL_ID) and tick(m) < last)
               or (m.arbitration_id in ANSWER_IDS and tick(m) < last - 15))
    assert run.bad_frames == {"out_of_order": late}
    proc = analyze(path)
    assert proc.returncode == 0, proc.stderr
    warning = [ln for ln in proc.stderr.splitlines() if "warning" in ln]
    assert len(warning) == 1 and f"{late} frames out of order" in warning[0]


def test_a_truncated_blf_is_told_and_its_lost_steps_refused(recorded, analyze):
    # the recorded log cut at half its bytes: the BLF header lists every frame; the frames the
    # file lacks are counted, the steps after the cut estimated and counted as missing
    out, _, msgs, ref = recorded
    whole = _write(out / "whole.blf", msgs)
    data = whole.read_bytes()
    path = out / "truncated.blf"
    path.write_bytes(data[:len(data) // 2])
    readable = len(list(can.LogReader(path)))          # what python-can itself reads of it
    run = read_log(path)
    assert run.bad_frames == {"truncated": len(msgs) - readable}
    assert abs(run.steps_expected + run.cut_steps - ref.steps_expected) < 0.02 * ref.steps_expected
    proc = analyze(path)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert "truncated" in proc.stderr and "refusing" in proc.stderr.splitlines()[-1]
    proc = analyze(path, "--max-missing", "100", "--json", str(out / "truncated.json"))   # scored on request, still warned
    assert proc.returncode == 0 and f"truncated: {len(msgs) - readable} of the {len(msgs)} frames" in proc.stderr
    rec = json.loads((out / "truncated.json").read_text())      # and the record says what the cut lost
    assert rec["cut_steps"] == run.cut_steps > 0
    assert f"about {rec['cut_steps']} steps after the cut" in proc.stderr


@pytest.mark.parametrize("suffix", ["log", "asc"])
def test_a_malformed_line_is_skipped_and_reading_goes_on(recorded, suffix, analyze):
    # one malformed line in the middle of a text log: skipped and counted, every frame after it
    # read, by analyze and by periods alike (bench.logs.LogFrames)
    out, _, msgs, ref = recorded
    lines = _write(out / f"clean.{suffix}", msgs).read_text().splitlines(keepends=True)
    bad = "(1.5) vcan0 ZZZ#GG\n" if suffix == "log" else " 3.500000 1  B0              Rx   d 8 ZZ 00\n"
    at = len(lines) // 2
    path = out / f"badline.{suffix}"
    path.write_text("".join(lines[:at] + [bad] + lines[at:]))
    run = read_log(path)
    assert run.bad_frames == {"unreadable": 1} and run.frames == len(msgs)
    assert len(run) == len(ref) and run.missing_steps == 0
    _same_placement(run, ref)
    report = analyze_periods(path)
    assert report.unreadable == 1 and sum(r.count for r in report.rows) == len(msgs)
    proc = analyze(path)
    assert proc.returncode == 0 and "1 unreadable line" in proc.stderr


def test_a_lost_tps_frame_leaves_its_step_without_raw_sensor_never_a_stale_one(recorded):
    # the TPS frames of ticks 2000-2002 alone are lost: the ECU's answers of those steps are
    # there, but their raw measurement is unknown (NaN, left out of the raw RMS), never the
    # TPS frame with the same 4-bit counter 16 ticks before
    out, _, msgs, ref = recorded
    run = read_log(_write(out / "no-tps.blf", _drop_ticks(msgs, msgs[0].timestamp, 2000, 2002, only=TPS_ID)))
    assert len(run) == len(ref) and run.missing_steps == 0
    lost = np.isin(np.round(run.t / 1e-3).astype(int), [2000, 2001, 2002])
    assert lost.sum() == 3 and np.isnan(run.raw_deg[lost]).all()
    np.testing.assert_array_equal(run.raw_deg[~lost], ref.raw_deg[~lost])
    np.testing.assert_array_equal(run.true_deg, ref.true_deg)


def test_lost_tps_frames_beside_their_truth_frames_are_counted_and_placed(recorded, analyze):
    # the TPS frames alone of ticks 2000-2002, 4500 and 5001-5010 removed (their TRUTH frames and
    # the ECU's answers kept), and every frame of ticks 6000-6019 (missing steps, not missing TPS
    # frames): the count is of the frames removed, the places those ticks
    out, _, msgs, ref = recorded
    t0 = msgs[0].timestamp
    def tick(m):
        return round((m.timestamp - t0) / 1e-3)
    lost = {*range(2000, 2003), 4500, *range(5001, 5011)}
    lossy = [m for m in msgs if not (m.arbitration_id == TPS_ID and tick(m) in lost)]
    removed = len(msgs) - len(lossy)
    assert removed == len(lost)                        # one TPS frame per tick in the original
    lossy = _drop_ticks(lossy, t0, 6000, 6019)
    path = _write(out / "tps-lost.blf", lossy)
    run = read_log(path)
    assert run.missing_tps == removed and run.tps_gaps == [(2000, 3), (4500, 1), (5001, 10)]
    assert run.missing_steps == 20 and run.gaps == [(6000, 20)]
    proc = analyze(path, "--json", out / "tps-lost.json")
    assert proc.returncode == 0, proc.stderr
    warning = [ln for ln in proc.stderr.splitlines() if "ETC_TPS" in ln]
    assert len(warning) == 1 and warning[0].startswith("etc-bench: warning: ")
    assert f" {removed} ETC_TPS frame(s) missing" in warning[0] and "3 gap(s)" in warning[0]
    assert "steps 2000-2002, step 4500, steps 5001-5010" in warning[0]
    assert json.loads((out / "tps-lost.json").read_text())["missing_tps"] == removed


def test_a_catch_up_burst_is_a_delay_not_a_loss(recorded):
    # a realtime plant that stalled sends the ticks it owes at once: frames of ticks 2001-2030
    # stamped just after tick 2030, none lost
    out, _, msgs, ref = recorded
    t0 = msgs[0].timestamp
    burst = []
    for m in msgs:
        k = (m.timestamp - t0) / 1e-3
        ts = t0 + 2.030 + (k - 2001) * 1e-6 if 2000.5 < k < 2030.5 else m.timestamp
        burst.append(can.Message(timestamp=ts, arbitration_id=m.arbitration_id, data=m.data, dlc=m.dlc))
    run = read_log(_write(out / "burst.asc", burst))
    assert run.missing_steps == 0
    _same_placement(run, ref)


def test_place_steps_rule_by_hand():
    # counters of steps 0..9, 10 lost, 11..40, then 33 lost (41..73), 74..79; timestamps 1 ms
    steps = [*range(10), *range(11, 41), *range(74, 80)]
    p = place_steps([k & 0xF for k in steps], [k * 1e-3 for k in steps])
    assert p.steps.tolist() == steps and p.gaps == [(10, 1), (41, 33)] and p.missing == 34
    # the same counters without the timestamps' help (all 1 ms apart) would shrink the axis
    p = place_steps([k & 0xF for k in steps], [i * 1e-3 for i in range(len(steps))])
    assert p.missing == 2 and p.steps[-1] == 79 - 32


def _analyze(*args):
    return subprocess.run([sys.executable, "-m", "bench", "analyze", *map(str, args)],
                          capture_output=True, text=True, timeout=120)


@pytest.fixture
def analyze(capsys, caplog):
    """``analyze(*ARGS)``: ``etc-bench analyze ARGS`` in this process (bench.cli.main, what
    ``python -m bench`` runs), as a CompletedProcess like :func:`_analyze`'s (which the refusal
    test keeps: the real process's exit code and stderr), without an interpreter's start-up
    and exit per call. Its stderr is what the command printed there, then what a process would
    have added to it: records logged at WARNING or above (Python's last-resort handler prints
    their message) and the warnings raised that a process's default filters show. An exception
    the command lets out is raised here (a process's traceback and exit code 1)."""
    import logging
    import warnings

    from bench.cli import main

    def call(*args):
        capsys.readouterr()
        caplog.clear()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("default")              # as a fresh interpreter's filters
            for category in (DeprecationWarning, PendingDeprecationWarning, ImportWarning, ResourceWarning):
                warnings.simplefilter("ignore", category)
            code = main(["analyze", *map(str, args)])
        out = capsys.readouterr()
        logged = "".join(f"{r.getMessage()}\n" for r in caplog.records if r.levelno >= logging.WARNING)
        warned = "".join(warnings.formatwarning(w.message, w.category, w.filename, w.lineno) for w in caught)
        return subprocess.CompletedProcess(["etc-bench", "analyze", *map(str, args)], code, out.out,
                                           out.err + logged + warned)
    return call


def test_analyze_warns_with_the_count_and_writes_the_run_record(recorded, analyze):
    out, log, msgs, ref = recorded
    t0 = msgs[0].timestamp
    path = _write(out / "warn.blf", _drop_ticks(msgs, t0, 3000, 3039))
    proc = analyze(path, "--json", out / "warn.json")
    assert proc.returncode == 0, proc.stderr
    warning = [ln for ln in proc.stderr.splitlines() if "warning" in ln and "steps missing" in ln]
    assert len(warning) == 1 and "40 of 6800 steps missing" in warning[0]
    rec = json.loads((out / "warn.json").read_text())
    assert rec["missing_steps"] == 40 and rec["steps_expected"] == 6800
    # the same record as a run writes: the scorer's keys and values
    expected = sanitize(score_record(read_log(path), units.load(units.DEFAULT_PLANT).params))
    for key, value in expected.items():
        assert rec[key] == (pytest.approx(value, nan_ok=True) if isinstance(value, float) else value), key
    # a clean log: no warning
    proc = analyze(log)
    assert proc.returncode == 0 and "warning" not in proc.stderr


def test_analyze_refuses_a_log_with_too_many_missing_steps(recorded, analyze):
    out, _, msgs, _ = recorded
    path = _write(out / "refuse.blf", _drop_ticks(msgs, msgs[0].timestamp, 4000, 4099))   # 1.5 %
    proc = _analyze(path)                                          # (the real process)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    err = [ln for ln in proc.stderr.splitlines() if "error" in ln]
    assert len(err) == 1 and "100 of 6800 steps missing" in err[0] and "refusing" in err[0]
    assert "MAX" not in proc.stdout                                # nothing was scored
    assert analyze(path, "--max-missing", "2").returncode == 0


def _analyze_in_process(argv):
    parser = argparse.ArgumentParser(prog="etc-bench")
    add_subparser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["analyze", *map(str, argv)])
    return run_main("etc-bench", lambda: args.func(args))


@pytest.mark.parametrize("args, needle", [
    (["--start", "nan"], "--start must be a time >= 0 s, got nan"),
    (["--start", "-1"], "--start must be a time >= 0 s, got -1"),
    (["--start", "100"], "--start 100 s is past the end: the log ends at 6.799 s (its last step)"),
    (["--max-missing", "-1"], "--max-missing must be a percentage in 0..100, got -1"),
    (["--max-missing", "200"], "--max-missing must be a percentage in 0..100, got 200"),
    (["--max-missing", "nan"], "--max-missing must be a percentage in 0..100, got nan"),
])
def test_analyze_refuses_a_start_or_threshold_out_of_range(recorded, capsys, args, needle):
    _, log, _, _ = recorded
    assert _analyze_in_process([log, *args]) == 1
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("etc-bench: error: ") and err[0].endswith(needle), err
    assert "MAX" not in captured.out                             # nothing was scored


def _pedal_of(steps):
    """ETC_PEDAL frames of a lockstep run at a 10 ms period: after the TRUTH frame of every
    10th step, counting pedal frames modulo 16."""
    return [(i, (k // 10) & 0xF) for i, k in enumerate(steps) if k % 10 == 0]


def test_the_pedal_counter_tells_a_pause_from_a_loss():
    # a pause of 40 ms before step 50 and nothing lost (a wall-clock recording of a lockstep run
    # that stalled): the clock alone would read two lost wraps, the pedal counter says none
    steps = list(range(100))
    stamps = [k * 1e-3 + (0.040 if k >= 50 else 0.0) for k in steps]
    c = [k & 0xF for k in steps]
    assert place_steps(c, stamps).missing == 32                        # the clock alone
    p = place_steps(c, stamps, pedal=_pedal_of(steps))
    assert p.missing == 0 and p.steps.tolist() == steps
    # 33 steps lost with timestamps that do not show it (1 ms per frame received): the pedal
    # frames before (step 30) and after (step 80) are 5 pedal periods apart
    steps = [*range(40), *range(73, 121)]
    p = place_steps([k & 0xF for k in steps], [i * 1e-3 for i in range(len(steps))], pedal=_pedal_of(steps))
    assert p.steps.tolist() == steps and p.gaps == [(40, 33)]
