"""End to end: the ECU and the plant as two OS processes over udp_multicast (hop_limit=0)."""

import subprocess
import sys

import can
import numpy as np
import pytest

import dbc
from bench import runner
from bench.inprocess import simulate
from bench.logs import read_log
from bench.nodes import Node
from plant import scenarios

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def step_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("e2e")
    return runner.run(runner.RunSpec(controller="sbcklf", scenario="step", seed=3), out)


def test_step_is_tracked_within_1_deg_within_0_3_s(step_run):
    run = read_log(step_run.log)
    assert len(run) == 1500                       # every control step of the 1.5 s scenario
    step_at = 0.5                                 # plant/scenarios.py: 20 -> 50 deg at 0.5 s
    assert run.target_deg[run.t >= step_at + 0.04].min() > 49.0   # the B-spline target: 2-3 pedal periods
    settled = run.t >= step_at + 0.3
    assert np.abs(run.error_deg[settled]).max() < 1.0
    # and it did have to move: before the step the valve sat near 20 deg
    assert abs(np.median(run.true_deg[(run.t > 0.3) & (run.t < step_at)]) - 20.0) < 1.0


def test_recorded_log_decodes_with_cantools(step_run):
    db = dbc.load()
    counts: dict[str, int] = {}
    safe = 0
    with can.LogReader(step_run.log) as reader:
        for msg in reader:
            message = db.get_message_by_frame_id(msg.arbitration_id)
            values = message.decode(msg.data, decode_choices=False)   # raises on a frame it cannot decode
            counts[message.name] = counts.get(message.name, 0) + 1
            if message.name == dbc.MOTOR_CMD and values["MotorEnable"] == 0:
                safe += 1
    ticks = 1500
    assert counts[dbc.TPS] >= ticks and counts[dbc.TRUTH] >= ticks
    # one answer per step; a loaded host can make the ECU judge the lockstep sender cyclic and
    # time out on a stall (ecu/node/core.py): each such timeout puts a safe command and, when the late
    # frame comes, the repeat of the last regular command on the bus; and at start-up the ECU
    # answers an authenticated repeat of tick 0 again (after the SecOC sync, ecu/node/core.py)
    assert ticks <= counts[dbc.STATUS] <= ticks + 4
    assert ticks <= counts[dbc.MOTOR_CMD] - 2 * safe <= ticks + 4
    assert counts[dbc.PEDAL] >= ticks // 10


def test_bus_run_equals_the_same_run_in_one_process(step_run):
    """Lockstep is deterministic: over the bus and without it, step for step the same."""
    bus = read_log(step_run.log)
    ref, _ = simulate("sbcklf", scenarios.get("step"), seed=3)
    for name in ("true_deg", "target_deg", "est_deg", "duty_pct"):
        np.testing.assert_array_equal(getattr(bus, name), getattr(ref, name), err_msg=name)


def test_lockstep_log_timestamps_are_simulated_time(step_run):
    with can.LogReader(step_run.log) as reader:
        truth = [m.timestamp for m in reader if m.arbitration_id == 0x3F0]
    steps = np.diff(truth)
    steps = steps[steps > 0]                      # the start-up handshake repeats tick 0
    np.testing.assert_allclose(steps, 1e-3, atol=2e-6)


@pytest.mark.parametrize("suffix", [".asc", ".log"])
def test_other_log_formats_decode_with_cantools_cli(tmp_path, suffix):
    log = tmp_path / f"run{suffix}"
    group, port = dbc.bus.fresh_udp_group()
    bus = ["-i", "udp_multicast", "-c", group, "--port", str(port)]
    # both nodes forked by bench.nodes, as the bench's runs start them (what python -m ecu and
    # python -m plant are, without an interpreter's start-up and imports each)
    ecu = Node("ecu", [*bus, "--peer-timeout", "20"], tmp_path / "ecu.err")
    plant = None
    try:
        plant = Node("plant", [*bus, "--duration", "0.1", "--log", str(log)], tmp_path / "plant.err")
        code = plant.wait(60)
    finally:
        if plant is not None and plant.returncode is None:
            plant.stop(grace_s=0)
        ecu.stop(grace_s=10)
    assert code == 0, plant.stderr()
    assert len(read_log(log)) == 100
    if suffix == ".log":
        out = subprocess.run([sys.executable, "-m", "cantools", "decode", str(dbc.DBC_PATH)],
                             stdin=open(log), capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        # one per step (+ at most 2 answers again to authenticated repeats of tick 0 at start-up)
        assert 100 <= out.stdout.count("ETC_ECU_STATUS(") <= 102
        assert "Unknown frame" not in out.stdout
