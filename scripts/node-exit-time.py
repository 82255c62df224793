"""How long `python -m ecu` and `python -m plant` take to exit after SIGTERM, and the ECU's
controller-builder worker after ``close()`` (docs/speed.md).

Each node is started on a fresh loopback udp_multicast group (hop_limit 0: nothing leaves the
host), given 1 s after its banner, sent SIGTERM; the time to its exit is printed, five starts
each, with the median. Each worker builds pid once, then is closed: the time to its process's
exit. Run it with PYTHONPATH set to another tree to measure that tree."""

import signal
import statistics
import subprocess
import sys
import time

from dbc.bus import fresh_udp_group

RUNS = 5


def report(what: str, times: list[float]) -> None:
    print(f"{what}, median {statistics.median(times):.2f} s of {len(times)} ({', '.join(f'{t:.2f}' for t in times)})")


def node_exits() -> None:
    for node in ("ecu", "plant"):
        times = []
        for _ in range(RUNS):
            group, port = fresh_udp_group()
            args = [sys.executable, "-m", node, "-i", "udp_multicast", "-c", group, "--port", str(port)]
            if node == "plant":
                args += ["--mode", "realtime", "--peer-timeout", "60"]
            proc = subprocess.Popen(args, stderr=subprocess.PIPE, text=True)
            proc.stderr.readline()                  # the banner: the bus is open
            time.sleep(1.0)
            start = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            proc.communicate(timeout=30)
            times.append(time.monotonic() - start)
        report(f"{node}: SIGTERM to exit", times)


def worker_exits() -> None:
    from ecu import calibration
    from ecu.node.builder import ControllerBuilder

    times = []
    for _ in range(RUNS):
        builder = ControllerBuilder()
        builder.submit(("pid",), calibration.load(), 1e-3)
        while not builder.done(0.1):
            pass
        processes = list(builder._executor._processes.values())
        start = time.monotonic()
        builder.close()
        for p in processes:
            p.join()
        times.append(time.monotonic() - start)
    report("builder worker: close() to exit", times)


if __name__ == "__main__":                          # (the worker is a spawned process)
    node_exits()
    worker_exits()
