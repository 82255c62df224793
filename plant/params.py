"""Physical parameters of the throttle body (paper Table 1, plus what the full model needs) and
of its integrated position sensor (end-of-line errors, coloured noise; perfect by default).

The defaults are the *nominal* plant, the ECU's own model; the default bench plant is a
production unit drawn from a spread about them (plant/units.py, plant/units/bench.toml).

Everything is SI inside; a name carries its unit where it is not SI (``theta0_deg``,
``supply_V``, ``backlash_deg``, ``pwm_hz``). Angles are valve angles, measured from the
closed stop. Torques, inertias and damping are all *valve-side* quantities: the motor's own
rotor inertia ``Jm`` and damping ``Bm`` appear reflected through the gear as ``n**2 Jm`` and
``n**2 Bm`` (the paper's Eq. 7 does the same).

>>> p = ThrottleParams()
>>> round(p.torque_per_volt, 4), round(p.B_emf, 3), round(p.alpha, 1)
(0.3327, 0.196, 97.6)
>>> p.with_overrides(["backlash_deg=0", "pwm_ripple=yes"]).backlash_deg
0.0
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

#: Largest integration substep the plant accepts (the hybrid integrator is first order and
#: its impact/stick resolution is one substep; 0.1 ms keeps those errors below 0.01 deg).
MAX_SUBSTEP_S = 1e-4
#: Smallest substep, and the highest PWM frequency with ``pwm_ripple`` (whose integration cuts
#: each interval at the PWM edges, in Python): 10,000 substeps and 2,000 PWM edges per 1 ms
#: tick, where a plant simulates its tick in well under a millisecond at the defaults. Below
#: and above, one tick takes seconds to hours: ``substep_s = 1e-12`` hung the plant at its
#: first tick, deaf to its own --peer-timeout.
MIN_SUBSTEP_S = 1e-7
MAX_PWM_HZ = 1e6

_TRUE = frozenset({"1", "true", "yes", "on"})
_FALSE = frozenset({"0", "false", "no", "off"})


@dataclass(frozen=True)
class ThrottleParams:
    """Throttle-body parameters; defaults are Table 1 with its two unit misprints fixed.

    Table 1 (paper), SI:
        kt, kb, Ra   motor torque constant (N m/A), back-EMF constant (V s/rad), armature
                     resistance (ohm)
        n            gear ratio (motor turns per valve turn)
        ksp          limp-home spring rate, N m/rad (printed "N m s/rad": a misprint)
        theta0_deg   limp-home (default) opening, deg
        TLH          limp-home spring offset torque, N m (printed "N m/A": a misprint)
        Fs           Coulomb friction torque, N m
        J, B         equivalent total inertia (kg m^2) and damping (N m s/rad) at the valve:
                     J = n^2 Jm + Jg, B = n^2 Bm + Bt (Eqs. 7-9)

    Added (Table 1 does not give them; each default is justified in the field comment).
    """

    # --- Table 1 -------------------------------------------------------------------------
    kt: float = 0.0185
    kb: float = 0.0285
    Ra: float = 1.15
    n: float = 20.68
    ksp: float = 0.087
    theta0_deg: float = 12.0
    TLH: float = 0.396
    Fs: float = 0.284
    J: float = 0.0021
    B: float = 0.0088

    # --- added: the split of J and B between motor and valve sides ------------------------
    #: Fraction of J that is the motor rotor reflected to the valve (n^2 Jm / J). 0.8 gives
    #: Jm = 0.8 * 0.0021 / 20.68^2 = 3.9e-6 kg m^2, a typical small brushed DC motor rotor
    #: (throttle motors are ~3-6e-6); with n = 20.7 the rotor dominates the reflected inertia,
    #: which is why the valve plate and shaft (Jg = 4.2e-4 kg m^2) are the smaller part.
    motor_inertia_share: float = 0.8
    #: Fraction of the mechanical damping B that is on the motor side (n^2 Bm / B). Table 1
    #: gives only the total; without data an even split is the neutral choice. It matters only
    #: while the gear is out of contact (inside the backlash).
    motor_damping_share: float = 0.5

    # --- added: the nonsmooth parts -------------------------------------------------------
    #: Breakaway (static) over Coulomb (kinetic) friction. 1.0 is the paper's Eq. 5; real
    #: throttle shafts show 1.1-1.5, so > 1 is allowed to study stick-slip.
    stiction_ratio: float = 1.0
    #: Total gear dead band seen at the valve, degrees (Eq. 6's d). Two spur stages with
    #: ~0.1 mm backlash each give a few tenths of a degree at the valve; 0.3 deg.
    backlash_deg: float = 0.3
    #: Mechanical stops (agree with dbc.transfer.CLOSED_DEG / WIDE_OPEN_DEG).
    closed_deg: float = 0.0
    wide_open_deg: float = 90.0
    #: Newton restitution coefficient at the stops (0 = inelastic: plastic stop bumpers).
    stop_restitution: float = 0.0

    # --- added: the driver ----------------------------------------------------------------
    #: Nominal supply of the H-bridge, V (a 12 V vehicle; the node may sag it at run time).
    supply_V: float = 12.0
    #: Largest |duty| the H-bridge applies (bootstrap / dead-time limit of real ETC bridges).
    duty_limit: float = 0.95
    #: PWM carrier frequency, Hz (ETC bridges run 1-20 kHz; 1 kHz makes ripple visible).
    pwm_hz: float = 1000.0
    #: Integrate each PWM period as on-part (+-supply) and off-part (0 V, armature shorted)
    #: instead of the averaged voltage duty * supply.
    pwm_ripple: bool = False

    # --- added: the throttle body's own position sensor (its end-of-line errors) -----------
    #: Per-track characteristic of the integrated TPS: track i reads the angle
    #: ``tpsI_gain * seen + tpsI_offset_deg`` (seen: the valve angle from the closed stop plus the
    #: common angle noise), then its nominal transfer (dbc.transfer.tps_voltages) and the ADC.
    #: 1 and 0 are a perfect sensor (the ECU decodes with the nominal characteristic, as a real
    #: ECU without an end-of-line learn does). The production figures are in bench/variants.py
    #: and plant/sensors.py.
    tps1_gain: float = 1.0
    tps1_offset_deg: float = 0.0
    tps2_gain: float = 1.0
    tps2_offset_deg: float = 0.0
    #: Coloured (first-order Gauss-Markov) part of the common TPS angle noise, next to the white
    #: one: RMS (deg; 0 = none) and correlation time (s). See plant.noise.GaussMarkovNoise.
    tps_gm_rms_deg: float = 0.0
    tps_gm_tau_s: float = 0.1

    # --- added: load and numerics ---------------------------------------------------------
    #: Airflow torque T_d on the valve, N m, constant (Eq. 3; positive closes the valve).
    airflow_torque_Nm: float = 0.0
    #: Integration substep of the hybrid model, s (<= MAX_SUBSTEP_S).
    substep_s: float = 1e-4

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.type in ("bool", bool):
                if not isinstance(value, bool):
                    raise ValueError(f"plant parameter {f.name} must be a bool, got {value!r}")
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"plant parameter {f.name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"plant parameter {f.name} must be finite, got {value!r}")
        positive = ("kt", "Ra", "n", "J", "supply_V", "pwm_hz", "substep_s")
        non_negative = ("kb", "ksp", "TLH", "Fs", "B", "backlash_deg")
        for name in positive:
            if getattr(self, name) <= 0.0:
                raise ValueError(f"plant parameter {name} must be > 0, got {getattr(self, name)}")
        for name in non_negative:
            if getattr(self, name) < 0.0:
                raise ValueError(f"plant parameter {name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 < self.motor_inertia_share < 1.0:
            raise ValueError("plant parameter motor_inertia_share must be in (0, 1) "
                             f"(both sides need inertia), got {self.motor_inertia_share}")
        if not 0.0 <= self.motor_damping_share <= 1.0:
            raise ValueError("plant parameter motor_damping_share must be in [0, 1], "
                             f"got {self.motor_damping_share}")
        if self.stiction_ratio < 1.0:
            raise ValueError("plant parameter stiction_ratio must be >= 1, "
                             f"got {self.stiction_ratio}")
        if not 0.0 <= self.stop_restitution <= 1.0:
            raise ValueError("plant parameter stop_restitution must be in [0, 1], "
                             f"got {self.stop_restitution}")
        if not 0.0 < self.duty_limit <= 1.0:
            raise ValueError("plant parameter duty_limit must be in (0, 1], "
                             f"got {self.duty_limit}")
        for track in (1, 2):
            gain = getattr(self, f"tps{track}_gain")
            offset = getattr(self, f"tps{track}_offset_deg")
            if not 0.8 <= gain <= 1.2:
                raise ValueError(f"plant parameter tps{track}_gain must be within 0.8..1.2 "
                                 f"(a sensor, not a different one), got {gain}")
            if abs(offset) > 10.0:
                raise ValueError(f"plant parameter tps{track}_offset_deg must be within +-10 deg, "
                                 f"got {offset}")
        if self.tps_gm_rms_deg < 0.0:
            raise ValueError(f"plant parameter tps_gm_rms_deg must be >= 0, got {self.tps_gm_rms_deg}")
        if self.tps_gm_tau_s <= 0.0:
            raise ValueError(f"plant parameter tps_gm_tau_s must be > 0, got {self.tps_gm_tau_s}")
        if self.substep_s > MAX_SUBSTEP_S:
            raise ValueError(f"plant parameter substep_s must be <= {MAX_SUBSTEP_S} s, "
                             f"got {self.substep_s}")
        if self.substep_s < MIN_SUBSTEP_S:
            raise ValueError(f"plant parameter substep_s must be >= {MIN_SUBSTEP_S} s (10,000 substeps a "
                             f"1 ms tick), got {self.substep_s}")
        if self.pwm_hz > MAX_PWM_HZ:
            raise ValueError(f"plant parameter pwm_hz must be <= {MAX_PWM_HZ:g} Hz, got {self.pwm_hz:g}")
        if not self.closed_deg < self.wide_open_deg:
            raise ValueError("plant parameters need closed_deg < wide_open_deg, "
                             f"got {self.closed_deg} and {self.wide_open_deg}")
        if not self.closed_deg <= self.theta0_deg <= self.wide_open_deg:
            raise ValueError(f"plant parameter theta0_deg={self.theta0_deg} lies outside the "
                             f"stops [{self.closed_deg}, {self.wide_open_deg}]")
        if self.backlash_deg >= self.wide_open_deg - self.closed_deg:
            raise ValueError(f"plant parameter backlash_deg={self.backlash_deg} is larger than "
                             "the travel")

    # --- overrides (the CLI's --plant-set NAME=VALUE) -------------------------------------
    @classmethod
    def names(cls) -> tuple[str, ...]:
        """All parameter names, in declaration order."""
        return tuple(f.name for f in dataclasses.fields(cls))

    def with_overrides(self, overrides: Mapping[str, object] | Iterable[str]) -> ThrottleParams:
        """A copy with some parameters replaced (validated like the constructor).

        ``overrides`` is a mapping ``{name: value}`` or an iterable of ``"name=value"``
        strings (as given by ``--plant-set``). Values may be strings; they are converted to
        float, or to bool for ``pwm_ripple`` (1/0, true/false, yes/no, on/off). Raises
        ValueError with a one-line message for an unknown name or a bad value.
        """
        if isinstance(overrides, str):
            overrides = [overrides]
        if isinstance(overrides, Mapping):
            items = list(overrides.items())
        else:
            items = []
            for text in overrides:
                if not isinstance(text, str) or "=" not in text:
                    raise ValueError(f"plant override {text!r} is not of the form NAME=VALUE")
                name, _, value = text.partition("=")
                items.append((name.strip(), value.strip()))
        types = {f.name: f.type for f in dataclasses.fields(self)}
        changes: dict[str, object] = {}
        for name, value in items:
            if name not in types:
                raise ValueError(f"unknown plant parameter {name!r}; valid: {', '.join(types)}")
            changes[name] = _convert(name, value, types[name] in ("bool", bool))
        return dataclasses.replace(self, **changes)

    # --- derived quantities (valve side unless stated) ------------------------------------
    @property
    def theta0_rad(self) -> float:
        return math.radians(self.theta0_deg)

    @property
    def backlash_rad(self) -> float:
        return math.radians(self.backlash_deg)

    @property
    def closed_rad(self) -> float:
        return math.radians(self.closed_deg)

    @property
    def wide_open_rad(self) -> float:
        return math.radians(self.wide_open_deg)

    @property
    def J_motor(self) -> float:
        """Motor rotor inertia reflected to the valve, n^2 Jm (kg m^2)."""
        return self.motor_inertia_share * self.J

    @property
    def J_valve(self) -> float:
        """Valve plate and shaft inertia Jg = J - n^2 Jm (kg m^2)."""
        return self.J - self.J_motor

    @property
    def Jm_rotor(self) -> float:
        """The motor's own rotor inertia Jm (kg m^2, motor side)."""
        return self.J_motor / self.n ** 2

    @property
    def B_motor(self) -> float:
        """Motor mechanical damping reflected to the valve, n^2 Bm (N m s/rad)."""
        return self.motor_damping_share * self.B

    @property
    def B_valve(self) -> float:
        """Valve-side mechanical damping Bt = B - n^2 Bm (N m s/rad)."""
        return self.B - self.B_motor

    @property
    def B_emf(self) -> float:
        """Back-EMF damping at the valve, n^2 kb kt / Ra (N m s/rad); only with the bridge on."""
        return self.n ** 2 * self.kb * self.kt / self.Ra

    @property
    def torque_per_volt(self) -> float:
        """Stall torque at the valve per armature volt, n kt / Ra (N m/V)."""
        return self.n * self.kt / self.Ra

    @property
    def alpha(self) -> float:
        """Eq. 9: alpha = (n^2 kb kt / Ra + B) / J (1/s)."""
        return (self.B_emf + self.B) / self.J

    @property
    def b(self) -> float:
        """Eq. 9's input gain b = n kt / (J Ra) (rad/s^2 per V)."""
        return self.torque_per_volt / self.J

    @property
    def breakaway_Nm(self) -> float:
        """Static friction torque stiction_ratio * Fs (N m)."""
        return self.stiction_ratio * self.Fs

    @property
    def max_voltage(self) -> float:
        """Largest armature voltage the bridge applies at nominal supply, duty_limit * supply_V."""
        return self.duty_limit * self.supply_V

    @property
    def pwm_period_s(self) -> float:
        return 1.0 / self.pwm_hz


def _convert(name: str, value: object, is_bool: bool) -> object:
    if is_bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, (int, float)) and value in (0, 1):
            return bool(value)
        if isinstance(value, str) and value.strip().lower() in _TRUE | _FALSE:
            return value.strip().lower() in _TRUE
        raise ValueError(f"bad value for plant parameter {name}: {value!r} (expected a bool: "
                         "1/0, true/false, yes/no, on/off)")
    if isinstance(value, bool):
        raise ValueError(f"bad value for plant parameter {name}: {value!r} (expected a number)")
    try:
        result = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ValueError(f"bad value for plant parameter {name}: {value!r} "
                         "(expected a number)") from None
    if not math.isfinite(result):
        raise ValueError(f"bad value for plant parameter {name}: {value!r} (not finite)")
    return result
