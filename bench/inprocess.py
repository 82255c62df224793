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
from collections.abc import Callable, Iterator
from typing import NamedTuple

import numpy as np

import dbc
from bench.logs import RunLog, demand_on_steps
from bench.paper import with_protocol
from dbc import secoc
from dbc.codec import Codec, FrameError
from dbc.transfer import tps_angles_deg
from ecu import calibration
from ecu.control.registry import make
from ecu.node import EcuCore
from plant import units
from plant.node import PlantFrames, PlantSim
from plant.params import ThrottleParams
from plant.scenarios import Scenario


#: When the command of a tick reaches the plant, after its sensor frames (the bus runs' default).
LATENCY_S = 2.5e-4


class Tick(NamedTuple):
    """One lockstep tick as the bus would carry it: the true angle and the raw sensor angle the
    plant sent (both decoded from their frames), APP1 of the tick's ETC_PEDAL frame (NaN
    without one), and the ECU's answer decoded (None where it did not answer)."""
    k: int
    true_deg: float
    raw_deg: float
    app1_V: float
    status: dict | None
    cmd: dict | None
    tps_ns: int = 0          # with a timer: the time ``core.handle`` took for the ETC_TPS frame


def lockstep(core: EcuCore, sim: PlantSim, codec: Codec, plant_ep: secoc.Endpoint | None = None,
             latency_s: float = LATENCY_S, before: Callable[[int, EcuCore], None] | None = None,
             timer: Callable[[], int] | None = None) -> Iterator[Tick]:
    """The one in-process lockstep loop: each tick the plant's frames (plant.node.PlantFrames:
    counters, E2E, SecOC with ``plant_ep``, the injected CRC fault) go through ``core.handle``;
    its answers are encoded and decoded as on the bus (the command verified by the plant's
    endpoint); the plant holds the command from ``latency_s`` after the tick. ``before(k, core)``
    runs before tick k's frames (a test's intervention); ``timer`` (a ns clock such as
    ``time.perf_counter_ns``) times the ECU's handling of each ETC_TPS frame. Yields a
    :class:`Tick` per tick."""
    tx = PlantFrames(sim, codec, plant_ep)
    truth_id, tps_id, pedal_id, cmd_id = (codec.spec(n).frame_id for n in (dbc.TRUTH, dbc.TPS, dbc.PEDAL, dbc.MOTOR_CMD))
    dt = sim.dt
    for k in range(sim.n_ticks):
        if before is not None:
            before(k, core)
        true_deg = raw = app1 = math.nan
        cmd = status = None
        tps_ns = 0
        for msg in tx.encode(k):
            fid, data = msg.arbitration_id, bytes(msg.data)
            if fid == truth_id:
                true_deg = codec.decode(fid, data)[1]["TrueAngle_deg"]
                continue
            if fid == tps_id or fid == pedal_id:
                try:
                    v = codec.decode(fid, data)[1]
                except FrameError:            # the injected CRC fault: the ECU counts it
                    v = None
                if v is not None and fid == tps_id:
                    raw = 0.5 * sum(tps_angles_deg(v["TPS1_Voltage"], v["TPS2_Voltage"]))
                elif v is not None:
                    app1 = v["APP1_Voltage"]
            if timer is not None and fid == tps_id:
                t0 = timer()
                answers = core.handle(fid, data)
                tps_ns = timer() - t0
            else:
                answers = core.handle(fid, data)
            for out_name, out_signals, oc in answers:
                out_id = codec.spec(out_name).frame_id
                out_data = core.encode(out_name, out_signals, oc)
                if out_id == cmd_id and plant_ep is not None and plant_ep.verify(cmd_id, out_data) != secoc.OK:
                    raise RuntimeError("the plant could not verify the ECU's command")
                decoded = codec.decode(out_id, out_data)[1]
                if out_id == cmd_id:
                    cmd = decoded
                else:
                    status = decoded
        sim.advance(latency_s)
        if cmd is not None:
            sim.command(cmd)
        sim.advance(dt - latency_s)
        yield Tick(k, true_deg, raw, app1, status, cmd, tps_ns)


def simulate(controller: str, scenario: Scenario, seed: int = 0, noise: str = "bimodal",
             noise_rms_deg: float = 1.0, plant_set: dict | None = None, ecu_set: dict | None = None,
             latency_s: float = LATENCY_S, codec: Codec | None = None,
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
    sim = PlantSim(scenario, units.load(plant).params.with_overrides(plant_set or {}), seed=seed, noise=noise,
                   noise_rms_deg=noise_rms_deg, dt=dt)
    rows = np.full((sim.n_ticks, 9), np.nan)
    pedal_k, pedal_v = [], []               # the ETC_PEDAL frames: step sent, APP1 as decoded
    start = time.perf_counter()
    for tick in lockstep(core, sim, codec, plant_ep, latency_s):
        k, status, cmd = tick.k, tick.status, tick.cmd
        if tick.app1_V == tick.app1_V:
            pedal_k.append(k)
            pedal_v.append(tick.app1_V)
        if status is not None:
            rows[k] = (k * dt, tick.true_deg, status["TargetAngle_deg"], status["EstimatedAngle_deg"], tick.raw_deg,
                       status["GainK1"], status["GainK2"], status["EcuState"],
                       cmd["DutyCycle_pct"] if cmd else math.nan)
    wall = time.perf_counter() - start
    kept = ~np.isnan(rows[:, 0])
    rows = rows[kept]
    demand = demand_on_steps(pedal_k, pedal_v, np.nonzero(kept)[0]) if pedal_k else None
    return RunLog(*(rows[:, i] for i in range(9)), frames=0, demand_deg=demand), wall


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
