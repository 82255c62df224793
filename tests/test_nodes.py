"""bench.nodes: a node forked from the preloaded server behaves as its command line does."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bench.nodes import Node
from bench.runner import ECU_BANNER
from dbc.bus import bus_config, fresh_udp_group
from ecu.estimation import COMPILE_NOTICE


@pytest.mark.parametrize("name, argv", [
    ("plant", ["--scenario", "nope"]),
    ("plant", ["--no-such-option"]),
    ("ecu", ["--controller", "nope"]),
    ("ecu", ["--set", "bc.k1=nan"]),
])
def test_a_bad_command_line_fails_as_the_command_does(name, argv, tmp_path):
    cmd = subprocess.run([sys.executable, "-m", name, *argv], capture_output=True, text=True, timeout=60)
    node = Node(name, argv, tmp_path / "err")
    assert node.wait(60) == cmd.returncode != 0
    assert node.stderr() == cmd.stderr
    assert node.first_line(1.0) == cmd.stderr.splitlines(keepends=True)[0]


def _ecu(tmp_path, name: str) -> Node:
    group, port = fresh_udp_group()
    return Node("ecu", ["-i", "udp_multicast", "-c", group, "--port", str(port), "--controller", "pid"],
                tmp_path / name)


def test_an_ecu_runs_in_the_callers_environment_and_stops_on_sigterm(tmp_path, monkeypatch):
    monkeypatch.delenv("ETC_XCP_SECRET", raising=False)
    first = _ecu(tmp_path, "first")                 # (the server exists from here on)
    assert first.first_line(120.0, skip=COMPILE_NOTICE).startswith(ECU_BANNER)
    monkeypatch.setenv("ETC_XCP_SECRET", "a secret set after the server started")
    second = _ecu(tmp_path, "second")
    assert second.first_line(120.0, skip=COMPILE_NOTICE).startswith(ECU_BANNER)
    assert open(f"/proc/{first.pid}/comm").read() == "ecu\n"     # (ps -o comm, top, pkill ecu)
    assert first.stop() == 0 and second.stop() == 0          # SIGTERM: the node's clean stop
    warning = "XCP seed & key uses the built-in development secret"
    assert warning in first.stderr() and warning not in second.stderr()
    for node in (first, second):                             # its exit summary, as on a Ctrl-C
        assert "ecu: 0 control steps" in node.stderr() and "ecu: state " in node.stderr().splitlines()[-1]


def test_first_line_gives_up_after_its_timeout(tmp_path):
    group, port = fresh_udp_group()
    # the plant waits up to its handshake time (5 s) for an ECU that never comes; every line it
    # prints meanwhile is skipped
    node = Node("plant", ["-i", "udp_multicast", "-c", group, "--port", str(port), "--scenario", "step"],
                tmp_path / "err")
    assert node.first_line(0.3, skip="plant: ") == ""
    assert node.returncode is None
    node.stop(grace_s=0)
    assert node.returncode is not None


def test_a_node_works_in_the_callers_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    node = Node("ecu", ["--write-a2l", "etc.a2l"], "err")
    assert node.wait(60) == 0, node.stderr()
    assert (tmp_path / "etc.a2l").read_text().startswith("ASAP2_VERSION")


def test_a_script_without_a_main_guard_can_start_nodes(tmp_path):
    # (multiprocessing's forkserver and spawn would run such a script again in every child)
    script = tmp_path / "script.py"
    script.write_text("from bench.nodes import Node\n"
                      "print(Node('plant', ['--scenario', 'nope'], 'err').wait(60))\n")
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert out.stdout == "1\n", out.stderr
    assert (tmp_path / "err").read_text().startswith("plant: error: unknown scenario 'nope'")


def test_a_lost_server_is_an_error_and_the_next_node_gets_a_new_one(tmp_path):
    from bench.nodes import _Server

    group, port = fresh_udp_group()
    node = Node("plant", ["-i", "udp_multicast", "-c", group, "--port", str(port), "--scenario", "step"],
                tmp_path / "err")
    _Server.get().proc.kill()
    with pytest.raises(RuntimeError, match="node server"):
        node.wait(30)
    assert node.stop() is None                           # its exit unknown, but it is stopped
    assert not Path(f"/proc/{node.pid}").exists()
    assert Node("plant", ["--scenario", "nope"], tmp_path / "err2").wait(60) == 1


def test_a_ctrl_c_right_after_the_start_ends_the_node(tmp_path):
    # the server blocks SIGINT; a child that inherited it ignored would run on
    group, port = fresh_udp_group()
    for i in range(5):
        node = Node("ecu", ["-i", "udp_multicast", "-c", group, "--port", str(port), "--controller", "pid"],
                    tmp_path / f"err{i}")
        try:
            os.kill(node.pid, signal.SIGINT)
            # its handler's clean stop (0), or a KeyboardInterrupt before it, as python -m ecu dies (-2)
            assert node.wait(30) in (0, -signal.SIGINT), node.stderr()
        finally:
            node.stop()


def test_a_node_inherits_the_callers_umask_and_cpu_affinity(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    Node("plant", ["--scenario", "nope"], "warm").wait(60)               # (the server exists)
    cpus = os.sched_getaffinity(0)
    old = os.umask(0o077)
    try:
        os.sched_setaffinity(0, {min(cpus)})
        node = Node("ecu", ["--write-a2l", "etc.a2l"], "err")
        assert node.wait(60) == 0
        subprocess.run([sys.executable, "-m", "ecu", "--write-a2l", "real.a2l"], check=True, timeout=60,
                       capture_output=True)
        assert (tmp_path / "etc.a2l").stat().st_mode & 0o777 == (tmp_path / "real.a2l").stat().st_mode & 0o777 \
            == 0o600
        group, port = fresh_udp_group()
        ecu = Node("ecu", ["-i", "udp_multicast", "-c", group, "--port", str(port), "--controller", "pid"], "err2")
        try:
            assert ecu.first_line(120.0, skip=COMPILE_NOTICE).startswith(ECU_BANNER)   # (set by then)
            allowed = next(ln for ln in open(f"/proc/{ecu.pid}/status") if ln.startswith("Cpus_allowed_list"))
            assert allowed.split()[1] == str(min(cpus))
        finally:
            ecu.stop()
    finally:
        os.umask(old)
        os.sched_setaffinity(0, cpus)


def test_an_ecu_ends_the_builder_worker_an_xcp_connection_started(tmp_path, monkeypatch):
    # the worker (ecu/node/builder.py) is shut down by the interpreter's exit, which a forked
    # child must go through as python -m ecu does
    from pyxcp.master import Master

    from bench.xcp import master_app, master_bus, retry

    monkeypatch.setenv("ETC_XCP_SECRET", "test_nodes secret")
    group, port = fresh_udp_group()
    ecu = Node("ecu", ["-i", "udp_multicast", "-c", group, "--port", str(port), "--controller", "bc"],
               tmp_path / "err")
    assert ecu.first_line(120.0, skip=COMPILE_NOTICE).startswith(ECU_BANNER)
    config = bus_config(interface="udp_multicast", channel=group, port=port)
    bus = master_bus(config)
    with Master("can", config=master_app(config), transport_layer_interface=bus) as x:
        retry(x, x.connect)
        deadline, workers = time.monotonic() + 60, []
        while not workers and time.monotonic() < deadline:
            workers = open(f"/proc/{ecu.pid}/task/{ecu.pid}/children").read().split()
            time.sleep(0.1)
        retry(x, x.disconnect)
    bus.shutdown()
    assert workers, "no builder worker started"
    assert ecu.stop() == 0
    deadline = time.monotonic() + 10
    while any(Path(f"/proc/{w}").exists() for w in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(Path(f"/proc/{w}").exists() for w in workers)


def _server_children() -> list[str]:
    from bench.nodes import _Server

    pid = _Server.get().proc.pid
    return open(f"/proc/{pid}/task/{pid}/children").read().split()


def test_a_run_over_its_time_is_an_error_and_leaves_no_node_behind(tmp_path):
    from bench import runner

    Node("plant", ["--scenario", "nope"], tmp_path / "warm").wait(60)     # (the server exists)
    before = set(_server_children())                   # (another test's nodes, if one failed)
    with pytest.raises(runner.RunError, match="the plant did not finish within 0.5 s"):
        runner.run(runner.RunSpec(controller="pid", scenario="test1"), tmp_path, timeout_s=0.5)
    deadline = time.monotonic() + 10
    while set(_server_children()) - before and time.monotonic() < deadline:      # (reaped by the server)
        time.sleep(0.05)
    assert set(_server_children()) - before == set()


def test_a_node_stopping_ignores_a_second_signal():
    # the first SIGTERM or SIGINT unwinds the node; one more while it flushes its log must not
    # raise again inside that flush (a Ctrl-C to the terminal, then the bench's SIGTERM)
    code = ("import os, signal\n"
            "from dbc.cli import Terminate, install_signal_handlers\n"
            "install_signal_handlers()\n"
            "try:\n"
            "    os.kill(os.getpid(), signal.SIGINT)\n"
            "    signal.pause()\n"
            "except Terminate as exc:\n"
            "    try:\n"
            "        for sig in (signal.SIGTERM, signal.SIGINT):\n"
            "            os.kill(os.getpid(), sig)\n"
            "        print('flushed after', exc)\n"
            "    except BaseException as again:\n"
            "        print('cut short by', type(again).__name__)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.stdout == "flushed after SIGINT\n", out.stdout + out.stderr


def test_a_pool_left_by_an_exception_stops_only_its_own_nodes(tmp_path):
    # (a library caller's own node, started outside the pool, runs on)
    from bench.runner import run_pool

    own = _ecu(tmp_path, "own")
    try:
        assert own.first_line(120.0, skip=COMPILE_NOTICE).startswith(ECU_BANNER)
        with pytest.raises(ValueError):
            with run_pool(1) as pool:
                pool.submit(time.sleep, 0.5)
                raise ValueError("the caller's own mistake")
        assert own.wait(1.0) is None
    finally:
        own.stop()


def test_the_server_outlives_a_sigterm_to_the_process_group(tmp_path):
    # it stays to report the nodes' exits (and, once its caller is gone, to stop the rest)
    from bench.nodes import _Server

    node = _ecu(tmp_path, "err")
    try:
        assert node.first_line(120.0, skip=COMPILE_NOTICE).startswith(ECU_BANNER)
        server = _Server.get().proc
        os.kill(server.pid, signal.SIGTERM)
        assert node.stop() == 0 and server.poll() is None       # the exit still reported
    finally:
        node.stop()


def test_a_server_that_cannot_answer_its_caller_stops_its_nodes(tmp_path):
    # the caller's end of the server's output closed (it is dying): the next exit to report
    # fails with EPIPE, and the server stops the nodes still running, as when its input closes
    import json

    import bench.nodes
    from bench.nodes import _process_state

    root = str(Path(bench.nodes.__file__).resolve().parents[1])
    server = subprocess.Popen([sys.executable, "-c", f"import sys; sys.path.insert(0, {root!r}); "
                               "import bench.nodes; bench.nodes.serve()"], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE)
    pids = []
    try:
        for i, extra in enumerate((["--peer-timeout", "2"], [])):     # the first ends by itself
            group, port = fresh_udp_group()
            req = {"id": i, "name": "ecu", "argv": ["-i", "udp_multicast", "-c", group, "--port", str(port),
                                                   "--controller", "pid", *extra],
                   "stderr": str(tmp_path / f"err{i}"), "env": dict(os.environ), "cwd": str(tmp_path),
                   **_process_state()}
            server.stdin.write((json.dumps(req) + "\n").encode())
            server.stdin.flush()
            pids.append(json.loads(server.stdout.readline())["pid"])
        server.stdout.close()
        assert server.wait(60) == 0
        deadline = time.monotonic() + 30
        while Path(f"/proc/{pids[1]}").exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not Path(f"/proc/{pids[1]}").exists()
    finally:
        for pid in pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        if server.poll() is None:
            server.kill()


@pytest.mark.parametrize("fork_holds_the_pipes", [False, True])
def test_a_caller_killed_leaves_no_node_behind(fork_holds_the_pipes, tmp_path):
    # SIGKILL of the caller: nobody is left to stop its nodes but the server, which sees its
    # stdin close or (when a process the caller forked after starting it, as a fork-context
    # pool, holds the pipes' other ends) the caller's exit; each node gets its clean stop
    # (SIGTERM: the exit summary is written)
    script = tmp_path / "script.py"
    script.write_text("import os, time\n"
                      "from bench.nodes import Node\n"
                      "from dbc.bus import fresh_udp_group\n"
                      "group, port = fresh_udp_group()\n"
                      "node = Node('ecu', ['-i', 'udp_multicast', '-c', group, '--port', str(port),\n"
                      "                    '--controller', 'pid'], 'err')\n"
                      "node.first_line(120.0, skip='compiling')\n"
                      f"child = os.fork() if {fork_holds_the_pipes} else 1\n"
                      "if child == 0:\n"
                      "    time.sleep(60)\n"
                      "    os._exit(0)\n"
                      "print(node.pid, child, flush=True)\n"
                      "time.sleep(600)\n")
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True, cwd=tmp_path)
    pids = []
    try:
        node, child = (int(p) for p in proc.stdout.readline().split())
        pids = [node] + ([child] if fork_holds_the_pipes else [])
        proc.kill()
        proc.wait(10)
        deadline = time.monotonic() + 30
        while Path(f"/proc/{node}").exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not Path(f"/proc/{node}").exists()
        if fork_holds_the_pipes:
            assert Path(f"/proc/{child}").exists()               # (it still holds the pipes)
    finally:
        if proc.poll() is None:
            proc.kill()
        for pid in pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
    assert "ecu: 0 control steps" in (tmp_path / "err").read_text()
