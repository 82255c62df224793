"""``python -m plant`` and the console script: python-can's MF4 support deferred (dbc.mdf), then the CLI."""

from dbc import mdf

mdf.defer()

from plant.cli import main  # noqa: E402  (after the deferral: it imports python-can)

if __name__ == "__main__":
    raise SystemExit(main())
