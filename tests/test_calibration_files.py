"""Every calibration file shipped in ecu/ loads strictly and builds all six controllers, so a new
key in the code cannot leave a shipped file behind."""

from pathlib import Path

import pytest

import ecu
from ecu import calibration
from ecu.control.registry import CONTROLLERS, make

FILES = sorted(Path(ecu.__file__).parent.glob("calibration*.toml"))


def test_the_robust_calibration_is_shipped():
    assert {f.name for f in FILES} >= {"calibration.toml", "calibration-p95.toml"}


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.name)
def test_calibration_file_builds_every_controller(path):
    cal = calibration.load(path)
    packaged = calibration.load()
    assert set(cal) == set(packaged)                       # same sections
    for sec in packaged:
        assert set(cal[sec]) == set(packaged[sec]), sec    # same keys in each
    for name in CONTROLLERS:
        # from rest at 0.30 rad, the first command rises with the target (each law drives
        # towards it): a sign error or a dead law in a shipped file fails here
        u = []
        for r in (0.29, 0.30, 0.31):
            c = make(name, cal, 1e-3)
            c.reset(0.3)
            u.append(c.step(0.3, r, 0.0, 0.0, 12.0))
        assert u[0] < u[1] < u[2], (name, u)
