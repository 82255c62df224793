"""Tables of an experiment: ours beside the paper's, the raw-sensor error, speeds, goals."""

from __future__ import annotations

import math

from bench.paper import paper

ORDER = ("sbcklf", "kf-stbc", "stbc", "bc", "fuzzy-pid-ff", "pid")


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


def test1_table(records) -> str:
    rows = [r for r in records if r["test"].startswith("test1")]
    if not rows:
        return ""
    noise = f"{rows[0]['noise']} {rows[0]['noise_level_deg']:.2f} deg RMS"
    out = [f"Test 1 (trapezium), {rows[0]['test']}, noise {noise}, seed {rows[0]['seed']}: ours | paper",
           f"{'controller':<13} {'MAX deg':>13} {'RMS deg':>13} {'SSEB deg':>13} {'TEB deg':>13} "
           f"{'response s':>13} {'raw RMS':>7} {'est RMS':>7} {'speed':>6}"]
    for r in _sorted(rows):
        c, t = r["controller"], "test1"
        out.append(f"{c:<13} {_pair(r['max_deg'], paper(c, t, 'max_deg'))} {_pair(r['rms_deg'], paper(c, t, 'rms_deg'))} "
                   f"{_pair(r['sseb_deg'], paper(c, t, 'sseb_deg'))} {_pair(r['teb_deg'], paper(c, t, 'teb_deg'))} "
                   f"{_pair(r['response_s'], paper(c, t, 'response_s'))} {_f(r['raw_rms_deg'], 7)} "
                   f"{_f(r['est_rms_deg'], 7)} {r['speed_x']:>5.1f}x")
    return "\n".join(out)


def test2_table(records) -> str:
    rows = [r for r in records if r["test"].startswith("test2")]
    if not rows:
        return ""
    noise = f"{rows[0]['noise']} {rows[0]['noise_level_deg']:.2f} deg RMS"
    out = [f"Test 2 (sine, medium then high frequency), {rows[0]['test']}, noise {noise}, seed {rows[0]['seed']}: ours | paper",
           f"{'controller':<13} {'MAX deg':>13} {'RMS deg':>13} {'TEB med deg':>13} {'TEB high deg':>13} "
           f"{'raw RMS':>7} {'est RMS':>7} {'speed':>6}"]
    for r in _sorted(rows):
        c, t = r["controller"], "test2"
        parts = list(r.get("teb_parts", {}).values())
        med = parts[0] if parts else float("nan")
        high = parts[1] if len(parts) > 1 else float("nan")
        out.append(f"{c:<13} {_pair(r['max_deg'], paper(c, t, 'max_deg'))} {_pair(r['rms_deg'], paper(c, t, 'rms_deg'))} "
                   f"{_pair(med, paper(c, t, 'teb_medium_deg'))} {_pair(high, paper(c, t, 'teb_high_deg'))} "
                   f"{_f(r['raw_rms_deg'], 7)} {_f(r['est_rms_deg'], 7)} {r['speed_x']:>5.1f}x")
    freqs = list(rows[0].get("teb_parts", {}))
    if freqs:
        out.append(f"(parts found in the log: {', '.join(freqs)})")
    return "\n".join(out)


def step_table(records) -> str:
    rows = [r for r in records if r["test"] == "step"]
    if not rows:
        return ""
    out = ["Step 20 -> 50 deg: response (lag at 90 %) against the time-optimal limit (bang-bang at "
           "full supply, same plant, from the moment the target starts to rise)",
           f"{'controller':<13} {'response s':>10} {'limit s':>8} {'ratio':>6} {'MAX after 0.3 s':>16}"]
    for r in _sorted(rows):
        out.append(f"{r['controller']:<13} {_f(r['response_s'], 10, 4)} {_f(r.get('response_limit_s'), 8, 4)} "
                   f"{_f(r.get('response_ratio'), 6, 2)} {_f(r.get('settled_max_deg'), 16)}")
    return "\n".join(out)


GOAL_KEYS = {"test1": ("max_deg", "rms_deg", "sseb_deg", "teb_deg", "response_s"),
             "test2": ("max_deg", "rms_deg")}


def goals(records) -> str:
    """SBCKLF against the paper's SBCKLF: the floor (below it) and the goal (30 % below it)."""
    lines = ["SBCKLF against the paper's SBCKLF (floor: below it; goal: 30 % below it)"]
    for test, keys in GOAL_KEYS.items():
        r = next((x for x in records if x["controller"] == "sbcklf" and x["test"] == test), None)
        if r is None:
            lines.append(f"  {test}: not run (the goals refer to the full tests, not --quick)")
            continue
        for key in keys:
            ours, theirs = r[key], paper("sbcklf", test, key)
            if not (math.isfinite(ours) and math.isfinite(theirs)):
                continue
            verdict = "goal met" if ours <= 0.7 * theirs else "floor met" if ours < theirs else "NOT met"
            lines.append(f"  {test} {key:<11} {ours:8.4f} vs paper {theirs:7.4f} ({ours / theirs * 100:5.1f} %): {verdict}")
    return "\n".join(lines)


def ranking(records) -> str:
    """The honest ranking per test by RMS (then MAX)."""
    lines = []
    for test in sorted({r["test"] for r in records}):
        rows = sorted((r for r in records if r["test"] == test), key=lambda r: (r["rms_deg"], r["max_deg"]))
        lines.append(f"ranking on {test} by RMS: " + " < ".join(f"{r['controller']} ({r['rms_deg']:.3f})" for r in rows))
    return "\n".join(lines)
