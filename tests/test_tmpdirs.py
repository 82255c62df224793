"""etc-bench's temporary folders: named with the PID of their process, and those a killed
etc-bench left behind removed at the next start, nothing else (bench.tmpdirs)."""

import os
import subprocess
import sys
import tempfile
from pathlib import Path

from bench import tmpdirs


def _dead_pid() -> int:
    """The PID of a process that has exited (and been reaped)."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def _folder(base: Path, name: str) -> Path:
    path = base / name
    path.mkdir()
    (path / "ecu.err").write_text("ecu: controller sbcklf on ...\n")
    return path


def _setup(base: Path) -> tuple[Path, list[Path]]:
    """A stale folder (a dead PID) and the folders that must stay: this process's, an old-style
    one without a PID, a name that only looks like ours, a file and a link with a dead PID."""
    dead = _dead_pid()
    stale = _folder(base, f"etc-bench-{dead}-abc_1234")
    keep = [_folder(base, f"etc-bench-{os.getpid()}-live0000"),      # in use: our PID
            _folder(base, "etc-bench-k2m9x_ab"),                      # no PID in the name
            _folder(base, f"etc-bench-{dead}-toolongname"),           # not tempfile's 8 characters
            _folder(base, f"other-{dead}-abcdefgh")]
    (base / f"etc-bench-{dead}-afile000").write_text("x")            # a file, not a folder
    target = _folder(base, "elsewhere")
    (base / f"etc-bench-{dead}-alink000").symlink_to(target)           # a link: never followed
    keep += [base / f"etc-bench-{dead}-afile000", base / f"etc-bench-{dead}-alink000", target]
    return stale, keep


def test_only_a_stale_folder_of_a_dead_etc_bench_is_removed(tmp_path):
    stale, keep = _setup(tmp_path)
    assert tmpdirs.remove_stale(tmp_path) == [stale]
    assert not stale.exists()
    assert all(p.exists() or p.is_symlink() for p in keep)
    assert (tmp_path / "elsewhere" / "ecu.err").exists()             # the link's target untouched


def test_another_users_folder_stays(tmp_path, monkeypatch):
    stale, _ = _setup(tmp_path)
    monkeypatch.setattr(os, "getuid", lambda: stale.stat().st_uid + 1)    # as seen by another user
    assert tmpdirs.remove_stale(tmp_path) == []
    assert stale.exists()


def test_the_folders_of_a_run_are_named_with_its_pid_and_kept_while_it_lives(tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    with tmpdirs.temp_folder() as made:
        assert Path(made).parent == tmp_path and Path(made).name.startswith(f"etc-bench-{os.getpid()}-")
        assert tmpdirs.remove_stale(tmp_path) == [] and Path(made).exists()


def test_etc_bench_removes_the_stale_folders_when_it_starts(tmp_path, monkeypatch, capsys):
    """The folder a SIGKILLed etc-bench left (its process gone) goes at the next etc-bench's start."""
    from bench.cli import main

    stale, keep = _setup(tmp_path)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    assert main(["busload"]) == 0
    capsys.readouterr()
    assert not stale.exists() and all(p.exists() or p.is_symlink() for p in keep)
