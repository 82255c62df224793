"""Fixtures shared by the test modules: the codec, the packaged calibration, an EcuCore factory,
the session's one compilation of the kernels, and the packages' bytecode.

No ECU is built at import time: a module that needs one asks for ``new_core`` (or builds one
in a fixture of its own from :func:`support.make_core`)."""

from __future__ import annotations

import compileall
import os
from pathlib import Path

import pytest

from ecu import calibration
from support import CODEC, make_core, reaped


def pytest_configure(config):
    """Byte-compile the project's packages once, in the controlling process, before any worker
    starts: every ``ecu``, ``plant`` and ``etc-bench`` process the tests start imports them, and
    without their .pyc files (a fresh clone; ``PYTHONDONTWRITEBYTECODE`` set, so no process
    writes them) each such start compiles the sources again, about a second of CPU
    (docs/speed.md). ``compileall`` writes the standard ``__pycache__`` files whatever that
    variable says, and skips those that are up to date."""
    if hasattr(config, "workerinput"):               # an xdist worker: the controller did it
        return
    root = Path(__file__).resolve().parents[1]
    for package in ("dbc", "ecu", "plant", "bench"):
        compileall.compile_dir(root / package, quiet=1)


@pytest.fixture(scope="session", autouse=True)
def kernels_compiled():
    """Compile the estimator and plant kernels once, in this process, before any test starts an
    ``ecu`` or ``plant`` process: numba's on-disk cache is then warm, so every node the tests
    start loads the kernels (no compilation, no cold-cache notice before its banner) and is on
    the bus within its normal start-up time."""
    from ecu import estimation
    from plant.node import compile_kernels
    from plant.params import ThrottleParams

    estimation.warm_up("tests")
    compile_kernels(ThrottleParams())


@pytest.fixture(scope="session")
def codec():
    """The packaged DBC's codec."""
    return CODEC


@pytest.fixture
def cal():
    """The packaged calibration, freshly loaded (a test may change it)."""
    return calibration.load()


@pytest.fixture(scope="session")
def new_core():
    """``new_core(controller="pid", overrides=None, dt=1e-3, **kwargs)`` -> a fresh EcuCore."""
    return make_core


def pytest_collection_modifyitems(config, items):
    """The modules marked ``slow`` (runs over a bus, seconds each) first: pytest-xdist's
    ``--dist loadfile`` (the default, pyproject.toml) hands whole modules to its workers in this
    order, so the long ones start at once and the short ones fill the end of the run."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


@pytest.fixture
def reap():
    """``reap(subprocess.Popen(...))`` -> the process, killed and waited for at the test's end
    if it still runs (an assertion failed before the test stopped it): no node left behind."""
    with reaped() as reap:
        yield reap


@pytest.fixture(autouse=True)
def xcp_secret_restored():
    """``ETC_XCP_SECRET`` as it was before each test: ``etc-bench daq`` and ``cal-latency`` set it
    in ``os.environ`` for the nodes they start, so a test that runs one in this process left it to
    the test files after it on the same xdist worker (a module may set it for its own tests: a
    fixture of wider scope sets it before this one looks)."""
    before = os.environ.get("ETC_XCP_SECRET")
    yield
    if before is None:
        os.environ.pop("ETC_XCP_SECRET", None)
    else:
        os.environ["ETC_XCP_SECRET"] = before
