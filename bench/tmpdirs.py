"""etc-bench's temporary folders (a run's node stderr files, bench.runner.node_pair): each named
``etc-bench-PID-XXXXXXXX`` in the system's temporary folder, PID the process that made it, so
that one left behind by a process that could not remove it (SIGKILL, a power cut) is told from
one in use: at its next start etc-bench removes those whose process is gone
(:func:`remove_stale`), and nothing else."""

from __future__ import annotations

import os
import re
import shutil
import stat
import sys
import tempfile
from pathlib import Path

PREFIX = "etc-bench-"
#: Our folders' names: the prefix, the PID, and tempfile's 8 random characters.
_NAME = re.compile(rf"{re.escape(PREFIX)}([1-9][0-9]*)-[a-z0-9_]{{8}}")


def temp_folder() -> tempfile.TemporaryDirectory:
    """A new temporary folder of this process (removed at the ``with`` block's exit)."""
    return tempfile.TemporaryDirectory(prefix=f"{PREFIX}{os.getpid()}-")


def _gone(pid: int) -> bool:
    """No process ``pid`` exists (one of another user's, which kill(0) may not signal, exists)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False


def remove_stale(base: str | Path | None = None, prog: str = "etc-bench") -> list[Path]:
    """Remove the folders of ``base`` (the system's temporary folder) named as :func:`temp_folder`
    names them, that are folders (not links), this user's, and whose process is gone; returns
    those removed. A folder that cannot be removed is one warning line and stays."""
    base = Path(base if base is not None else tempfile.gettempdir())
    removed = []
    try:
        entries = list(os.scandir(base))
    except OSError:
        return removed
    uid = os.getuid()
    for entry in entries:
        match = _NAME.fullmatch(entry.name)
        if not match:
            continue
        try:
            st = entry.stat(follow_symlinks=False)
        except FileNotFoundError:                  # (another etc-bench removed it meanwhile)
            continue
        if not stat.S_ISDIR(st.st_mode) or st.st_uid != uid or not _gone(int(match.group(1))):
            continue
        path = Path(entry.path)
        try:
            shutil.rmtree(path)
        except FileNotFoundError:
            continue
        except OSError as exc:
            print(f"{prog}: warning: cannot remove the stale temporary folder {path}: {exc.strerror or exc}",
                  file=sys.stderr)
            continue
        removed.append(path)
    return removed
