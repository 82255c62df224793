"""How long `python -m ecu` and `python -m plant` take to exit after SIGTERM (docs/speed.md).

Each node is started on a fresh loopback udp_multicast group (hop_limit 0: nothing leaves the
host), given 1 s after its banner, sent SIGTERM; the time to its exit is printed, five starts
each, with the median. Run it with PYTHONPATH set to another tree to measure that tree."""

import signal
import statistics
import subprocess
import sys
import time

from dbc.bus import fresh_udp_group

RUNS = 5

for node in ("ecu", "plant"):
    times = []
    for _ in range(RUNS):
        group, port = fresh_udp_group()
        args = [sys.executable, "-m", node, "-i", "udp_multicast", "-c", group, "--port", str(port)]
        if node == "plant":
            args += ["--mode", "realtime", "--peer-timeout", "60"]
        proc = subprocess.Popen(args, stderr=subprocess.PIPE, text=True)
        proc.stderr.readline()                      # the banner: the bus is open
        time.sleep(1.0)
        start = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=30)
        times.append(time.monotonic() - start)
    print(f"{node}: SIGTERM to exit, median {statistics.median(times):.2f} s of {RUNS} "
          f"({', '.join(f'{t:.2f}' for t in times)})")
