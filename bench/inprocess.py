"""The same run in one process, without a bus: PlantSim and EcuCore exchanging the same frames.

Every frame is still encoded and decoded with the DBC codec (E2E counter and CRC included) and
authenticated as the nodes do it (dbc.secoc: the plant's endpoint protects the sensor frames
and verifies the commands, the ECU's the other way round, after the same freshness
synchronisation exchange); only the bus is missing. This is the reference the bus runs are compared with: the lockstep
protocol over a real bus must give identical results, and the speed ratio between the two
shows what the bus costs.
"""

from __future__ import annotations

import math
import time

import numpy as np

import dbc
from bench.logs import RunLog, demand_on_steps
from bench.paper import with_protocol
from dbc import secoc
from dbc.codec import Codec
from dbc.transfer import tps_angles_deg
from ecu import calibration
from ecu.controllers import make
from ecu.node import EcuCore
from plant import units
from plant.node import PlantSim
from plant.params import ThrottleParams
from plant.scenarios import Scenario


def simulate(controller: str, scenario: Scenario, seed: int = 0, noise: str = "bimodal",
             noise_rms_deg: float = 1.0, plant_set: dict | None = None, ecu_set: dict | None = None,
             latency_s: float = 2.5e-4, codec: Codec | None = None,
             plant: str | ThrottleParams | units.Plant | None = None,
             key: bytes = secoc.DEV_KEY) -> tuple[RunLog, float]:
    """Run ``controller`` on ``scenario`` in lockstep in this process. Returns (log, wall seconds).

    ``plant``: a plant name or file (plant.units; default the bench unit) or ThrottleParams;
    ``plant_set`` overrides parameters on top of it (a sweep variant: ``plant="nominal"``,
    ``plant_set=variant.plant``). Every frame is authenticated with ``key`` (SecOC), as on the bus."""
    codec = codec or Codec(dbc.load())
    ecu_set = with_protocol(controller, scenario.name, ecu_set)
    cal = calibration.load(overrides=ecu_set)
    dt = float(cal["actuator"]["control_period_s"])
    core, plant_ep = secured_pair(codec, cal, make(controller, cal, dt), key)
    cmd_id = codec.spec(dbc.MOTOR_CMD).frame_id
    sim = PlantSim(scenario, units.load(plant).params.with_overrides(plant_set or {}), seed=seed, noise=noise,
                   noise_rms_deg=noise_rms_deg, dt=dt)
    counters: dict[str, int] = {}
    n = sim.n_ticks
    rows = np.full((n, 10), np.nan)
    pedal_k, pedal_v = [], []               # the ETC_PEDAL frames: step sent, APP1 as decoded
    start = time.perf_counter()
    for k in range(n):
        true_deg = velocity = raw = math.nan
        cmd = status = None
        for name, signals in sim.frames(k):
            if name in (dbc.TRUTH, dbc.TPS):
                c = k & 0xF             # as the plant node does: TRUTH and TPS count ticks
            else:
                c = counters.get(name, 0)
                counters[name] = (c + 1) & 0xF
            spec = codec.spec(name)
            data = plant_ep.protect(spec.frame_id, codec.encode(name, signals, c))
            if name == dbc.TRUTH:
                _, v = codec.decode(spec.frame_id, data)
                true_deg = v["TrueAngle_deg"]
                continue
            if name == dbc.TPS:
                _, v = codec.decode(spec.frame_id, data)
                raw = 0.5 * sum(tps_angles_deg(v["TPS1_Voltage"], v["TPS2_Voltage"]))
            elif name == dbc.PEDAL:
                _, v = codec.decode(spec.frame_id, data)
                pedal_k.append(k)
                pedal_v.append(v["APP1_Voltage"])
            for out_name, out_signals, oc in core.handle(spec.frame_id, data):
                out_spec = codec.spec(out_name)
                out_data = core.encode(out_name, out_signals, oc)
                if out_spec.frame_id == cmd_id and plant_ep.verify(cmd_id, out_data) != secoc.OK:
                    raise RuntimeError("the plant could not verify the ECU's command")
                _, decoded = codec.decode(out_spec.frame_id, out_data)
                if out_name == dbc.STATUS:
                    status = decoded
                else:
                    cmd = decoded
        sim.advance(latency_s)
        if cmd is not None:
            sim.command(cmd)
        sim.advance(dt - latency_s)
        if status is not None:
            rows[k] = (k * dt, true_deg, status["TargetAngle_deg"], status["EstimatedAngle_deg"], raw,
                       velocity, status["GainK1"], status["GainK2"], status["EcuState"],
                       cmd["DutyCycle_pct"] if cmd else math.nan)
    wall = time.perf_counter() - start
    kept = ~np.isnan(rows[:, 0])
    rows = rows[kept]
    demand = demand_on_steps(pedal_k, pedal_v, np.nonzero(kept)[0]) if pedal_k else None
    return RunLog(*(rows[:, i] for i in range(10)), frames=0, demand_deg=demand), wall


def secured_pair(codec: Codec, cal, controller, key: bytes = secoc.DEV_KEY) -> tuple[EcuCore, secoc.Endpoint]:
    """An EcuCore and the plant's SecOC endpoint on ``key``, their freshness synchronised by the
    same request/response frames the nodes exchange on the bus (plant first, then the ECU)."""
    core = EcuCore(codec, cal, controller, secoc=secoc.Endpoint(codec, key, "ECU"))
    plant = secoc.Endpoint(codec, key, "PLANT")
    core.start_sync(None)                                  # both start: each asks for its streams
    queue = [("plant", f) for f in plant.requests(None)] + [("ecu", f) for f in core.take_sync()]
    while queue:
        source, (fid, data) = queue.pop(0)
        if source == "plant":
            core.handle(fid, data)
            queue += [("ecu", f) for f in core.take_sync()]
        else:
            queue += [("plant", f) for f in plant.on_sync(fid, data)]
    if not (plant.synced and core.secoc.synced):
        raise RuntimeError("SecOC freshness synchronisation failed")
    return core, plant
