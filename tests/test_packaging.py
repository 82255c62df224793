"""pyproject.toml's setuptools configuration ships every module and data file of the checkout's
packages, and every data file the code reads at run time, in a non-editable install (a wheel).

Checked on the configuration itself, the way setuptools reads it (``packages``: each listed
package's ``*.py``; ``package-data``: globs relative to the package's directory), not by building a
wheel: a build needs setuptools >= 77 (the ``license`` string), which the test environment need not
have and which an isolated build would download. ``include-package-data`` must stay off: with it
setuptools also collects plant/units/*.toml from its manifest, takes plant/units/ (a data directory
beside the module plant/units.py) for an unlisted package and warns "Package 'plant.units' is
absent from the `packages` configuration"."""

from __future__ import annotations

import shutil
import subprocess
import tomllib
from pathlib import Path, PurePosixPath

import pytest

import dbc
from ecu import calibration
from plant import units

ROOT = Path(__file__).resolve().parents[1]
SETUPTOOLS = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
PACKAGES = SETUPTOOLS["packages"]
TOP_LEVEL = sorted({p.split(".")[0] for p in PACKAGES})


def shipped() -> set[str]:
    """The files (paths relative to the checkout) the configuration puts in a wheel."""
    data = SETUPTOOLS.get("package-data", {})
    out = set()
    for pkg in PACKAGES:
        d = ROOT / pkg.replace(".", "/")
        for pattern in ("*.py", *data.get(pkg, []), *data.get("", [])):
            out |= {f.relative_to(ROOT).as_posix() for f in d.glob(pattern) if f.is_file()}
    return out


def tracked() -> list[str]:
    """The checkout's files under its top-level packages (git's list: no caches, no scratch files)."""
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    out = subprocess.run(["git", "ls-files", "--", *TOP_LEVEL], cwd=ROOT, capture_output=True, text=True)
    if out.returncode != 0:
        pytest.skip(f"git ls-files failed: {out.stderr.strip()}")
    return out.stdout.split()


def test_every_directory_with_an_init_is_a_listed_package():
    found = sorted(".".join(PurePosixPath(f).parent.parts) for f in tracked() if f.endswith("/__init__.py"))
    assert sorted(PACKAGES) == found


def test_every_file_of_the_packages_is_shipped():
    missing = sorted(set(tracked()) - shipped())
    assert not missing, f"in the checkout but not in a wheel (pyproject.toml [tool.setuptools]): {missing}"


def test_the_data_files_read_at_run_time_are_shipped():
    read = [dbc.DBC_PATH, calibration.DEFAULT_PATH]
    read += [units.UNITS_DIR / f"{name}.toml" for name in units.NAMES if name != "nominal"]   # nominal: no file
    rel = [Path(p).resolve().relative_to(ROOT).as_posix() for p in read]
    assert {"dbc/etc.dbc", "ecu/calibration.toml", "plant/units/bench.toml"} <= set(rel)
    assert set(rel) <= shipped()


def test_package_data_is_declared_only_by_the_globs():
    assert SETUPTOOLS.get("include-package-data") is False
