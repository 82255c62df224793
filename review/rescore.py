"""Independent rescoring of an etc-bench bus log (reviewer's oracle): cantools + numpy only.

Steps are placed from the simulated timestamps of a lockstep log (TRUTH at t0 + k ms, the ECU's
answers at t0 + k ms + latency), not by the project's counter rule. Definitions from the README
("The experiment and its metrics") and the paper (section 4.2).
"""
import json
import sys

import can
import cantools
import numpy as np

DT = 1e-3


def decode(path, dbc_path="dbc/etc.dbc"):
    db = cantools.database.load_file(dbc_path)
    ids = {m.name: m.frame_id for m in db.messages}
    truth, status, pedal, tps = {}, {}, {}, {}
    t0 = None
    for m in can.LogReader(path):
        if m.is_error_frame:
            continue
        fid = m.arbitration_id
        if fid not in (ids["ETC_PLANT_TRUTH"], ids["ETC_ECU_STATUS"], ids["ETC_PEDAL"], ids["ETC_TPS"]):
            continue
        v = db.decode_message(fid, bytes(m.data), decode_choices=False)
        if t0 is None:
            t0 = m.timestamp
        k = int(round((m.timestamp - t0) / DT - 0.1))   # TRUTH/TPS/PEDAL at k ms, answers at k + 0.25 ms
        if fid == ids["ETC_PLANT_TRUTH"]:
            truth[k] = v["TrueAngle_deg"]
        elif fid == ids["ETC_ECU_STATUS"]:
            status.setdefault(k, v["TargetAngle_deg"])   # first answer
        elif fid == ids["ETC_PEDAL"]:
            pedal[k] = v["APP1_Voltage"]
        else:
            tps[k] = (v["TPS1_Voltage"], v["TPS2_Voltage"])
    steps = np.array(sorted(set(truth) & set(status)))
    t = steps * DT
    true = np.array([truth[k] for k in steps])
    target = np.array([status[k] for k in steps])
    pk = np.array(sorted(pedal))
    pv = np.array([pedal[k] for k in pk])
    dem_samples = np.clip((pv - 0.5) / 4.0 * 90.0, 2.0, 88.0)
    demand = np.interp(steps, pk, dem_samples)
    demand[steps < pk[0]] = np.nan
    return dict(t=t, true=true, target=target, demand=demand, steps=steps,
                expected=max(truth) + 1, pedal_steps=pk, pedal_deg=dem_samples)


def steady(t, ref, settle=0.3, tol=0.25):
    """ref stayed within +-tol of its present value over the last 0.3 s (by time: the samples
    with t in [t_i - 0.3 s, t_i], and the log reaching back that far)."""
    n = len(ref)
    out = np.zeros(n, bool)
    lo = np.searchsorted(t, t - settle - 1e-9)
    for i in range(n):
        if t[i] - settle < t[0] - 1e-9:
            continue
        seg = ref[lo[i]:i + 1]
        out[i] = np.all(np.abs(seg - ref[i]) <= tol)
    return out


def metrics(t, true, ref):
    ok = np.isfinite(ref)
    t, true, ref = t[ok], true[ok], ref[ok]
    i0 = np.nonzero(np.abs(ref - ref[0]) > 0.5)[0][0]
    st = steady(t, ref)
    e = (true - ref)[i0:]
    s = st[i0:]
    return dict(start_s=float(t[i0]), max_deg=float(np.max(np.abs(e))), rms_deg=float(np.sqrt(np.mean(e * e))),
                sseb_deg=float(np.max(np.abs(e[s]))) if s.any() else float("nan"),
                teb_deg=float(np.max(np.abs(e[~s]))) if (~s).any() else float("nan"))


def rescore(path):
    d = decode(path)
    a = metrics(d["t"], d["true"], d["target"])
    b = metrics(d["t"], d["true"], d["demand"])
    out = dict(a)
    out.update({"demand_" + k: v for k, v in b.items()})
    out["steps"] = len(d["t"])
    out["steps_expected"] = d["expected"]
    return out


if __name__ == "__main__":
    for p in sys.argv[1:]:
        print(p, json.dumps(rescore(p)))
