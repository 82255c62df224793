"""Session set-up shared by every test file."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session", autouse=True)
def estimator_kernels_compiled():
    """Compile the estimator kernels once, in this process, before any test starts an ``ecu``
    process: numba's on-disk cache is then warm, so every ECU the tests start loads the kernels
    (no compilation, no cold-cache notice before its banner) and is on the bus within its
    normal start-up time."""
    from ecu import estimation

    estimation.warm_up("tests")
