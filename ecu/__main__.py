"""``python -m ecu`` and the console script: python-can's MF4 support deferred (dbc.mdf), the process the
node's own (dbc.cli.own_process), then the CLI."""

from dbc import cli, mdf

mdf.defer()
cli.own_process()             # (its heap frozen once the node is built: dbc.cli.settle_heap)

from ecu.cli import main  # noqa: E402  (after the deferral: it imports python-can)

if __name__ == "__main__":
    raise SystemExit(main())
