"""The plant's kernels (dbc/jit.py, plant/body.py, plant/sensors.py): their constants from the
parameters by hand, reads by hand, compiled against the same functions run by CPython, the
compile machinery (the start-up notice, the stale-cache check, the CLI's order), and the noise
streams' ``take`` that the sweeps draw a run's noise with (plant/fast.py)."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from dbc.transfer import ADC_LSB_V
from plant.body import BODY_CONSTANTS, body_constants, rest_state
from plant.noise import GaussMarkovNoise, GaussMarkovStream, NoiseStream, make_noise, rng_for
from plant.params import ThrottleParams
from plant.sensors import pedal_read, tps_read, tps_tracks

ROOT = Path(__file__).resolve().parents[1]


def _python(code: str, tmp_path: Path, **env) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh interpreter on this checkout (numba's cache under tmp_path)."""
    environ = {**os.environ, "PYTHONPATH": str(ROOT), "NUMBA_CACHE_DIR": str(tmp_path / "numba"), **env}
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                          env=environ, cwd=tmp_path, timeout=300)


def test_body_constants_are_table_1_and_the_split_by_hand():
    p = ThrottleParams(stiction_ratio=1.25, backlash_deg=0.4, airflow_torque_Nm=0.05,
                       stop_restitution=0.3, supply_V=13.5, motor_damping_share=0.3)
    c = dict(zip(BODY_CONSTANTS.names, body_constants(p)[0].item()))
    n, kt, kb, Ra, J, B = 20.68, 0.0185, 0.0285, 1.15, 0.0021, 0.0088   # Table 1
    want = {
        "theta0": 12.0 * math.pi / 180, "closed": 0.0, "wide_open": math.pi / 2,
        "g": 0.2 * math.pi / 180,
        "J1": 0.8 * J, "J2": 0.2 * J,                      # motor_inertia_share 0.8
        "B1_mech": 0.3 * B, "B2": 0.7 * B,                 # motor_damping_share 0.3
        "B_emf": n * n * kb * kt / Ra, "torque_per_volt": n * kt / Ra, "emf_per_rad_s": n * kb,
        "Ra": Ra, "ksp": 0.087, "TLH": 0.396, "Fs": 0.284, "Fb": 1.25 * 0.284, "Td": 0.05,
        "restitution": 0.3, "duty_limit": 0.95, "supply_V": 13.5, "substep_s": 1e-4,
    }
    assert set(c) == set(want)
    for name, value in want.items():
        assert c[name] == pytest.approx(value, rel=1e-12, abs=1e-15), name
    s = rest_state(p, 30.0)[0]
    assert (s["theta"], s["omega"], s["gap"], s["nu"]) == (pytest.approx(math.pi / 6), 0.0, 0.0, 0.0)


def test_sensor_reads_by_hand():
    lsb = 5.0 / 4096
    assert ADC_LSB_V == lsb
    tracks = tps_tracks((1.01, 0.99), (0.2, -0.1))
    # track 1: 30 * 1.01 + 0.2 = 30.5 deg -> 0.5 + 4 * 30.5 / 90 = 1.85556 V = 1520.07 LSB
    # track 2: 30 * 0.99 - 0.1 + 0.5 (drift) = 30.1 deg -> 4.5 - 4 * 30.1 / 90 = 3.16222 V = 2590.49 LSB
    assert tps_read(30.0, 0.0, 0.0, 0.0, tracks, 0.5) == (1520 * lsb, 2590 * lsb)
    # the common draw moves both tracks, the electrical ones each its own: seen 29 + 1 = 30 deg,
    # track 1 at 30.9 deg (1.87333 V = 1534.63 LSB), track 2 at 29.6 deg (3.18444 V = 2608.70 LSB)
    assert tps_read(29.0, 1.0, 0.9, -0.4, tps_tracks(), 0.0) == (1535 * lsb, 2609 * lsb)
    # beyond the rails the ADC clips
    assert tps_read(200.0, 0.0, 0.0, 0.0, tps_tracks(), 0.0) == (4095 * lsb, 0.0)
    # pedal 0.5: APP1 2.5 + 0.001 V = 2048.82 LSB, APP2 1.25 - 0.001 V = 1023.18 LSB
    assert pedal_read(0.5, 0.001, -0.001) == (2049 * lsb, 1023 * lsb)
    assert pedal_read(-0.5, 0.0, 0.0) == (0.0, 0.0)


_TRACE = """
    import math, sys
    import numpy as np
    from plant.body import ThrottleBody
    from plant.noise import make_noise
    from plant.params import ThrottleParams
    from plant.sensors import PedalSensor, TpsSensor

    rng = np.random.default_rng(3)
    rows = []
    for params in (ThrottleParams(stiction_ratio=1.3, backlash_deg=0.6, stop_restitution=0.4,
                                  airflow_torque_Nm=0.02),
                   ThrottleParams(pwm_ripple=True, stiction_ratio=1.1)):
        body = ThrottleBody(params, angle_deg=20.0)
        tps = TpsSensor.for_plant(4, make_noise("bimodal", 1.0), params.with_overrides(
            {"tps1_gain": 1.01, "tps2_offset_deg": 0.3, "tps_gm_rms_deg": 0.2}))
        pedal = PedalSensor.from_seed(4)
        for i in range(1500):
            duty = float(rng.uniform(-1.1, 1.1)) if i % 300 < 200 else (1.0 if i % 600 < 300 else -1.0)
            body.supply_V = 12.0 if i % 500 < 400 else 9.5
            body.advance(duty, float(rng.choice([1e-3, 2.5e-4, 7.5e-4, 3.3e-4])), i % 53 > 3)
            rows.append(tuple(body.state) + tps.read(body.angle_deg) + pedal.read(i / 1500))
    np.save(OUT, np.array(rows))
"""


def test_compiled_kernels_equal_the_same_functions_run_by_cpython(tmp_path):
    # the stick-slip, backlash, stops (with rebound), supply sag, bridge off, PWM ripple, and
    # the sensors with end-of-line errors and coloured noise: compiled (numba) and as plain
    # Python (NUMBA_DISABLE_JIT), bit for bit. Compiled: in this process, on the kernels the
    # session compiled or loaded (conftest's kernels_compiled; numba compiles any other
    # signature the trace needs); plain: a fresh interpreter, where NUMBA_DISABLE_JIT is read
    import numba

    assert not numba.config.DISABLE_JIT                     # (this process's kernels are compiled)
    exec(compile(f"OUT = {str(tmp_path / 'trace0.npy')!r}\n" + textwrap.dedent(_TRACE), "<trace>", "exec"), {})
    r = _python("OUT = 'trace1.npy'\n" + textwrap.dedent(_TRACE), tmp_path, NUMBA_DISABLE_JIT="1")
    assert r.returncode == 0, r.stderr
    compiled, plain = np.load(tmp_path / "trace0.npy"), np.load(tmp_path / "trace1.npy")
    assert compiled.shape == (3000, 10)
    assert np.ptp(compiled[:, 0]) > 0.5 and np.any(compiled[:, 1] == 0.0)     # moved, and stuck
    np.testing.assert_array_equal(compiled, plain)


def test_start_up_compile_prints_one_line_cold_and_nothing_warm(tmp_path):
    code = """
        from dbc.jit import compile_notice
        from plant.node import compile_kernels
        from plant import units
        with compile_notice("plant: compiling"):
            compile_kernels(units.load("bench").params)
    """
    cold = _python(code, tmp_path)
    assert cold.returncode == 0 and cold.stderr == "plant: compiling\n", cold.stderr
    warm = _python(code, tmp_path)
    assert warm.returncode == 0 and warm.stderr == "", warm.stderr


def test_a_changed_source_of_another_file_empties_the_kernels_cache(tmp_path):
    # numba watches only a kernel's own file; drop_stale watches the others it takes code from
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "helper.py").write_text("def f(x):\n    return 2.0 * x\n")
    (pkg / "kern.py").write_text(textwrap.dedent("""
        from dbc.jit import drop_stale, inner, kernel
        from pkg import helper
        _f = inner(helper.f)

        @kernel
        def k(x):
            return _f(x)

        drop_stale((k,), (__file__, helper.__file__), "kern")
    """))
    code = "from pkg.kern import k; print(k(1.0))"
    env = {"PYTHONPATH": f"{ROOT}{os.pathsep}{tmp_path}"}
    assert _python(code, tmp_path, **env).stdout == "2.0\n"
    assert _python(code, tmp_path, **env).stdout == "2.0\n"                  # from the cache
    (pkg / "helper.py").write_text("def f(x):\n    return 3.0 * x\n")
    assert _python(code, tmp_path, **env).stdout == "3.0\n"


def test_an_unreadable_kernel_cache_is_compiled_afresh_not_a_traceback(tmp_path):
    # a disk that filled up, or a writer killed mid-write, can leave numba's index cut short;
    # numba then raises from the call, and a node would die at start with a traceback
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "kern.py").write_text(textwrap.dedent("""
        from dbc.jit import kernel

        @kernel
        def k(x):
            return 2.0 * x
    """))
    env = {"PYTHONPATH": f"{ROOT}{os.pathsep}{tmp_path}"}
    assert _python("from pkg.kern import k; print(k(1.0))", tmp_path, **env).stdout == "2.0\n"
    (index,) = (tmp_path / "numba").rglob("*.nbi")
    index.write_bytes(b"")
    plain = _python("from pkg.kern import k; print(k(1.0))", tmp_path, **env)
    assert plain.returncode != 0 and "EOFError" in plain.stderr          # numba alone: a traceback
    warmed = _python("from dbc.jit import warm; from pkg.kern import k; warm([k], lambda: k(1.0)); print(k(1.0))",
                     tmp_path, **env)
    assert warmed.returncode == 0 and warmed.stdout == "2.0\n", warmed.stderr
    assert index.stat().st_size > 0                                      # and the cache is whole again


def test_the_plant_cli_compiles_before_it_opens_the_bus(monkeypatch, capsys):
    from dbc.bus import BusError
    from plant import cli
    from plant import node as pnode

    order = []
    # (the CLI imports the node's modules once its command line is checked: patched where they are)
    monkeypatch.setattr(pnode, "compile_kernels", lambda params: order.append("compile"))
    monkeypatch.setattr(cli.secoc, "wait_for_fresh_epoch", lambda: None)

    def open_bus(config):
        order.append("open")
        raise BusError("no bus here")

    monkeypatch.setattr(cli, "open_bus", open_bus)
    assert cli.main(["--scenario", "step", "-i", "virtual", "-c", "x"]) == 1
    assert order == ["compile", "open"]
    assert "no bus here" in capsys.readouterr().err


def test_take_hands_out_the_numbers_next_would():
    model = make_noise("laplace", 0.7)
    stream = NoiseStream(model, rng_for(5, "t"), block=100)
    got = [stream.next() for _ in range(30)] + stream.take(250).tolist() + [stream.next() for _ in range(5)]
    got += stream.take(0).tolist() + stream.take(15).tolist()
    rng = rng_for(5, "t")
    want = np.concatenate([model.sample(rng, 100) for _ in range(3)]).tolist()
    assert got == want
    gm = GaussMarkovNoise(0.3, 0.05, 1e-3)
    stream = GaussMarkovStream(gm, rng_for(5, "c"), block=64)
    got = stream.take(100).tolist() + [stream.next() for _ in range(10)] + stream.take(90).tolist()
    assert got == gm.path(rng_for(5, "c"), 256)[:200].tolist()       # one path, cut in blocks
