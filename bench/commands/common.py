"""What several ``etc-bench`` subcommands share: the program name, the bus arguments passed on
to the nodes, the ``--plant`` and ``--log-format`` arguments, a run's score as text and the
check for missing steps of a log."""

from __future__ import annotations

import argparse
import sys

import dbc
from dbc.cli import UsageError

PROG = "etc-bench"

#: The bus log formats a run can record (python-can's writers, mf4 by asammdf).
LOG_FORMATS = ("blf", "asc", "log", "mf4")

#: analyze refuses a log with more than this percentage of its steps missing (see check_losses).
MAX_MISSING_PCT = 1.0


def add_run_bus_arguments(p: argparse.ArgumentParser) -> None:
    """The bus arguments of a command that starts its own node pair (run, experiment, daq,
    cal-latency), with help that says what happens without them: unlike the nodes' own
    commands, such a run reads no python-can configuration (~/.canrc, CAN_INTERFACE), so that
    concurrent runs never share a bus by accident."""
    from dbc.bus import add_bus_arguments

    add_bus_arguments(p)
    group = next(g for g in p._action_groups if g.title == "bus arguments")
    group.description = ("Without -i: each run on a fresh udp_multicast group of its own on this host "
                         "(hop_limit 0): the bus is not taken from python-can's configuration (~/.canrc, "
                         "CAN_INTERFACE, CAN_CHANNEL); -b, --timing, --fd, --bus-kwargs go to its nodes. "
                         "With -i (and -c ...), or -c or --port: the nodes run on that bus, one run at a time.")
    for action in group._group_actions:
        if action.dest == "interface":
            action.help = "the python-can interface for the nodes (default: a fresh udp_multicast group)"


def bus_args(args: argparse.Namespace) -> list[str] | None:
    """The bus arguments to pass to the nodes when they name a bus (-i, -c or --port): all of
    them; None for a fresh udp_multicast group (whose nodes get :func:`bus_options`)."""
    if getattr(args, "interface", None) == "virtual":
        raise UsageError("-i virtual: python-can's in-process bus reaches no other process, and a run's ECU "
                         "and plant are two (udp_multicast, the default, or socketcan reach one another)")
    named = any(getattr(args, key, None) is not None for key in ("interface", "channel", "port"))
    return _bus_words(args) if named else None


def bus_options(args: argparse.Namespace) -> list[str]:
    """Without a bus named (-i, -c, --port): the bus options given (-b, --timing, --fd,
    --data-bitrate, --bus-kwargs), for the nodes on the fresh udp_multicast group; else none
    (they are in :func:`bus_args`)."""
    return [] if bus_args(args) is not None else _bus_words(args)


def _bus_words(args: argparse.Namespace) -> list[str]:
    """Every bus argument given, as the nodes' command line takes it."""
    out: list[str] = []
    for key, flag in (("interface", "-i"), ("channel", "-c"), ("bitrate", "-b"), ("port", "--port"),
                      ("data_bitrate", "--data-bitrate")):
        if key in args and getattr(args, key) is not None:
            out += [flag, str(getattr(args, key))]
    if getattr(args, "fd", None):
        out.append("--fd")
    if getattr(args, "timing", None) is not None:     # python-can's BitTiming(Fd): a mapping of its parameters
        out += ["--timing", *(f"{k}={v}" for k, v in args.timing.items())]
    if "bus_kwargs" in args and args.bus_kwargs:
        out += ["--bus-kwargs", *(f"{k}={v}" for k, v in args.bus_kwargs.items())]
    return out


def session_bus(args: argparse.Namespace) -> tuple[list[str], dict]:
    """The bus of a command that runs a node pair and listens itself (daq, cal-latency): the
    nodes' bus arguments and python-can's configuration of the same bus for this process's own
    buses (the XCP master, a listener). The bus arguments given, or a fresh udp_multicast group
    (hop_limit 0) of its own."""
    from dbc.bus import bus_config, fresh_udp_group

    given = bus_args(args)
    if given is not None:
        return given, bus_config(args)
    group, port = fresh_udp_group()
    return (["-i", "udp_multicast", "-c", group, "--port", str(port), *bus_options(args)],
            bus_config(args, interface="udp_multicast", channel=group, port=port))


def add_plant_argument(p: argparse.ArgumentParser) -> None:
    """``--plant NAME|FILE.toml`` (run, experiment): the plant's own option (plant.units)."""
    from plant import units

    units.add_plant_argument(p, "; --plant-set overrides parameters on top of it")


def add_log_format(parser: argparse.ArgumentParser,
                   help_text: str = "format of the recorded bus logs (mf4: ASAM MDF4, needs the [mdf] extra; "
                                    "default blf)") -> None:
    """``--log-format {blf,asc,log,mf4}``, default blf; ``help_text`` says which logs it formats."""
    parser.add_argument("--log-format", default="blf", choices=LOG_FORMATS, help=help_text)


def format_score(s) -> str:
    """One paragraph of a run's metrics (bench.metrics.Score), each reference labelled."""
    parts = "".join(f", TEB {k} {v:.4f}" for k, v in s.teb_parts.items())
    resp = f"{s.response_s:.4f} s over {len(s.edges)} rising edge(s)" if s.edges else "- (no rising edge)"
    out = (f"vs ECU target:    MAX {s.max_deg:.4f} deg   RMS {s.rms_deg:.4f} deg   SSEB {s.sseb_deg:.4f} deg   "
           f"TEB {s.teb_deg:.4f} deg{parts}\n                  lag at 90 % {resp}\n")
    d = s.demand
    if d.samples:
        dparts = "".join(f", TEB {k} {v:.4f}" for k, v in d.teb_parts.items())
        dresp = (f"{d.rise_s:.4f} s from the start of the rise, over {len(d.edges)} rising edge(s)"
                 if d.edges else "- (no rising edge)")
        out += (f"vs driver demand: MAX {d.max_deg:.4f} deg   RMS {d.rms_deg:.4f} deg   SSEB {d.sseb_deg:.4f} deg   "
                f"TEB {d.teb_deg:.4f} deg{dparts}\n                  response {dresp}\n"
                f"target lag behind the demand {s.target_lag_s * 1e3:.2f} ms\n")
    else:
        out += "vs driver demand: - (no ETC_PEDAL frames in the log)\n"
    return out + (f"raw sensor error RMS {s.raw_rms_deg:.4f} deg   estimate error RMS {s.est_rms_deg:.4f} deg")


def check_losses(run, log, max_missing_pct: float = MAX_MISSING_PCT) -> None:
    """Warn (one line on stderr each, with the count) on unreadable lines or objects, on a
    truncated file, on frames out of order, on ETC_TPS frames missing at steps that have
    their TRUTH frame (count and where: such a step is scored, its raw angle unknown), on
    ETC_PEDAL frames missing (the demand at the steps between the samples around them is
    unknown, left out of the demand_* scores) and on any missing step; refuse (UsageError) above
    ``max_missing_pct`` per cent of the steps missing, the steps a truncated file lost after its
    cut (``run.cut_steps``, estimated from the frames its header lists) counted with them: they
    are unknown; and above it of the steps without the driver's demand (those and the steps in
    gaps of pedal frames). Why 1 %: a missing step can hold any error up to MAX, so with a fraction f
    missing the RMS is uncertain by up to sqrt(RMS^2 + f MAX^2) - RMS, and MAX itself may be the
    lost sample; at f = 1 % and today's test-1 figures (RMS 0.10, MAX 0.36 deg) that bound is 6 %
    of the RMS, the same order as the difference between two controllers worth ranking; above
    it the table would rank noise."""
    bad = run.bad_frames
    if bad.get("unreadable"):
        print(f"{PROG}: warning: {log}: {bad['unreadable']} unreadable line(s) or object(s) skipped",
              file=sys.stderr)
    if bad.get("truncated"):
        print(f"{PROG}: warning: {log}: truncated: {bad['truncated']} of the {run.frames + bad['truncated']} "
              f"frames its header lists are missing, about {run.cut_steps} steps after the cut",
              file=sys.stderr)
    if bad.get("unended"):
        from bench.logs import unended_why

        print(f"{PROG}: warning: {log}: cut: {unended_why(log)}; "
              "the steps after the cut are unknown and not counted as missing", file=sys.stderr)
    if bad.get("out_of_order"):
        print(f"{PROG}: warning: {log}: {bad['out_of_order']} frames out of order (timestamps more than "
              "half a tick before their tick's TRUTH frame: a replayed or duplicated block?), skipped",
              file=sys.stderr)
    if run.missing_tps:
        print(f"{PROG}: warning: {log}: {run.missing_tps} {dbc.TPS} frame(s) missing at steps that have their "
              f"{dbc.TRUTH} frame ({len(run.tps_gaps)} gap(s), at {_where(run.tps_gaps)}): their raw sensor "
              "angle is unknown, left out of the raw RMS", file=sys.stderr)
    cut = run.cut_steps
    missing, expected = run.missing_steps + cut, max(run.steps_expected, len(run)) + cut
    unknown = run.demand_unknown_steps
    if run.missing_pedal:
        print(f"{PROG}: warning: {log}: {run.missing_pedal} {dbc.PEDAL} frame(s) missing ({len(run.pedal_gaps)} "
              f"gap(s), at {_where([(k, n) for k, n, _ in run.pedal_gaps])}): the driver's demand is unknown at "
              f"{unknown} scored step(s), left out of the demand_* scores (never interpolated over)", file=sys.stderr)
    if missing:
        pct = 100.0 * missing / expected
        longest = max((n for _, n in run.gaps), default=0)
        after = f", {cut} of them after the cut" if cut else ""
        print(f"{PROG}: warning: {log}: {missing} of {expected} steps missing ({pct:.2f} %; "
              f"{len(run.gaps)} gap(s) of TRUTH frames, longest {longest} steps{after})", file=sys.stderr)
        if pct > max_missing_pct:
            raise UsageError(f"{log}: {missing} of {expected} steps missing ({pct:.2f} %), more than "
                             f"{max_missing_pct:g} %: refusing to score (--max-missing PCT to change)")
    # the demand_* scores lack the missing steps and those in gaps of pedal frames: the same rule
    if unknown and 100.0 * (missing + unknown) / expected > max_missing_pct:
        raise UsageError(f"{log}: the driver's demand is unknown at {missing + unknown} of {expected} steps "
                         f"({100.0 * (missing + unknown) / expected:.2f} %: {missing} missing, {unknown} in gaps of "
                         f"{dbc.PEDAL} frames), more than {max_missing_pct:g} %: refusing to score "
                         "(--max-missing PCT to change)")


def _where(gaps, shown: int = 5) -> str:
    """The first ``shown`` of ``gaps`` ((first step, length) each) as steps, and how many more."""
    parts = [f"step {k}" if n == 1 else f"steps {k}-{k + n - 1}" for k, n in gaps[:shown]]
    more = f" and {len(gaps) - shown} more" if len(gaps) > shown else ""
    return ", ".join(parts) + more
