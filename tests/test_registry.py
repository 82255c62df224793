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
