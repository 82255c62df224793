"""Backstepping control (paper section 3.2, Eqs. 15-24) and the four controllers built on it.

The law, re-derived against the model of Eq. 9 (EQUATIONS.md, "Backstepping"):

    eps1 = x1 - theta_r                                  (15)
    x2d  = -k1 eps1 + theta_r'                           (18)
    eps2 = x2 - x2d = x2 + k1 eps1 - theta_r'            (19)
    V2'  = -k1 eps1^2 + eps2 [ (1 - ksp/J) x1 + (k1 - alpha) x2 - theta_r - k1 theta_r'
                               - theta_r'' + beta + b u ]                     (21)
    u    = (1/b) [ (ksp/J - 1 - k1 k2) x1 + (alpha - k1 - k2) x2 - beta
                   + (1 + k1 k2) theta_r + (k1 + k2) theta_r' + theta_r'' ]   (24)

with b = n kt / (J Ra). Eq. 24 is correct as printed once its lost minus signs are restored;
substituting it into Eq. 9 gives the error dynamics

    eps1' = -k1 eps1 + eps2,    eps2' = -eps1 - k2 eps2 + D                  (25)-(26)

i.e. the matrix [[-k1, 1], [-1, -k2]] (the printed [[-k1, 1], [1, k2]] lost its signs), Hurwitz
for k1, k2 > 0 (tests/test_backstepping.py checks this on the model).

Three corrections for an implementation that sees x1 and x2 only through estimates, each a
calibration choice (``friction_sign``, ``friction_band_rad_s``, ``detent_sign``,
``detent_band_deg``):

* beta contains Fs sgn(x2) and TLH sgn(x1 - theta0). With an estimated velocity, sgn(x2_hat)
  flips with the estimate's noise at rest and kicks u by 2 Fs Ra/(n kt) = 1.7 V; worse, at rest
  sgn(0) = 0 leaves the friction uncompensated, so the valve sticks until the error terms alone
  exceed Fs: with k1 k2 ~ 3150 that is an error of about 2.4 deg (the "piecewise constant error
  component typically due to friction" of section 4.3). ``friction_sign = "desired"`` takes the
  sign of the desired velocity x2d of Eq. 18 instead (friction compensation by the commanded
  motion, as in Canudas de Wit's friction compensators), which breaks the valve free as soon as
  there is an error; ``"estimate"`` keeps the printed sgn(x2). Either sign passes through a
  boundary layer sat(v / friction_band_rad_s) (0 = the bare sign function).
* sgn(x1 - theta0) likewise passes through a boundary layer, sat(. / detent_band).
* The same argument holds for the limp-home detent: the offset torque TLH sgn(theta - theta0)
  points towards theta0 from both sides, so theta0 is a V-shaped well. With the printed
  sgn(x1 - theta0) the compensation is zero exactly where the valve sits in the well (x1 =
  theta0, within the band and the estimate's noise), so a valve leaving the limp-home position
  hangs there until the error terms alone exceed TLH: 50 ms and 1.6 deg on test 1's first ramp
  with ``sbcklf``. ``detent_sign = "target"`` takes the side of theta0 from the target,
  sat((theta_r - theta0) / detent_band), the detent feedforward fuzzy-pid-ff uses: the
  compensation already points over the well when the target has left it. ``"estimate"`` keeps
  the printed sgn(x1 - theta0). What each choice scores: docs/interpretations.md.

All three are exact (the printed law) with bands of 0, ``friction_sign = "estimate"`` and
``detent_sign = "estimate"``.

Velocity: the law needs x2. ``bc`` and ``stbc`` (no filter) differentiate the raw measurement
through a first-order low-pass (``velocity_filter_hz``); ``kf-stbc`` and ``sbcklf`` take x1 and
x2 from their filters.

Saturation and anti-windup: the law has no integrator to wind up; the step clips u to the
supply, and the Kalman filter of ``kf-stbc`` is predicted with the clipped (applied) voltage.

The per-step maths (the law, the gains, the raw measurement's velocity, the supply limit) is
the kernels' of ecu/control/kernels.py, which ecu/fast.py's sweeps call too; the classes here
build the kernels' records from the calibration and keep the public state for the node.
"""

from __future__ import annotations

import math

import numpy as np

from ecu.calibration import Calibration, section
from ecu.control.kernels import LAW, backstepping_step, gain_lookup, law_voltage, raw_backstepping_step
from ecu.control.base import NO_MAP, Controller, KernelData, control_record, lowpass_coefficient, params
from ecu.estimation import fields, record
from ecu.estimation.klf_kernels import INPUT_MODEL
from ecu.estimation.klf_kernels import model_acceleration as kernel_model_acceleration
from ecu.control.fuzzy import FuzzyTuner, FuzzyTunerConfig
from ecu.estimation.kalman import KFConfig, StandardKalmanFilter
from ecu.estimation.klf import KalmanLikeFilter, KLFConfig
from ecu.model import NominalModel
from ecu.numerics import sat

__all__ = ["sat", "input_model", "model_acceleration", "nominal_model", "law_record", "law_constants",
           "BacksteppingLaw", "law_from", "fuzzy_config", "BcController", "StbcController",
           "KfStbcController", "SbcklfController", "SbcklfMaController", "klf_config", "kf_config"]

FRICTION_SIGNS = ("desired", "estimate")
DETENT_SIGNS = ("target", "estimate")


def input_model(law: "BacksteppingLaw | np.ndarray") -> np.ndarray:
    """The nominal model of ``law`` (a law or its :data:`ecu.control.kernels.LAW` record) as the
    model-aided KLF's input model (the record of :data:`ecu.estimation.klf_kernels.INPUT_MODEL`)."""
    m = record(INPUT_MODEL)
    k, c = fields(m), fields(law.c if isinstance(law, BacksteppingLaw) else law)
    k.spring, k.alpha, k.spring_offset, k.detent = c.spring, c.alpha, c.spring_offset, c.detent
    k.theta0, k.detent_band, k.inv_b, k.friction = c.theta0, c.detent_band, c.inv_b, c.friction
    return m


def model_acceleration(law: "BacksteppingLaw", x1: float, x2: float, u: float, dt: float) -> float:
    """The mean acceleration (rad/s^2) of Eq. 9's valve over one period dt from velocity x2 at
    angle x1 under the armature voltage u, with Coulomb friction and stiction (the model-aided
    KLF's input, ``[klf] model_input``): :func:`ecu.estimation.klf_kernels.model_acceleration`
    on the law's model, which the filter calls itself every step (``KalmanLikeFilter.step_input``).

    a0 = -ksp/J x1 - alpha x2 + ksp theta0 / J - TLH/J sat((x1 - theta0) / detent_band) + b u is
    the acceleration without friction, F = Fs / J; moving, friction opposes the motion and may
    stop the valve within the period, at rest it holds the valve while |a0| <= F. The result is
    continuous in x2 (x2 -> 0 from either side gives the at-rest value), so the velocity update
    cannot chatter at rest; the bare sgn(x2) of Eq. 9 would switch a by 2 F = 270 rad/s^2 on the
    sign of an estimate's noise, and a boundary layer of 0.06 rad/s makes the update unstable
    (slope F dt / band > 2).
    """
    return kernel_model_acceleration(input_model(law), float(x1), float(x2), float(u), float(dt))


def nominal_model(cal: Calibration) -> NominalModel:
    return NominalModel().with_overrides(dict(section(cal, "model")))


def law_record(model: NominalModel, friction_sign: str = "desired", friction_band_rad_s: float = 0.0,
               detent_band_rad: float = 0.0, detent_sign: str = "estimate") -> np.ndarray:
    """The constants of Eq. 24 on ``model`` with the three documented corrections: the record
    (:data:`ecu.control.kernels.LAW`) that :func:`ecu.control.kernels.law_voltage` takes."""
    if friction_sign not in FRICTION_SIGNS:
        raise ValueError(f"friction_sign must be one of {', '.join(FRICTION_SIGNS)}, got {friction_sign!r}")
    if detent_sign not in DETENT_SIGNS:
        raise ValueError(f"detent_sign must be one of {', '.join(DETENT_SIGNS)}, got {detent_sign!r}")
    if friction_band_rad_s < 0 or detent_band_rad < 0:
        raise ValueError("friction and detent bands must be >= 0")
    c = record(LAW)
    k = fields(c)
    k.inv_b = 1.0 / model.b                     # J Ra / (n kt), V per rad/s^2
    k.spring = model.spring_rate                # ksp / J
    k.alpha = model.alpha
    k.theta0 = model.theta0
    k.spring_offset = model.ksp * model.theta0 / model.J
    k.friction = model.Fs / model.J
    k.detent = model.TLH / model.J
    k.use_desired = int(friction_sign == "desired")
    k.friction_band = friction_band_rad_s
    k.detent_band = detent_band_rad
    k.detent_from_target = int(detent_sign == "target")
    return c


class BacksteppingLaw:
    """Eq. 24 on the nominal model, with the three documented corrections: the kernel
    :func:`ecu.control.kernels.law_voltage` on the record :attr:`c` (:func:`law_record`)."""

    def __init__(self, model: NominalModel, friction_sign: str = "desired",
                 friction_band_rad_s: float = 0.0, detent_band_rad: float = 0.0,
                 detent_sign: str = "estimate"):
        self.c = law_record(model, friction_sign, friction_band_rad_s, detent_band_rad, detent_sign)
        self.model = model

    def voltage(self, k1: float, k2: float, x1: float, x2: float,
                r: float, dr: float, ddr: float) -> float:
        """u of Eq. 24 (volts, before saturation)."""
        return law_voltage(self.c, k1, k2, x1, x2, r, dr, ddr, 0.0)


def _law_args(cal: Calibration, name: str) -> tuple:
    p = params(cal, name, ("friction_sign", "friction_band_rad_s", "detent_sign", "detent_band_deg"))
    return (nominal_model(cal), str(p["friction_sign"]), float(p["friction_band_rad_s"]),
            math.radians(float(p["detent_band_deg"])), str(p["detent_sign"]))


def law_from(cal: Calibration, name: str) -> BacksteppingLaw:
    """The law with the corrections the calibration section ``name`` chooses."""
    return BacksteppingLaw(*_law_args(cal, name))


def law_constants(cal: Calibration, name: str) -> np.ndarray:
    """The :data:`ecu.control.kernels.LAW` record of the law that section ``name`` chooses."""
    return law_record(*_law_args(cal, name))


def fuzzy_config(cal: Calibration, name: str) -> FuzzyTunerConfig:
    """The fuzzy tuner of a self-tuning controller from its calibration section ``name``."""
    return FuzzyTunerConfig.from_section(name, section(cal, name), {
        "e1_range_deg": "fuzzy_e1_range_deg", "de1_range_deg_s": "fuzzy_de1_range_deg_s",
        "k1_peaks": "fuzzy_k1_peaks", "k2_peaks": "fuzzy_k2_peaks"})


class _Backstepping(Controller):
    """Common part: the law's record (Eq. 24) and the step on the states a filter gives
    (:func:`ecu.control.kernels.backstepping_step`); bc and stbc take the states from the raw
    measurement (:func:`ecu.control.kernels.raw_backstepping_step`: x1 = z, x2 its low-passed
    finite difference at ``velocity_filter_hz``)."""

    #: fuzzy gains from the map (stbc and on) or fixed k1, k2 (bc)
    tuned: bool = True

    @classmethod
    def kernel_data(cls, cal: Calibration, dt: float, gain_map: bool = True) -> KernelData:
        sec = section(cal, cls.name)
        values = dict(a=lowpass_coefficient(float(sec["velocity_filter_hz"]), dt), tuned=int(cls.tuned))
        gmap = NO_MAP
        if cls.tuned:
            config = fuzzy_config(cal, cls.name)
            if gain_map:
                gmap = FuzzyTuner(config).gain_map().data
        else:
            values.update(k1=float(sec["k1"]), k2=float(sec["k2"]))
            if values["k1"] <= 0 or values["k2"] <= 0:
                raise ValueError(f"{cls.name}: k1 and k2 must be positive (Eqs. 25-26 are Hurwitz only then)")
        values.update(cls._more_constants(cal))
        return KernelData(control_record(cal, cls.name, dt, **values), law_constants(cal, cls.name), gmap)

    @classmethod
    def _more_constants(cls, cal: Calibration) -> dict:
        return {}

    def __init__(self, cal: Calibration, dt: float):
        super().__init__(cal, dt)
        self.sec = section(cal, self.name)
        self.law = law_from(cal, self.name)
        m = self.data.gmap
        self._map = (self.data.law, m.c, m.k1, m.k2)
        if self.tuned:
            self.k1, self.k2 = gain_lookup(m.c, m.k1, m.k2, 0.0, 0.0)

    def states(self, z: float) -> tuple[float, float]:
        raise NotImplementedError

    def _gains(self, k1: float, k2: float) -> None:
        """The gains the kernel applied (times ``gain_scale``): a self-tuning law keeps the
        map's (it looks them up afresh every step), a fixed-gain one its calibrated k1, k2, the
        kernel's input at the next step (storing the scaled ones would compound the scale)."""
        if self.tuned:
            self.k1, self.k2 = k1, k2

    def disturbance(self) -> float:
        """The filter's estimate of the lumped input disturbance (rad/s^2) the law may cancel
        (``disturbance_compensation``); 0 without a disturbance observer."""
        return 0.0

    def step(self, z, r, dr, ddr, supply_V):
        x1, x2 = self.states(z)
        self.estimate, self.velocity = x1, x2
        law, g, t1, t2 = self._map
        u, k1, k2 = backstepping_step(self.c, law, g, t1, t2, self.s, self.gain_scale, self.k1,
                                      self.k2, x1, x2, self.disturbance(), r, dr, ddr, supply_V)
        self._gains(k1, k2)
        if k1 != k1 and self.tuned:             # the map's grids are finite: a NaN input, as GainMap.lookup
            raise ValueError(f"{self.name}: gain map lookup at a NaN input (x1 {x1!r}, r {r!r}, x2 {x2!r}, dr {dr!r})")
        self.u = u
        return u


class _RawBackstepping(_Backstepping):
    """bc and stbc: the states from the raw measurement, in the same kernel as the law."""

    def step(self, z, r, dr, ddr, supply_V):
        law, g, t1, t2 = self._map
        u, self.velocity, k1, k2 = raw_backstepping_step(
            self.c, law, g, t1, t2, self.s, self.gain_scale, self.k1, self.k2, z, r, dr, ddr, supply_V)
        self._gains(k1, k2)
        if k1 != k1 and self.tuned:             # as GainMap.lookup
            raise ValueError(f"{self.name}: gain map lookup at a NaN input (z {z!r}, r {r!r}, dr {dr!r})")
        self.estimate = z
        self.u = u
        return u


class BcController(_RawBackstepping):
    """Traditional backstepping: fixed k1, k2, raw measurement."""

    name = "bc"
    sections = ("bc",)
    live_parameters = ("k1", "k2")
    tuned = False

    def __init__(self, cal: Calibration, dt: float):
        super().__init__(cal, dt)
        self.k1, self.k2 = float(self.sec["k1"]), float(self.sec["k2"])


class StbcController(_RawBackstepping):
    """Self-tuning backstepping: fuzzy k1, k2 from (e1, de1), raw measurement."""

    name = "stbc"
    sections = ("stbc",)

    def __init__(self, cal: Calibration, dt: float):
        super().__init__(cal, dt)
        self.tuner = FuzzyTuner(fuzzy_config(cal, self.name))


def klf_config(cal: Calibration, dt: float, name: str = "klf") -> KLFConfig:
    """The Kalman-like filter's settings from the calibration section ``name`` ([klf] for
    sbcklf, [klf-ma] for sbcklf-ma)."""
    p = section(cal, name)
    if float(p["N"]) != int(p["N"]):
        raise ValueError(f"{name}.N must be a whole number of cells, got {p['N']!r}")
    return KLFConfig(N=int(p["N"]), cell_width_deg=float(p["cell_width_deg"]),
                     R=math.radians(float(p["noise_rms_deg"])) ** 2, accel_psd=float(p["accel_psd"]),
                     motion_model=bool(p["motion_model"]), projection=str(p["projection"]), dt=dt,
                     disturbance_psd=float(p.get("disturbance_psd", 0.0)),
                     travel_min_deg=float(section(cal, "sensing")["closed_deg"]),
                     travel_max_deg=float(section(cal, "sensing")["wide_open_deg"]))


def kf_config(cal: Calibration, dt: float) -> KFConfig:
    """The standard Kalman filter's settings from the calibration's [kf] section."""
    p = section(cal, "kf")
    return KFConfig(R=math.radians(float(p["noise_rms_deg"])) ** 2, accel_psd=float(p["accel_psd"]),
                    dt=dt, use_beta=bool(p["use_beta"]))


class KfStbcController(_Backstepping):
    """Kalman filter + self-tuning backstepping: x1, x2 from the standard KF (ecu/estimation/kalman.py),
    predicted with the voltage the previous step applied (after saturation)."""

    name = "kf-stbc"
    sections = ("kf-stbc", "kf")

    @classmethod
    def check(cls, cal: Calibration, dt: float) -> None:
        super().check(cal, dt)
        kf_config(cal, dt)

    def __init__(self, cal: Calibration, dt: float):
        super().__init__(cal, dt)
        self.tuner = FuzzyTuner(fuzzy_config(cal, self.name))
        self.kf = StandardKalmanFilter(kf_config(cal, dt), nominal_model(cal))
        self.states = self._kf_states

    def reset(self, angle: float) -> None:
        super().reset(angle)
        self.kf.reset(angle)

    def _kf_states(self, z: float) -> tuple[float, float]:
        return self.kf.step(z, self.u)


class SbcklfController(_Backstepping):
    """SBCKLF as the paper prints it: x1, x2 from the Kalman-like filter (ecu/estimation/klf.py, Eqs.
    10-14), fuzzy k1, k2 (Tables 2-3, Eq. 37), the backstepping law of Eq. 24.

    The paper's section 3.1 (difference 1 from the Kalman filter): the control input does not
    affect the KLF's state, so [klf] ``model_input = false``: phi is the valve's motion model
    (constant velocity plus the matched random walk) and nothing else. The law takes both
    reference derivatives, as Eq. 24 prints it; Remark 5 (the trapezium's derivative
    "considered to be 0") is a property of the paper's test 1, which an ECU cannot recognise,
    so the bench applies it there (bench.paper.protocol: ``reference_feedforward = "first"``).
    The corrections are the law's documented ones (module docstring: the restored signs,
    friction and detent signs with their boundary layers), where the paper is silent or wrong.
    The friction sign is a departure from the printed beta of Eq. 9 in Eq. 24, not a detail
    (``friction_sign = "estimate"`` is the printed sgn(x2); docs/interpretations.md, "The
    friction's sign", scores both, each with gains tuned for it).
    """

    name = "sbcklf"
    #: the calibration section of the filter
    klf_section = "klf"
    sections = ("sbcklf", "klf")

    @classmethod
    def check(cls, cal: Calibration, dt: float) -> None:
        super().check(cal, dt)
        klf_config(cal, dt, cls.klf_section)

    @classmethod
    def _more_constants(cls, cal: Calibration) -> dict:
        return {"model_input": int(bool(section(cal, cls.klf_section)["model_input"])),
                "disturbance_compensation": int(bool(section(cal, cls.name).get("disturbance_compensation", False)))}

    def __init__(self, cal: Calibration, dt: float):
        super().__init__(cal, dt)
        self.tuner = FuzzyTuner(fuzzy_config(cal, self.name))
        self.model_input = bool(section(cal, self.klf_section)["model_input"])
        self.klf = KalmanLikeFilter(klf_config(cal, dt, self.klf_section),
                                    input_model(self.law) if self.model_input else None)
        self.states = self._aided_states if self.model_input else self.klf.step
        self._d = 0.0                         # the filter's disturbance estimate, rad/s^2
        if self.model_input:
            self.disturbance = self._klf_disturbance

    def _aided_states(self, z: float) -> tuple[float, float]:
        # the known acceleration of Eq. 9 at the last estimate under the voltage applied last
        x1, x2, self._d = self.klf.step_input(z, self.u)
        return x1, x2

    def _klf_disturbance(self) -> float:
        return self._d

    def reset(self, angle: float) -> None:
        super().reset(angle)
        self.klf.reset(angle)
        self._d = 0.0


class SbcklfMaController(SbcklfController):
    """This project's variant of SBCKLF (not the paper's algorithm): the model-aided KLF.

    [klf-ma] ``model_input = true``: the filter's motion model carries the acceleration the
    nominal model (Eq. 9) gives over the coming period at the last estimate (x1, x2) and the
    voltage applied last (after saturation), :func:`model_acceleration`; phi becomes phi(u), a
    controlled Markov chain, so the KLF knows what the Kalman filter of ``kf-stbc`` knows
    (model and applied voltage). The reference derivatives are always fed forward. Gains in
    [sbcklf-ma], tuned by the same procedure and budget as every controller.

    A unit is never its model. [klf-ma] ``disturbance_psd`` > 0 adds a disturbance observer:
    the filter estimates the lumped input disturbance d (rad/s^2: the spring, limp-home,
    friction, damping and motor-constant errors of the unit, where u enters Eq. 9) as a random
    walk beside the angle and velocity (ecu/estimation/klf.py, "Disturbance observer"), and with
    [sbcklf-ma] ``disturbance_compensation`` the law cancels it, u of Eq. 24 with beta + d
    (ecu/control/kernels.py ``backstepping_step``): the model-aided prediction follows the valve,
    not the model, and a steady model error leaves no steady error. (Integral backstepping was
    measured as the alternative and dropped: README, "What to expect".)
    """

    name = "sbcklf-ma"
    klf_section = "klf-ma"
    sections = ("sbcklf-ma", "klf-ma")
