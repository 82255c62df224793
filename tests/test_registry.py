"""The controller registry: names to classes, loaded on lookup (ecu/control/registry.py)."""

import subprocess
import sys

from ecu.control.registry import BACKENDS, CONTROLLERS, make


def test_every_name_is_its_class_name_and_builds(cal):
    assert list(CONTROLLERS) == list(BACKENDS) and len(CONTROLLERS) == 7
    for name in CONTROLLERS:
        cls = CONTROLLERS[name]
        assert cls.name == name                       # the registry cannot drift from the classes
        assert make(name, cal, 1e-3).name == name
    assert "nonsense" not in CONTROLLERS


def test_listing_the_names_loads_no_controller():
    code = ("import sys; from ecu.control.registry import CONTROLLERS; names = list(CONTROLLERS); "
            "print(sorted(m for m in ('numba', 'scipy', 'ecu.control.backstepping') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_a_setting_only_another_controller_reads_is_refused_at_the_ecus_start(capsys, monkeypatch, tmp_path):
    # a calibration is one data set: an sbcklf ECU refuses pid's bad reference_feedforward (and
    # kf-stbc's bad friction sign) in one line naming the controller, before its bus opens, as
    # `etc-bench run` does before it starts a node (--write-a2l: an ECU that took the setting
    # writes the file and ends, exit 0); the packaged calibrations pass for all seven
    import signal

    import pytest

    from bench.cli import main as bench_main
    from ecu import calibration
    from ecu.cli import main as ecu_main
    from ecu.control.registry import check_all

    monkeypatch.setattr(signal, "signal", lambda *a: None)   # (the CLI's handlers, not pytest's)
    for setting, who in (("pid.reference_feedforward=foo", "pid"), ("kf-stbc.friction_sign=sometimes", "kf-stbc")):
        a2l = tmp_path / "etc.a2l"
        assert ecu_main(["--controller", "sbcklf", "--set", setting, "--write-a2l", str(a2l)]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"ecu: error: calibration for controller {who}: "), err
        assert not a2l.exists()
        assert bench_main(["run", "--controller", "sbcklf", "--ecu-set", setting, "--out", str(tmp_path / "r")]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"etc-bench: error: calibration for controller {who}: "), err
    for path in (None, "ecu/calibration-p95.toml"):
        from pathlib import Path

        cal = calibration.load(None if path is None else Path(__file__).resolve().parents[1] / path)
        check_all(cal, 1e-3)
    with pytest.raises(ValueError, match="control period"):
        check_all(calibration.load(), 0.0)
