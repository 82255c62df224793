"""Tables, box plots and worst-sample commands of a sweep (bench/sweep.py).

* :func:`summary`: median, 95th percentile (numpy's default, linear interpolation between
  order statistics) and worst (largest) of a metric over the variants, NaNs ignored (test 2
  has no steady samples, hence no SSEB);
* :func:`table`: one block per test, one row per controller: RMS, MAX and SSEB against the
  ECU's target and RMS and MAX against the driver's demand as median / p95 / worst, the fraction of variants at least as good as the paper's SBCKLF on every figure
  the paper gives for that test, and in how many runs the ECU gave up: P2101 (tracking error
  beyond 8 deg for 0.3 s) latched limp-home, motor off, for the rest of the run;
* :func:`box_plots`: ``box-<test>.png``, boxes of RMS, MAX and SSEB per controller (whiskers
  at the 5th and 95th percentiles, log scale), the paper's SBCKLF figure as a line;
* :func:`worst_samples`: per controller and test the run with the largest J = RMS + 0.25 MAX,
  with the ``etc-bench run`` command that reruns it alone over the bus (``worst.sh``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from bench.report import ORDER
from dbc.cli import save_figure, write_file

METRICS = (("rms_deg", "RMS"), ("max_deg", "MAX"), ("sseb_deg", "SSEB"))
#: The table's columns: the ECU-target metrics, then RMS and MAX against the driver's demand.
TABLE_METRICS = METRICS + (("demand_rms_deg", "RMS vs demand"), ("demand_max_deg", "MAX vs demand"))
TEST_TITLES = {"test1": "Test 1 (trapezium)", "test2": "Test 2 (sine)"}


#: The files a sweep writes in its folder besides its records (``--json``, default sweep.json).
TABLE, WORST_SH, WORST_JSON = "table.txt", "worst.sh", "worst.json"


def box_path(out: Path, test: str) -> Path:
    """The box plot of ``test`` (:func:`box_plots`)."""
    return out / f"box-{test}.png"


def outputs(out: Path, tests) -> dict[Path, str]:
    """Every file a sweep of ``tests`` writes in ``out`` besides its records: what each one is."""
    return {out / TABLE: "the sweep's table", out / WORST_SH: "the sweep's worst-sample commands",
            out / WORST_JSON: "the sweep's worst samples", **{box_path(out, t): "a figure of the sweep" for t in tests}}


def summary(values) -> tuple[float, float, float]:
    """(median, p95, worst) of the finite values (NaN, NaN, NaN if there are none)."""
    a = np.asarray([v for v in values if v is not None], dtype=float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return math.nan, math.nan, math.nan
    return float(np.median(a)), float(np.percentile(a, 95)), float(np.max(a))


def _controllers(records) -> list[str]:
    names = {r["controller"] for r in records}
    return [c for c in ORDER if c in names] + sorted(names - set(ORDER))


def _tests(records) -> list[str]:
    seen: list[str] = []
    for r in records:
        if r["test"] not in seen:
            seen.append(r["test"])
    return seen


def _f(x: float) -> str:
    return f"{x:6.3f}" if x is not None and math.isfinite(x) else f"{'-':>6}"


def table(records: list[dict], n: int, seed: int, space=None) -> str:
    from bench.sweep import PAPER_SBCKLF

    out = []
    for test in _tests(records):
        rows = [r for r in records if r["test"] == test]
        ref = PAPER_SBCKLF.get(test.removesuffix("-quick"), {})
        crit = ", ".join(f"{k.removesuffix('_deg').upper()} <= {v:g}" for k, v in ref.items()) or "none"
        dur = rows[0].get("duration_s")
        out.append(f"{TEST_TITLES.get(test, test)}{f' ({dur:g} s)' if dur else ''}: {n} variants, seed {seed}; "
                   f"deg, median / p95 / worst; 'meets' = fraction at least as good as the paper's SBCKLF ({crit})")
        if space is not None:
            out.append(f"  variants: {space.describe()}")
        head = "".join(f" | {name:^20}" for _, name in TABLE_METRICS)
        out.append(f"{'controller':<13}{head} | {'meets':>5} {'P2101':>5}")
        for c in _controllers(rows):
            rc = [r for r in rows if r["controller"] == c]
            cells = ""
            for key, _ in TABLE_METRICS:
                med, p95, worst = summary(r.get(key) for r in rc)
                cells += f" | {_f(med)} {_f(p95)} {_f(worst)}"
            meets = [r["meets_paper_sbcklf"] for r in rc if r.get("meets_paper_sbcklf") is not None]
            frac = f"{100.0 * sum(meets) / len(meets):4.0f}%" if meets else f"{'-':>5}"
            limp = sum(1 for r in rc if r.get("limp_home"))
            out.append(f"{c:<13}{cells} | {frac} {limp:>5}")
        out.append("")
    return "\n".join(out).rstrip()


def box_plots(records: list[dict], out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bench.sweep import PAPER_SBCKLF

    paths = []
    for test in _tests(records):
        rows = [r for r in records if r["test"] == test]
        ctrls = _controllers(rows)
        metrics = [(k, n) for k, n in METRICS
                   if any(r[k] is not None and math.isfinite(r[k]) for r in rows)]
        fig, axes = plt.subplots(1, len(metrics), figsize=(5.2 * len(metrics), 4.6), squeeze=False)
        for ax, (key, name) in zip(axes[0], metrics):
            data = []
            for c in ctrls:
                v = np.array([r[key] for r in rows if r["controller"] == c and r[key] is not None], float)
                data.append(v[np.isfinite(v)])
            ax.boxplot(data, whis=(5, 95), showfliers=True, flierprops={"markersize": 2, "alpha": 0.4})
            ax.set_xticks(range(1, len(ctrls) + 1))
            ax.set_xticklabels(ctrls, rotation=25, fontsize=8)
            ax.set_yscale("log")
            ref = PAPER_SBCKLF.get(test.removesuffix("-quick"), {}).get(key)
            if ref is not None:
                ax.axhline(ref, color="tab:red", ls="--", lw=1, label=f"paper SBCKLF {ref:g}")
                ax.legend(fontsize=8, loc="upper left")
            ax.set_ylabel(f"{name} tracking error (deg)")
            ax.grid(axis="y", alpha=0.3, which="both")
        n = len({r["sample"] for r in rows})
        fig.suptitle(f"{TEST_TITLES.get(test, test)}: {n} plant variants (boxes: quartiles, whiskers: "
                     f"5-95 %, dots beyond)", fontsize=10)
        fig.tight_layout()
        path = box_path(out, test)
        try:
            save_figure(fig, path, dpi=110)
        finally:
            plt.close(fig)
        paths.append(path)
    return paths


def run_command(rec: dict, ecu_set: dict | None = None, duration_s: float | None = None) -> str:
    """The ``etc-bench run`` command that reruns the run of ``rec`` alone over the bus."""
    from bench.variants import BASE_PLANT, PLANT_FIELDS

    import shlex

    words = ["etc-bench", "run", "--controller", rec["controller"], "--scenario", rec["test"], "--seed", str(rec["seed"]),
             "--noise", rec["noise"], "--noise-level", repr(rec["noise_level_deg"]), "--plant", BASE_PLANT]
    for k in PLANT_FIELDS:
        if k in rec:
            words += ["--plant-set", f"{k}={rec[k]!r}"]
    for k, v in sorted((ecu_set or {}).items()):
        words += ["--ecu-set", f"{k}={v}"]
    if duration_s:
        words += ["--duration", repr(duration_s)]
    # each word quoted for the shell (worst.sh): an --ecu-set list "[5, 50]" was two words there
    return " ".join(shlex.quote(w) for w in words)


def parse_command(cmd: str) -> dict:
    """The run a :func:`run_command` line describes, as bench.inprocess.simulate arguments."""
    import shlex

    words = shlex.split(cmd)
    args = {"plant_set": {}, "ecu_set": {}, "duration_s": None}
    for flag, value in zip(words[2::2], words[3::2]):
        if flag == "--plant-set" or flag == "--ecu-set":
            k, _, v = value.partition("=")
            args["plant_set" if flag == "--plant-set" else "ecu_set"][k] = v
        elif flag == "--duration":
            args["duration_s"] = float(value)
        else:
            key = {"--controller": "controller", "--scenario": "scenario", "--seed": "seed",
                   "--noise": "noise", "--noise-level": "noise_rms_deg", "--plant": "plant"}[flag]
            args[key] = int(value) if key == "seed" else float(value) if key == "noise_rms_deg" else value
    return args


def worst_samples(records: list[dict], ecu_set: dict | None, duration_s: float | None,
                  out: Path) -> list[dict]:
    worst = []
    for test in _tests(records):
        for c in _controllers(records):
            rc = [r for r in records if r["test"] == test and r["controller"] == c and r["J_deg"] is not None
                  and math.isfinite(r["J_deg"])]
            if not rc:
                continue
            w = max(rc, key=lambda r: r["J_deg"])
            worst.append({"controller": c, "test": test, "sample": w["sample"], "rms_deg": w["rms_deg"],
                          "max_deg": w["max_deg"], "sseb_deg": w["sseb_deg"], "J_deg": w["J_deg"],
                          "command": run_command(w, ecu_set, duration_s)})
    out.mkdir(parents=True, exist_ok=True)
    lines = ["#!/bin/sh", "# The worst variant of each controller and test of a sweep (largest J = RMS + 0.25 MAX):",
             "# each line reruns it alone over the bus and prints its score."]
    for w in worst:
        lines.append(f"# {w['controller']} {w['test']}: sample {w['sample']}, RMS {w['rms_deg']:.4f}, "
                     f"MAX {w['max_deg']:.4f} deg")
        lines.append(w["command"])
    write_file(out / WORST_SH, "\n".join(lines) + "\n")
    from bench.report import sanitize

    write_file(out / WORST_JSON, json.dumps(sanitize(worst), indent=1) + "\n")
    return worst
