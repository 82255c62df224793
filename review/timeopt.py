"""Reviewer's own time-optimal figures for the bench unit (plant/units/bench.toml), from Eq. 7
with scipy, written without plant.dynamics: full drive 0.95 x 12 V."""
import math, tomllib
import numpy as np
from scipy.integrate import solve_ivp

u = tomllib.load(open("plant/units/bench.toml", "rb"))["plant"]
n = 20.68  # plant/params.py default (not in the unit)
kt, kb, Ra, ksp, TLH, Fs, J, B = (u[k] for k in ("kt", "kb", "Ra", "ksp", "TLH", "Fs", "J", "B"))
th0 = math.radians(u["theta0_deg"])
V = 0.95 * u["supply_V"]
c = n * n * kb * kt / Ra + B

def acc(th, w, volts):
    sw = np.sign(w) if w != 0 else np.sign(volts)
    return (n * kt / Ra * volts - c * w - ksp * (th - th0) - TLH * np.sign(th - th0) - Fs * sw) / J

def first_reach(a_deg, level_deg, volts):
    lv = math.radians(level_deg)
    ev = lambda t, y: y[0] - lv
    ev.terminal = True
    sol = solve_ivp(lambda t, y: [y[1], acc(y[0], y[1], volts)], (0, 1), [math.radians(a_deg), 0.0],
                    events=ev, rtol=1e-10, atol=1e-12, max_step=1e-5)
    return sol.t_events[0][0]

def bang_bang(a_deg, b_deg, frac):
    """rest-to-rest, time at which it passes a + frac (b - a); shooting on the switch time."""
    s = 1 if b_deg > a_deg else -1
    thb = math.radians(b_deg)
    def run(ts, want_pass=None):
        f = lambda t, y: [y[1], acc(y[0], y[1], s * V if t < ts else -s * V)]
        stop = lambda t, y: y[1] * s if t > ts else 1.0
        stop.terminal = True
        sol = solve_ivp(f, (0, 1), [math.radians(a_deg), 0.0], events=stop, rtol=1e-10, atol=1e-12,
                        max_step=1e-5, dense_output=True)
        return sol
    lo, hi = 0.0, 0.5
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        sol = run(mid)
        end = sol.y[0, -1]
        if s * (end - thb) < 0:
            lo = mid
        else:
            hi = mid
    sol = run(hi)
    lvl = math.radians(a_deg + frac * (b_deg - a_deg))
    tt = np.linspace(0, sol.t[-1], 200001)
    th = sol.sol(tt)[0]
    k = np.nonzero(s * (th - lvl) >= 0)[0][0]
    return tt[k], sol.t[-1]

if __name__ == "__main__":
    print("reach 90%% 20->50: %.3f ms" % (1e3 * first_reach(20, 47, V)))
    t98, tend = bang_bang(88, 2, 0.98)
    print("bang-bang 88->2: passes 98%% at %.3f ms, rest at %.3f ms" % (1e3 * t98, 1e3 * tend))
