"""``etc-bench tune``: the one fair tuning procedure (bench.tune); writes a calibration file."""

from __future__ import annotations

import argparse

from bench.names import MAX_VARIANTS, QUANTILES, SWEEP_TESTS
from dbc.cli import UsageError, check_count, parse_assignments, parse_names
from ecu import calibration
from ecu.control.registry import CONTROLLERS, check_all

#: ``--sweep``'s variants: their seed and the scenario they are tuned on, unless given.
SWEEP_SEED, SWEEP_SCENARIO = 101, "tune"


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("tune", help="tune controllers with the one fair procedure; writes a calibration file")
    p.add_argument("--controllers", default=",".join(CONTROLLERS), help="comma-separated (default: all seven)")
    p.add_argument("--budget", type=int, default=400, help="objective evaluations per controller (default 400)")
    p.add_argument("--jobs", type=int, default=2, help="controllers tuned in parallel (default 2)")
    p.add_argument("--out", default="tuned-calibration.toml", metavar="FILE",
                   help="the calibration file written (default tuned-calibration.toml)")
    p.add_argument("--sweep", type=int, default=None, metavar="N",
                   help="tune for a quantile of J over N sweep variants instead (fast path; default off; "
                        f"at most {MAX_VARIANTS})")
    p.add_argument("--quantile", default=None, choices=QUANTILES, help="with --sweep: median (default) or p95")
    p.add_argument("--sweep-seed", type=int, default=None, metavar="S", help="with --sweep: the variants' seed "
                   f"(default {SWEEP_SEED})")
    p.add_argument("--sweep-scenario", default=None, metavar="NAME", help=f"with --sweep: default {SWEEP_SCENARIO!r}")
    p.add_argument("--ecu-set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="a calibration setting to tune with (repeatable): held in every evaluation, "
                        "or the start of a searched one, and written into the file")
    p.set_defaults(func=_do_tune, outputs={"out": "file"})


def _do_tune(args: argparse.Namespace) -> int:
    from bench import tune

    names = parse_names(args.controllers, tune.SPACES, "controller")
    if args.budget < 6:
        raise UsageError("--budget must be at least 6 evaluations")
    check_count(args.jobs, "--jobs")
    sweep = None
    if args.sweep is not None:                # (0 is no "default off": refused below)
        scenario = SWEEP_SCENARIO if args.sweep_scenario is None else args.sweep_scenario
        seed = SWEEP_SEED if args.sweep_seed is None else args.sweep_seed
        if args.sweep < 1 or scenario not in SWEEP_TESTS or seed < 0:
            raise UsageError(f"--sweep needs N >= 1, --sweep-scenario one of {', '.join(SWEEP_TESTS)} "
                             "and --sweep-seed >= 0")
        if args.sweep > MAX_VARIANTS:
            raise UsageError(f"--sweep must be at most {MAX_VARIANTS} variants, got {args.sweep}")
        sweep = {"n": args.sweep, "quantile": args.quantile or "median", "seed": seed, "scenario": scenario}
    elif args.sweep_seed is not None or args.sweep_scenario is not None or args.quantile is not None:
        raise UsageError("--quantile, --sweep-seed and --sweep-scenario need --sweep N")
    held = parse_assignments(args.ecu_set, "--ecu-set")
    try:
        cal = calibration.load(overrides=held)    # (not 400 evaluations of J = 1e3)
        check_all(cal, float(cal["actuator"]["control_period_s"]))
    except ValueError as exc:
        raise UsageError(f"--ecu-set: {exc}") from None
    tune.run(names, args.budget, args.out, args.jobs, sweep, held)
    return 0
