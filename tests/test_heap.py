"""dbc.cli.settle_heap: a node in a process of its own freezes its heap once built (its exit's
last collection then skips it); a node's main called by another program leaves that heap alone."""

import gc
import subprocess
import sys

import pytest

from dbc import cli


def test_a_main_called_by_another_program_leaves_its_heap_alone(monkeypatch):
    monkeypatch.setattr(cli, "_own_process", False)
    before = gc.get_freeze_count()
    cli.settle_heap()
    assert gc.get_freeze_count() == before


@pytest.mark.parametrize("node", ["ecu", "plant"])
def test_a_nodes_own_process_freezes_its_heap_once_built(node):
    # what `python -m NODE` and the console script import first; the heap is then frozen at
    # settle_heap (ecu/cli.py and plant/cli.py call it before their bus opens)
    code = (f"import gc, {node}.__main__; from dbc import cli; assert gc.get_freeze_count() == 0; "
            "cli.settle_heap(); print(gc.get_freeze_count())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert int(out.stdout) > 10_000                 # the imports' objects: python-can, cantools, numpy ...


def test_etc_bench_freezes_its_heap_once_its_command_is_done(tmp_path):
    # (bench/__main__.py: the exit's last collection then skips the imports' objects); what the
    # command wrote is written by then: here its one-line error, and its exit code is kept
    code = ("import gc, bench.__main__ as m; assert gc.get_freeze_count() == 0; "
            f"code = m.main(['analyze', {str(tmp_path / 'none.blf')!r}]); print(code, gc.get_freeze_count())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    exit_code, frozen = map(int, out.stdout.split())
    assert exit_code == 1 and "log file not found" in out.stderr
    assert frozen > 10_000
