"""Figures of an experiment (PNG, matplotlib's Agg backend: no display needed).

* ``<controller>-<test>.png``: driver demand, ECU target and true angle, and the error against
  each (paper Figs. 8-19);
* ``fuzzy-surfaces.png``: k1(e1, de1) and k2(e1, de1) of SBCKLF's tuner (paper Fig. 6);
* ``noise-density.png``: the raw sensor angle error against a Gaussian of the same variance
  (paper Fig. 3);
* ``overview.png``: the six controllers side by side, ours against the paper.
"""

from __future__ import annotations

import math
import textwrap
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from bench.paper import paper  # noqa: E402
from bench.report import ORDER  # noqa: E402
from dbc.cli import save_figure  # noqa: E402

TITLES = {"sbcklf": "SBCKLF (the paper's)", "sbcklf-ma": "SBCKLF with the model-aided KLF (this project's variant)",
          "kf-stbc": "Kalman filter + self-tuning backstepping",
          "stbc": "Self-tuning backstepping", "bc": "Traditional backstepping",
          "fuzzy-pid-ff": "Fuzzy PID with feedforward", "pid": "PID"}


def run_figure(record: dict, run, path: Path) -> None:
    t, ref, true = run.t, run.target_deg, run.true_deg
    demand = getattr(run, "demand_deg", None)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(10, 6), sharex=True, gridspec_kw={"height_ratios": [2, 1]})
    if demand is not None:
        a1.plot(t, demand, color="tab:grey", lw=1.6, alpha=0.7, label="driver demand (ETC_PEDAL)")
    a1.plot(t, ref, color="tab:blue", lw=1.2, label="ECU target (ETC_ECU_STATUS)")
    a1.plot(t, true, color="tab:red", lw=0.9, ls="--", label="true angle (ETC_PLANT_TRUTH)")
    a1.set_ylabel("angle (deg)")
    a1.legend(loc="upper right", fontsize=8)
    a1.grid(alpha=0.3)
    sel = t >= record["start_s"]
    if demand is not None:
        d0 = record.get("demand_scored_from_s")
        dsel = t >= (d0 if d0 is not None and math.isfinite(d0) else record["start_s"])
        a2.plot(t[dsel], (true - demand)[dsel], color="tab:grey", lw=0.7, alpha=0.8, label="true - demand")
    a2.plot(t[sel], (true - ref)[sel], color="tab:green", lw=0.7, label="true - target")
    b = record["sseb_deg"]
    if b is not None and math.isfinite(b):
        a2.axhline(b, color="grey", lw=0.6, ls=":", label=f"+-SSEB vs target ({b:.3f} deg)")
        a2.axhline(-b, color="grey", lw=0.6, ls=":")
    a2.set_ylabel("error (deg)")
    a2.set_xlabel("time (s)")
    a2.legend(loc="upper right", fontsize=8)
    a2.grid(alpha=0.3)
    name = TITLES.get(record["controller"], record["controller"])
    d_max, d_rms, lag = (record.get(k) for k in ("demand_max_deg", "demand_rms_deg", "target_lag_ms"))
    vs_demand = (f"; vs demand MAX {d_max:.3f}, RMS {d_rms:.3f} deg, target lag {lag:.1f} ms"
                 if None not in (d_max, d_rms, lag) and math.isfinite(d_rms) else "")
    fig.suptitle(f"{name}, {record['test']}: vs target MAX {record['max_deg']:.3f}, RMS {record['rms_deg']:.3f} deg"
                 f"{vs_demand}\n(noise {record['noise']} {record['noise_level_deg']:.2f} deg RMS, seed {record['seed']})",
                 fontsize=10)
    fig.tight_layout()
    try:
        save_figure(fig, path, dpi=110)
    finally:
        plt.close(fig)


def fuzzy_surfaces(cal, path: Path) -> None:
    from ecu.control.backstepping import fuzzy_config
    from ecu.control.fuzzy import FuzzyTuner

    s = FuzzyTuner(fuzzy_config(cal, "sbcklf")).surfaces(41, 41, span=1.2)
    e, de = np.meshgrid(np.degrees(s.e1), np.degrees(s.de1))
    fig = plt.figure(figsize=(11, 4.8))
    for i, (k, label) in enumerate(((s.k1, "k1"), (s.k2, "k2"))):
        ax = fig.add_subplot(1, 2, i + 1, projection="3d")
        ax.plot_surface(e, de, k, cmap="viridis", linewidth=0, antialiased=True)
        ax.set_xlabel("e1 (deg)")
        ax.set_ylabel("de1 (deg/s)")
        ax.set_zlabel(label)
        ax.set_title(f"{label}(e1, de1)")
    fig.suptitle("Fuzzy self-tuning surfaces of SBCKLF (Tables 2-3, Eq. 37; calibration [sbcklf])", fontsize=10)
    fig.tight_layout()
    try:
        save_figure(fig, path, dpi=110)
    finally:
        plt.close(fig)


def noise_density(errors_deg: np.ndarray, model, path: Path) -> None:
    from scipy import stats

    x = errors_deg[np.isfinite(errors_deg)]
    sd = float(np.std(x))
    if sd > 0:
        grid = np.linspace(-4 * sd, 4 * sd, 400)
    else:                                         # (a constant error: a histogram about it needs a width)
        grid = np.linspace(x[0] - 0.01, x[0] + 0.01, 400) if len(x) else np.linspace(-0.01, 0.01, 400)
    fig, ax = plt.subplots(figsize=(7, 4.2))
    ax.hist(x, bins=120, range=(grid[0], grid[-1]), density=True, color="tab:blue", alpha=0.45,
            label=f"measured raw sensor error ({len(x)} samples)")
    if model.rms > 0:                             # (--noise-level 0: no white noise, no density to draw)
        ax.plot(grid, model.pdf(grid), color="tab:blue", lw=1.5,
                label=f"white-noise model alone: {model.describe()} (the unit's track offsets and coloured noise "
                      "not in it)")
    if sd > 0:
        ax.plot(grid, stats.norm.pdf(grid, float(np.mean(x)), sd), color="tab:red", lw=1.2, ls="--",
                label=f"Gaussian of the same variance (sd {sd:.3f} deg)")
        k2, p = stats.normaltest(x)
        ax.set_title(f"Sensor angle noise density (normality test p = {p:.1e}; kurtosis "
                     f"{stats.kurtosis(x, fisher=False):.2f})", fontsize=10)
    else:
        ax.set_title(f"Sensor angle error: a constant {float(np.mean(x)):.3f} deg, no noise", fontsize=10)
    ax.set_xlabel("raw sensor angle error (deg)")
    ax.set_ylabel("probability density")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    try:
        save_figure(fig, path, dpi=110)
    finally:
        plt.close(fig)


def overview(records: list[dict], path: Path) -> bool:
    """The controllers' MAX and RMS on test 1 and test 2 beside the paper's, to ``path``; False,
    nothing drawn, where no record is of test 1 or test 2 (``--tests step,close``)."""
    tests = [t for t in ("test1", "test2", "test1-quick", "test2-quick") if any(r["test"] == t for r in records)]
    names = {r["controller"] for r in records}
    ctrls = [c for c in ORDER if c in names] + sorted(names - set(ORDER))   # a new variant too
    if not tests or not ctrls:
        return False
    fig, axes = plt.subplots(1, len(tests), figsize=(6 * len(tests), 4.5), squeeze=False)
    width = 0.38
    for ax, test in zip(axes[0], tests):
        x = np.arange(len(ctrls))
        for j, (key, color) in enumerate((("max_deg", "tab:orange"), ("rms_deg", "tab:blue"))):
            ours = [next((r[key] for r in records if r["controller"] == c and r["test"] == test), np.nan) for c in ctrls]
            theirs = [paper(c, test, key) for c in ctrls]
            ax.bar(x + (j - 0.5) * width, ours, width, color=color, label=f"{key[:3].upper()} ours vs ECU target")
            ax.plot(x + (j - 0.5) * width, theirs, "k_", markersize=18, mew=2,
                    label="paper (on each bar)" if j == 0 else None)
            vs_demand = [next((r.get("demand_" + key) for r in records if r["controller"] == c and r["test"] == test), None)
                         for c in ctrls]
            ax.plot(x + (j - 0.5) * width, [np.nan if v is None else v for v in vs_demand], "o", color=color,
                    mec="k", label=f"{key[:3].upper()} vs driver demand")
        ax.set_xticks(x)
        ax.set_xticklabels(ctrls, rotation=20)
        ax.set_ylabel("tracking error (deg)")
        ax.margins(y=0.3)                       # room for the legend above the highest dot
        ax.set_title(test)
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=8)
    title = ("Controllers over the CAN bus: bars ours vs the ECU target, dots ours vs the driver demand, "
             "black marks the paper (Table\u00a04)")
    fig.suptitle(textwrap.fill(title, width=75 * len(tests)), fontsize=10)
    fig.tight_layout()
    try:
        save_figure(fig, path, dpi=110)
    finally:
        plt.close(fig)
    return True
