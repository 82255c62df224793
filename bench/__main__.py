"""``python -m bench`` and the console script: python-can's MF4 support deferred (dbc.mdf), then the
CLI, then the exit with the heap frozen.

The interpreter's last garbage collection at exit walks every object of the command's imports
(numba, scipy, matplotlib, python-can): about 0.9 s here, for nothing, as the command has closed
what it wrote (every file with ``with``) and the atexit handlers (logging, Dask, the process
pools) run before that collection, frozen or not. ``gc.freeze`` moves the heap out of its reach:
the exit takes 0.1 s (docs/speed.md). A traceback leaves the heap as it is."""

import gc

from dbc import mdf

mdf.defer()

from bench.cli import main as _main  # noqa: E402  (after the deferral: it imports python-can)


def main(argv: list[str] | None = None) -> int:
    code = _main(argv)
    gc.freeze()
    return code


if __name__ == "__main__":
    raise SystemExit(main())
