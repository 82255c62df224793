"""Tables of an experiment: ours beside the paper's, the raw-sensor error, speeds, goals."""

from __future__ import annotations

import math

from bench.metrics import SETTLE_LIMIT_S
from bench.paper import paper

ORDER = ("sbcklf", "sbcklf-ma", "kf-stbc", "stbc", "bc", "fuzzy-pid-ff", "pid")


def sanitize(x):
    """NaN and inf to None, recursively (JSON has no NaN): what results files are written with."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: sanitize(v) for k, v in x.items()}
    if isinstance(x, list):
        return [sanitize(v) for v in x]
    return x


def _f(x: float, width: int = 6, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return f"{'-':>{width}}"
    return f"{x:>{width}.{digits}f}"


def _pair(ours: float, theirs: float, digits: int = 3) -> str:
    return f"{_f(ours, 6, digits)} {_f(theirs, 6, digits)}"


def _sorted(records):
    return sorted(records, key=lambda r: (ORDER.index(r["controller"]) if r["controller"] in ORDER else 99,
                                          r["controller"]))


def _g(r: dict, key: str) -> float:
    v = r.get(key)
    return float("nan") if v is None else v


def _teb_med_high(parts: dict | None) -> tuple[float, float]:
    p = list((parts or {}).values())
    return (p[0] if p else float("nan")), (p[1] if len(p) > 1 else float("nan"))


def _tracking_table(records, test: str, title: str, demand_note: str) -> str:
    """Test 1 or test 2: ours beside the paper's figures, against the ECU's target and then
    against the driver's demand. Test 1 has SSEB and TEB, test 2 TEB per part of its sine."""
    rows = [r for r in records if r["test"].startswith(test)]
    if not rows:
        return ""

    def paired(r: dict, prefix: str) -> list[tuple[float, str]]:
        """The columns beside a paper figure: (ours, the paper's key)."""
        cols = [(_g(r, prefix + "max_deg"), "max_deg"), (_g(r, prefix + "rms_deg"), "rms_deg")]
        if test == "test1":
            return cols + [(_g(r, prefix + "sseb_deg"), "sseb_deg"), (_g(r, prefix + "teb_deg"), "teb_deg")]
        med, high = _teb_med_high(r.get(prefix + "teb_parts"))
        return cols + [(med, "teb_medium_deg"), (high, "teb_high_deg")]

    names = (["MAX deg", "RMS deg", "SSEB deg", "TEB deg"] if test == "test1"
             else ["MAX deg", "RMS deg", "TEB med deg", "TEB high deg"])
    head = f"{'controller':<13} " + " ".join(f"{n:>13}" for n in names)
    r0 = rows[0]
    noise = f"{r0['noise']} {r0['noise_level_deg']:.2f} deg RMS"
    out = [f"{title}, {r0['test']}, noise {noise}, seed {r0['seed']}: ours | paper",
           "vs ECU target (controller tracking, the paper's metric):",
           head + (f" {'lag@90% s':>9}" if test == "test1" else "") + f" {'raw RMS':>7} {'est RMS':>7} {'speed':>6}"]
    for r in _sorted(rows):
        c = r["controller"]
        lag = f" {_f(r['response_s'], 9)}" if test == "test1" else ""
        out.append(f"{c:<13} " + " ".join(_pair(v, paper(c, test, key)) for v, key in paired(r, ""))
                   + f"{lag} {_f(r['raw_rms_deg'], 7)} {_f(r['est_rms_deg'], 7)} {r['speed_x']:>5.1f}x")
    out += [f"vs driver demand (ETC_PEDAL, pedal to valve{demand_note}):",
            head + (f" {'response s':>13}" if test == "test1" else "") + f" {'target lag ms':>13}"]
    for r in _sorted(rows):
        c = r["controller"]
        response = (f" {_pair(_g(r, 'demand_response_s'), paper(c, test, 'response_s'))}" if test == "test1" else "")
        out.append(f"{c:<13} " + " ".join(_pair(v, paper(c, test, key)) for v, key in paired(r, "demand_"))
                   + f"{response} {_f(_g(r, 'target_lag_ms'), 13, 2)}")
    freqs = list(r0.get("teb_parts", {})) if test == "test2" else []
    if freqs:
        out.append(f"(parts found in the log: {', '.join(freqs)})")
    return "\n".join(out)


def test1_table(records) -> str:
    return _tracking_table(records, "test1", "Test 1 (trapezium)",
                           "; response from the moment the demand starts to rise")


def test2_table(records) -> str:
    return _tracking_table(records, "test2", "Test 2 (sine, medium then high frequency)", "")


def step_table(records) -> str:
    rows = [r for r in records if r["test"] == "step"]
    if not rows:
        return ""
    out = ["Step 20 -> 50 deg against the time-optimal limit (bang-bang at full supply, same plant)",
           "  vs driver demand: response = valve at 90 % of the rise minus the moment the demand starts to rise;",
           "    limit = the bang-bang 90 % time from the same start (the paper's response time)",
           "  vs ECU target: lag at 90 % (valve minus target crossing), limit from when the target starts to rise",
           f"{'controller':<13} {'demand: response s':>18} {'limit s':>8} {'ratio':>6} | {'target: lag s':>13} "
           f"{'limit s':>8} {'ratio':>6} {'MAX after 0.3 s':>16}"]
    for r in _sorted(rows):
        out.append(f"{r['controller']:<13} {_f(_g(r, 'demand_response_s'), 18, 4)} {_f(_g(r, 'demand_response_limit_s'), 8, 4)} "
                   f"{_f(_g(r, 'demand_response_ratio'), 6, 2)} | {_f(r['response_s'], 13, 4)} "
                   f"{_f(r.get('response_limit_s'), 8, 4)} {_f(r.get('response_ratio'), 6, 2)} "
                   f"{_f(r.get('settled_max_deg'), 16)}")
    return "\n".join(out)


def close_table(records) -> str:
    rows = [r for r in records if r["test"] == "close" and r.get("close_settle_s", "absent") != "absent"]
    if not rows:
        return ""
    r0 = rows[0]
    out = [f"Closing move {_f(r0.get('close_from_deg'), 0, 0).strip()} -> {_f(r0.get('close_to_deg'), 0, 0).strip()} deg "
           f"(the paper's minimum objective: full open to full closed, within 2 % of the travel within "
           f"{SETTLE_LIMIT_S * 1e3:.0f} ms), vs driver demand, from the moment the demand starts to fall",
           f"{'controller':<13} {'settle s':>9} {'limit s':>8} {'ratio':>6} {'<= 0.2 s':>8}"]
    for r in _sorted(rows):
        verdict = "pass" if r.get("close_pass") else "FAIL"
        out.append(f"{r['controller']:<13} {_f(_g(r, 'close_settle_s'), 9, 4)} {_f(_g(r, 'close_limit_s'), 8, 4)} "
                   f"{_f(_g(r, 'close_ratio'), 6, 2)} {verdict:>8}")
    return "\n".join(out)


#: Table 4's figures, the ones the goals of the honest benchmark refer to
GOAL_KEYS = ("max_deg", "rms_deg")
REPRODUCTION_BAND = 0.25     # sbcklf as printed, vs the ECU target: within +-25 % of the paper
VARIANT_FRACTION = 0.7       # sbcklf-ma, vs the driver's demand: at most 70 % of the paper


def goals(records) -> str:
    """The two goals against the paper's Table 4 (SBCKLF, MAX and RMS, tests 1 and 2):

    * reproduction: ``sbcklf``, the paper's algorithm as printed, scored against the ECU's
      target (the paper's metric), within +-25 % of the paper's figure;
    * contribution: ``sbcklf-ma``, this project's variant, scored against the driver's demand
      (pedal to valve), at most 70 % of the paper's figure."""
    lines = ["Against the paper's SBCKLF (Table 4): sbcklf as printed vs the ECU target within "
             f"+-{REPRODUCTION_BAND:.0%}; the variant sbcklf-ma vs the driver's demand <= {VARIANT_FRACTION:.0%}"]
    for test in ("test1", "test2"):
        for controller, prefix, ref in (("sbcklf", "", "vs ECU target"), ("sbcklf-ma", "demand_", "vs driver demand")):
            r = next((x for x in records if x["controller"] == controller and x["test"] == test), None)
            if r is None:
                lines.append(f"  {test} {controller}: not run (the goal needs this run of the full {test})")
                continue
            for key in GOAL_KEYS:
                ours, theirs = _g(r, prefix + key), paper("sbcklf", test, key)
                if not (math.isfinite(ours) and math.isfinite(theirs)):
                    continue
                ratio = ours / theirs
                if controller == "sbcklf":
                    ok = abs(ratio - 1.0) <= REPRODUCTION_BAND
                    verdict = "reproduced" if ok else f"NOT reproduced (outside +-{REPRODUCTION_BAND:.0%})"
                else:
                    ok = ratio <= VARIANT_FRACTION
                    verdict = "goal met" if ok else f"goal missed by {ours - VARIANT_FRACTION * theirs:.3f} deg"
                lines.append(f"  {test} {controller:<10} {ref:<16} {key:<8} {ours:8.4f} vs paper {theirs:7.4f} "
                             f"({ratio * 100:5.1f} %): {verdict}")
    return "\n".join(lines)


def ranking(records) -> str:
    """The honest ranking per test by RMS (then MAX), against each reference."""
    lines = []
    for test in sorted({r["test"] for r in records}):
        for label, prefix in (("vs ECU target", ""), ("vs driver demand", "demand_")):
            rows = [r for r in records if r["test"] == test and math.isfinite(_g(r, prefix + "rms_deg"))]
            rows.sort(key=lambda r: (_g(r, prefix + "rms_deg"), _g(r, prefix + "max_deg")))
            if rows:
                lines.append(f"ranking on {test} by RMS {label}: "
                             + " < ".join(f"{r['controller']} ({_g(r, prefix + 'rms_deg'):.3f})" for r in rows))
    return "\n".join(lines)
