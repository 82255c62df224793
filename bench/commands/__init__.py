"""The ``etc-bench`` subcommands, one module each (as cantools' ``subparsers/``).

Every module here but :mod:`bench.commands.common` (what several share) defines
``add_subparser(subparsers)``, which registers its subcommand with ``set_defaults(func=...)``
and, where it writes files, ``outputs={ARGUMENT: "folder" | "file"}`` (checked before it runs:
dbc.cli.check_outputs); bench/cli.py registers every such module in one loop. A new subcommand
is a new module.
"""
