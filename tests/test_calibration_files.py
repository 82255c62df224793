"""Every calibration file shipped in ecu/ loads strictly, lies within the limits the packaged A2L
gives a calibration tool, and builds all six controllers, so a new key in the code cannot leave a
shipped file behind."""

import tomllib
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


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.name)
def test_calibration_file_lies_within_the_a2l_limits(path):
    """Each numeric value of the file's tunable sections (tomllib), every element of a list,
    within its CHARACTERISTIC's LowerLimit and UpperLimit of ecu/etc.a2l (pya2l), as the ECU
    requires of the reference page it starts from; and the ECU's own check agrees."""
    from pya2l.parser import A2lParser

    from ecu.xcp.memory import check_limits

    with A2lParser() as parser:
        tree = parser.tree_from_a2l((Path(ecu.__file__).parent / "etc.a2l").read_bytes())
    limits = {c.Name.Value: (c.LowerLimit.Value, c.UpperLimit.Value) for c in tree.PROJECT.MODULE[0].CHARACTERISTIC}
    data = tomllib.loads(path.read_text())
    outside, seen = [], set()
    for section, table in data.items():
        for key, value in table.items():
            name = f"{section.replace('-', '_')}.{key}"
            if name not in limits:
                continue
            seen.add(name)
            lo, hi = limits[name]
            values = value if isinstance(value, list) else [value]
            outside += [f"{name} = {v!r} (limits {lo}..{hi})" for v in values if not lo <= v <= hi]
    assert seen == set(limits)
    assert outside == []
    check_limits(calibration.load(path))


@pytest.mark.parametrize("controller, key", [("stbc", "stbc.fuzzy_k1_peaks"), ("sbcklf", "sbcklf.fuzzy_k2_peaks"),
                                             ("fuzzy-pid-ff", "fuzzy-pid-ff.fuzzy_kp_pct"),
                                             ("fuzzy-pid-ff", "fuzzy-pid-ff.fuzzy_kid_pct")])
def test_a_fuzzy_setting_the_build_refuses_is_named_by_its_calibration_key(controller, key):
    # the ValueError is the ECU's one-line start-up error: it names what the user typed
    # (--set, a calibration file), not the tuner's field (k1_peaks)
    cal = calibration.load(overrides={key: "60, 50, 45"})
    with pytest.raises(ValueError) as err:
        make(controller, cal, 1e-3)
    assert str(err.value).startswith(f"{key} must be strictly increasing"), err.value
    assert "_peaks must" not in str(err.value).replace(key, "")
