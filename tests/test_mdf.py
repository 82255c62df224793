"""MDF4 logs: the nodes record ASAM MDF4 (python-can's writer on asammdf), asammdf reads the
file back, ``etc-bench analyze`` scores it exactly as the .blf of the same run, and
``etc-bench decode`` writes the physical signals by the DBC (asammdf's bus-logging extraction)."""

from __future__ import annotations

import re
import subprocess
import sys

import numpy as np
import pytest

import dbc
from dbc.bus import fresh_udp_group
from support import reaped

pytestmark = pytest.mark.slow
asammdf = pytest.importorskip("asammdf")


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    out = tmp_path_factory.mktemp("mdf")
    group, port = fresh_udp_group()
    bus = ["-i", "udp_multicast", "-c", group, "--port", str(port)]
    with reaped() as reap:                      # (the ECU killed whatever fails)
        ecu = reap(subprocess.Popen([sys.executable, "-m", "ecu", *bus, "--log", str(out / "run.blf")],
                                    stderr=subprocess.PIPE, text=True))
        assert ecu.stderr.readline().startswith("ecu: controller")
        plant = subprocess.run([sys.executable, "-m", "plant", *bus, "--scenario", "step", "--duration", "0.8",
                                "--log", str(out / "run.mf4")], capture_output=True, text=True, timeout=120)
        ecu.terminate()
        ecu.communicate(timeout=20)
    assert plant.returncode == 0, plant.stderr
    (out / "plant.err").write_text(plant.stderr)
    return out / "run.mf4", out / "run.blf"


def bench(capsys, *argv) -> tuple[int, str, str]:
    """``etc-bench ARGV`` in this process (its CLI, without a second interpreter's start-up)."""
    from bench.cli import main

    capsys.readouterr()
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def analyze(capsys, path) -> list[str]:
    code, out, err = bench(capsys, "analyze", str(path))
    assert code == 0, err
    return out.splitlines()


def test_asammdf_reads_the_nodes_mf4(logs):
    mf4, _ = logs
    with asammdf.MDF(str(mf4)) as mdf:
        ids = mdf.get("CAN_DataFrame.ID").samples.astype(int) & 0x7FF
    db = dbc.load()
    tps = db.get_message_by_name(dbc.TPS).frame_id
    status = db.get_message_by_name(dbc.STATUS).frame_id
    # 0.8 s of 1 ms ticks: 800 sensor frames, each answered by one status frame; the start-up
    # handshake may repeat tick 0 (authenticated, after the SecOC sync) and the ECU answers it
    # again if its first answer was not yet out (ecu/node/core.py)
    n_tps, n_status = np.count_nonzero(ids == tps), np.count_nonzero(ids == status)
    assert 800 <= n_tps <= 804 and 800 <= n_status <= n_tps


def test_the_plant_says_it_converts_before_it_does(logs):
    # the conversion at exit takes seconds for a long run: a line first, not a silent node; the
    # frame count is the one the run's summary line (the last) gives for the log
    mf4, _ = logs
    lines = (mf4.parent / "plant.err").read_text().splitlines()
    count = re.search(rf"; log {re.escape(str(mf4))} \((\d+) frames\)$", lines[-1]).group(1)
    assert f"plant: converting {count} frames to {mf4}" in lines[:-1]


def test_analyze_scores_mf4_as_the_blf_of_the_same_run(logs, capsys):
    mf4, blf = logs
    a, b = analyze(capsys, mf4), analyze(capsys, blf)
    assert a[1:] == b[1:]                           # the same metrics, line for line
    assert a[0].split(":", 1)[1] == b[0].split(":", 1)[1]   # the same steps and scoring start
    assert "MAX" in a[1]


def test_decode_writes_physical_signals(logs, tmp_path, capsys):
    mf4, _ = logs
    out = tmp_path / "decoded.mf4"
    code, _, err = bench(capsys, "decode", str(mf4), "-o", str(out))
    assert code == 0, err
    with asammdf.MDF(str(out)) as mdf:
        names = set(mdf.channels_db)
        assert "TargetAngle_deg" in names and "TPS1_Voltage" in names
        target = mdf.get("TargetAngle_deg").samples
    # the same frames decoded by cantools (strict) from python-can's reading of the bus log
    import can

    db = dbc.load()
    status = db.get_message_by_name(dbc.STATUS)
    with can.LogReader(str(mf4)) as reader:
        expected = [db.decode_message(status.frame_id, bytes(m.data))["TargetAngle_deg"]
                    for m in reader if m.arbitration_id == status.frame_id]
    assert len(target) == len(expected) == 800
    assert np.allclose(target, expected, atol=1e-9)
    assert 19.0 < float(target.max()) < 60.0               # the step scenario: 20 -> 50 deg


def test_bad_decode_input_is_a_one_line_error(tmp_path, capsys, logs):
    code, _, err = bench(capsys, "decode", str(tmp_path / "none.mf4"))
    assert code == 1 and err.count("\n") == 1 and "not found" in err
    code, _, err = bench(capsys, "decode", str(logs[1]))
    assert code == 1 and err.count("\n") == 1 and "reads an .mf4" in err


def test_an_mf4_log_without_asammdf_is_a_one_line_error(tmp_path):
    # asammdf is the [mdf] extra: a plant asked for an .mf4 log in an environment without it
    code = ("import sys; sys.modules['asammdf'] = None\n"         # as if it were not installed
            "from plant.cli import main\n"
            f"sys.exit(main(['-i', 'virtual', '-c', 'x', '--log', {str(tmp_path / 'run.mf4')!r}]))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1, proc.stderr
    assert proc.stderr.count("\n") == 1 and "needs asammdf" in proc.stderr and "Traceback" not in proc.stderr


def test_the_commands_start_without_mdf_and_load_it_for_an_mf4_log(logs, capsys):
    # python-can imports asammdf (and through it pandas and canmatrix) for its MF4 support;
    # the command-line entry points leave it out until a log is .mf4 (dbc.mdf)
    heavy = ("asammdf", "pandas", "canmatrix")
    code = ("import sys\nimport ecu.__main__, plant.__main__, bench.__main__\nimport can\n"
            f"print(sorted(m for m in {heavy!r} if m in sys.modules))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "[]", proc.stdout + proc.stderr
    # a deferred process reads an .mf4 log (the plant above wrote it deferred): scored as this
    # process, which imported python-can whole, scores it
    mf4, _ = logs
    proc = subprocess.run([sys.executable, "-m", "bench", "analyze", str(mf4)], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines()[1:] == analyze(capsys, mf4)[1:]
