"""Run the ECU and the plant as two OS processes over a real python-can bus, and record it.

The nodes are their command lines' own ``main(ARGS)``, forked from a server that has imported
them once (bench.nodes), so that a run does not spend the 0.6 s a fresh interpreter's imports
take per node.

Each run gets its own udp_multicast group and port (``dbc.bus.fresh_udp_group``, hop_limit=0,
so nothing leaves the host and concurrent runs never cross-talk) unless explicit bus arguments
are given (e.g. ``-i socketcan -c vcan0``). The plant records the bus (``plant --log``); the ECU
is stopped with SIGTERM once the plant has finished.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import time
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path

from bench.nodes import Node, started_into, stop
from bench.paper import protocol
from bench.tmpdirs import temp_folder
from dbc.bus import fresh_udp_group
from dbc.cli import UsageError, check_seconds


@dataclass
class RunSpec:
    """One run. ``plant`` names the throttle body (plant.units: ``bench``, the default, the
    frozen production unit; ``nominal``, the ECU's own model; or a plant FILE.toml);
    ``plant_set`` overrides parameters on top of it."""

    controller: str = "sbcklf"
    scenario: str = "step"
    seed: int = 0
    noise: str = "bimodal"
    noise_level_deg: float = 1.0
    mode: str = "lockstep"
    duration_s: float | None = None
    plant: str = "bench"
    plant_set: list[str] = field(default_factory=list)
    ecu_set: list[str] = field(default_factory=list)
    faults: list[str] = field(default_factory=list)      # plant --fault NAME[=VALUE][@START[:END]]
    injects: list[str] = field(default_factory=list)     # ecu --inject NAME=VALUE[@START[:END]]
    bus_args: list[str] | None = None      # None: a fresh udp_multicast group for this run
    bus_options: list[str] = field(default_factory=list)   # its nodes' -b, --timing, ... (bus_args None)
    log_format: str = "blf"                # the plant's log: blf, asc, log or mf4 (ASAM MDF4)
    rt_priority: int | None = None         # both nodes under SCHED_FIFO at this priority

    @property
    def label(self) -> str:
        plant = "" if self.plant == "bench" else f"-{Path(self.plant).stem}"
        return f"{self.controller}-{Path(self.scenario).stem}-seed{self.seed}{plant}"


@dataclass
class RunResult:
    spec: RunSpec
    log: Path
    wall_s: float
    plant_report: str
    ecu_report: str           # the ECU's last line: its state and DTCs at its exit
    ecu_steps: str = ""       # its control-steps line (faults, timeouts; ecu_steps_line)


class RunError(UsageError):
    """A node failed (its one-line error is the message)."""


def last_line(text: str) -> str:
    """The last line of a node's stderr that is not blank (its one-line error or report)."""
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    return lines[-1] if lines else ""


#: How the ECU's banner begins (ecu/cli.py), printed once its bus is open.
ECU_BANNER = "ecu: controller "


@contextlib.contextmanager
def node_pair(ecu_args: list[str], plant_args: list[str], label: str,
              ready_timeout_s: float = 120.0) -> Iterator[tuple[Node, Node]]:
    """``ecu ECU_ARGS``, then, once it is on the bus, ``plant PLANT_ARGS`` (bench.nodes); yields
    (ecu, plant). At the exit both are stopped, the plant first (SIGTERM, their clean stop;
    SIGKILL 10 s later), and their stderr is read (``Node.stderr()`` after the block). RunError
    if the ECU does not start: its one-line error, or no banner within ``ready_timeout_s``."""
    from ecu.estimation import COMPILE_NOTICE      # (imports numba: only where a node is run)

    with temp_folder() as tmp:                      # (etc-bench-PID-...: bench.tmpdirs)
        ecu = Node("ecu", ecu_args, Path(tmp) / "ecu.err")
        # the plant starts once the ECU is on the bus (its banner is printed when the bus is
        # open): a loaded host may take longer to start the ECU than the plant's 5 s handshake
        try:
            banner = ecu.first_line(ready_timeout_s, skip=COMPILE_NOTICE)
        except BaseException:                         # (a Ctrl-C to this process alone, ...)
            ecu.stop()
            raise
        if not banner.startswith(ECU_BANNER):         # an error line (it exits), or no banner at all
            ecu.stop()
            raise RunError(f"{label}: the ECU did not start: {banner.strip() or 'no output'}")
        plant = None
        try:
            plant = Node("plant", plant_args, Path(tmp) / "plant.err")
            yield ecu, plant
        finally:
            for node in (plant, ecu):
                if node is not None:
                    node.stop()
                    node.stderr()                     # (kept: the file goes with the folder)


class _Pool(ThreadPoolExecutor):
    """A ThreadPoolExecutor that keeps the futures it was given and the pids of the nodes its
    tasks start (bench.nodes.started_into)."""

    def __init__(self, jobs: int):
        super().__init__(max_workers=max(1, jobs))
        self.futures: list[Future] = []
        self.nodes: set[int] = set()

    def submit(self, fn, /, *args, **kwargs) -> Future:
        fut = super().submit(self._noted, fn, *args, **kwargs)
        self.futures.append(fut)
        return fut

    def _noted(self, fn, *args, **kwargs):
        with started_into(self.nodes):
            return fn(*args, **kwargs)


@contextlib.contextmanager
def run_pool(jobs: int) -> Iterator[ThreadPoolExecutor]:
    """A pool of ``jobs`` threads for :func:`run`. Left by an exception (a Ctrl-C, etc-bench's
    SIGTERM), it cancels the runs not yet started, where the plain executor's exit would start
    every queued run, and ends those under way: their nodes get SIGTERM (bench.nodes.stop: a
    SIGTERM to this process alone reaches no node; the nodes of this pool's runs only), again
    until each run has returned, so a node that one of them started meanwhile is stopped too."""
    pool = _Pool(jobs)
    try:
        yield pool
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        while not all(fut.done() for fut in pool.futures):
            stop(pool.nodes)
            wait(pool.futures, timeout=0.2)
        pool.shutdown(wait=True)
        raise
    pool.shutdown(wait=True)


def ecu_steps_line(stderr_text: str) -> str:
    """The ECU's exit line that counts its control steps (``ecu: N control steps; faults: ...``)
    among its stderr lines (the banner, warnings and the other summary lines around it), or ""."""
    return next((ln for ln in stderr_text.splitlines() if re.match(r"ecu: \d+ control steps", ln)), "")


def check(spec: RunSpec) -> None:
    """What a run asks of its nodes, checked as they will check it, before any node starts: the
    seed, scenario, duration and sensor noise (plant.noise.rng_for, plant.scenarios.get,
    dbc.cli.check_seconds, plant.noise.make_noise), the plant and its overrides (plant.units, and
    that its frames carry them: plant.units.check_bus), its faults
    (plant.faults.parse_fault), the ECU's controller (ecu.control.registry.controller_class) and every controller's settings (check_all),
    calibration overrides (ecu.calibration.load) and injections
    (ecu.diagnostics.inject.parse_inject). A one-line UsageError for the first wrong."""
    import dbc
    from dbc.cli import parse_assignments
    from ecu import calibration
    from ecu.control.registry import check_all, controller_class
    from ecu.diagnostics.inject import parse_inject
    from plant import scenarios, units
    from plant.faults import parse_fault
    from plant.noise import make_noise, rng_for

    try:
        controller_class(spec.controller)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    check_seconds(spec.duration_s, "--duration")
    try:
        rng_for(spec.seed, "check")
        scenarios.get(spec.scenario)
        if spec.duration_s is not None:
            scenarios.check_duration(spec.duration_s)
        make_noise(spec.noise, spec.noise_level_deg)
        plant = units.load(spec.plant).with_overrides(parse_assignments(spec.plant_set, "--plant-set"))
        units.check_bus(plant.params, dbc.Codec(dbc.load()))    # (the nodes' DBC: the packaged one)
        for text in spec.faults:
            try:
                parse_fault(text)
            except ValueError as exc:         # (named as --inject's are)
                raise UsageError(f"--fault: {exc}") from None
        cal = calibration.load(overrides=parse_assignments(spec.ecu_set, "--ecu-set"))
        check_all(cal, float(cal["actuator"]["control_period_s"]))
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    for text in spec.injects:
        try:
            parse_inject(text)
        except ValueError as exc:
            raise UsageError(f"--inject: {exc}") from None


def compile_node_kernels(params=None) -> None:
    """The ECU's and the plant's kernels compiled (or loaded) in this process, one line each on
    a cold cache (a fresh checkout; nothing on a warm one): the nodes that runs start then load
    numba's cache instead of compiling, silently and, for parallel runs, side by side.
    ``params``: the plant's (plant.params.ThrottleParams; Table 1 when None)."""
    from bench.commands.common import PROG
    from dbc.jit import compile_notice
    from ecu import estimation
    from plant.node import compile_kernels
    from plant.params import ThrottleParams

    estimation.warm_up(PROG)
    with compile_notice(f"{PROG}: compiling the plant's kernels (first run only; numba caches them)"):
        compile_kernels(params if params is not None else ThrottleParams())


def run(spec: RunSpec, out_dir: str | Path, timeout_s: float = 600.0) -> RunResult:
    """Run one scenario over the bus; returns where the log is. Raises RunError if a node fails.

    The plant records into a file of its own (``.LABEL.partial.FMT``), renamed to the run's log
    ``LABEL.FMT`` when the plant has ended well (also when stopped: a Ctrl-C's run is logged as
    far as it went): a run that fails leaves the log of an earlier run by that name as it was
    (the results.json kept beside it names it), its own kept as ``LABEL.failed.FMT``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    log = out_dir / f"{spec.label}.{spec.log_format}"
    part = out_dir / f".{spec.label}.partial.{spec.log_format}"
    failed_log = out_dir / f"{spec.label}.failed.{spec.log_format}"
    if spec.bus_args is None:
        group, port = fresh_udp_group()
        bus_args = ["-i", "udp_multicast", "-c", group, "--port", str(port), *spec.bus_options]
    else:
        bus_args = list(spec.bus_args)
    ecu_cmd = [*bus_args, "--controller", spec.controller, "--peer-timeout", "30"]
    for key, value in protocol(spec.controller, spec.scenario).items():   # the paper's Remark 5
        ecu_cmd += ["--set", f"{key}={value}"]
    if spec.mode == "lockstep":
        # the plant paces its ETC_TPS frames by the ECU's answers, not by the wall clock: only the
        # backstop applies (ecu.node.watchdog: the cyclic guess can take a lockstep plant that a
        # loaded host slows to real time for a cyclic sender, and trip on its next pause)
        ecu_cmd += ["--set", "safety.tps_deadline=backstop"]
    for item in spec.ecu_set:                      # after the protocol: the user's own win
        ecu_cmd += ["--set", item]
    for item in spec.injects:
        ecu_cmd += ["--inject", item]
    plant_cmd = [*bus_args, "--scenario", spec.scenario, "--mode", spec.mode, "--seed", str(spec.seed),
                 "--noise", spec.noise, "--noise-level", str(spec.noise_level_deg), "--plant", spec.plant,
                 "--log", str(part)]
    if spec.duration_s is not None:
        plant_cmd += ["--duration", str(spec.duration_s)]
    for item in spec.plant_set:
        plant_cmd += ["--set", item]
    for item in spec.faults:
        plant_cmd += ["--fault", item]
    if spec.rt_priority is not None:
        ecu_cmd += ["--rt-priority", str(spec.rt_priority)]
        plant_cmd += ["--rt-priority", str(spec.rt_priority)]
    start = time.perf_counter()
    try:
        with node_pair(ecu_cmd, plant_cmd, spec.label) as (ecu, plant):
            if plant.wait(timeout_s) is None:
                raise RunError(f"{spec.label}: the plant did not finish within {timeout_s:g} s")
    except RunError as exc:
        raise RunError(f"{exc}{_set_aside(part, failed_log)}") from None
    except BaseException:                          # (a Ctrl-C, a SIGTERM: the run's log as far as it went)
        _set_aside(part, log)
        raise
    ecu_err, plant_err = ecu.stderr(), plant.stderr()
    wall = time.perf_counter() - start
    if plant.returncode != 0:
        ecu_hint = last_line(ecu_err) if ecu.returncode not in (0, -signal.SIGTERM) else ""
        # an exit code of its own is the plant's error; a signal's (-N: the bench stopping the
        # runs under way, SIGTERM again while it flushed) is a run stopped, logged as far as it went
        failed = plant.returncode is None or plant.returncode > 0
        dest = failed_log if failed else log
        raise RunError(f"{spec.label}: {last_line(plant_err).replace(str(part), str(dest)) or 'plant failed'}"
                       + (f" [{ecu_hint}]" if ecu_hint else "") + _set_aside(part, dest))
    _set_aside(part, log)
    return RunResult(spec, log, wall, last_line(plant_err).replace(str(part), str(log)), last_line(ecu_err),
                     ecu_steps_line(ecu_err))


def _set_aside(part: Path, name: Path) -> str:
    """The plant's log ``part`` (and an .mf4 log's spool beside it) renamed to ``name``; what to
    add to a failed run's error: where its log went ("" where the plant wrote none)."""
    spool, kept = Path(f"{part}.blf"), Path(f"{name}.blf")   # (dbc.recorder: an .mf4 log not yet converted)
    if spool.exists() and not kept.exists():
        os.replace(spool, kept)
    if not part.exists():
        return ""
    os.replace(part, name)
    return f" (its log: {name})"
