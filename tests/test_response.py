"""No controller beats the time-optimal limit: on the 20 -> 50 deg step (the paper's response
time, from the moment the demand starts to rise) and on the closing move 88 -> 2 deg (the
paper's minimum objective). Every controller in ecu.control.registry.CONTROLLERS, in one process
(bench.inprocess: the bus run's frames without the bus), on the bench unit and on the nominal
plant, each against its own limits. A result faster than the bang-bang
motion of the same plant from the same start would be a bug in the metric, not a controller."""

from __future__ import annotations

import math

import pytest

from bench.scoring import score_record
from bench.inprocess import simulate
from ecu.control.registry import CONTROLLERS
from plant import scenarios, units
from plant.dynamics import bang_bang_time


@pytest.fixture(scope="module", params=[(c, p) for p in ("bench", "nominal") for c in CONTROLLERS],
                ids=lambda cp: f"{cp[0]}-{cp[1]}")
def records(request):
    """Both moves of one controller on one plant, scored with that plant's time-optimal limits."""
    name, plant = request.param
    params = units.load(plant).params
    out = {}
    for test in ("step", "close"):
        run, _ = simulate(name, scenarios.get(test), plant=plant)
        out[test] = score_record(run, params)
    return f"{name} on {plant}", out, params


def test_the_step_starts_where_the_demand_does_and_its_limit_is_bang_bang(records):
    _, rec, params = records
    r = rec["step"]
    assert r["demand_rising_edges"] == 1
    t90 = bang_bang_time(20.0, 50.0, params, fraction=0.9)
    assert r["demand_response_limit_s"] == pytest.approx(t90, rel=0.01)
    assert 0.035 < t90 < 0.05


def test_no_controller_beats_the_time_optimal_step(records):
    name, rec, _ = records
    r = rec["step"]
    assert math.isfinite(r["demand_response_s"]), name
    assert r["demand_response_s"] >= r["demand_response_limit_s"], name
    assert r["response_s"] >= r["response_limit_s"], name       # the lag behind the target too


def test_no_controller_beats_the_time_optimal_close(records):
    name, rec, params = records
    r = rec["close"]
    assert (r["close_from_deg"], r["close_to_deg"]) == pytest.approx((88.0, 2.0), abs=0.05)
    assert r["close_limit_s"] == pytest.approx(bang_bang_time(88.0, 2.0, params, fraction=0.98), rel=0.01)
    assert math.isfinite(r["close_settle_s"]), name
    assert r["close_settle_s"] >= r["close_limit_s"], name
    assert r["close_pass"] == (r["close_settle_s"] <= 0.2)
