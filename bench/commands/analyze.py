"""``etc-bench analyze LOG``: score a recorded log (.blf, .asc, candump .log, .mf4)."""

from __future__ import annotations

import argparse

import dbc
from bench.commands.common import MAX_MISSING_PCT, check_losses, format_score
from dbc.cli import UsageError, write_file


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("analyze", help="score a recorded log (.blf, .asc, candump .log, .mf4)")
    p.add_argument("log", help="the log; its frames are read with the packaged etc.dbc (a log that holds none "
                               "of its ETC frames, recorded under another DBC, is refused)")
    p.add_argument("--start", type=float, default=None, metavar="S",
                   help="score from S seconds (default: from the first move of each reference)")
    p.add_argument("--json", default=None, metavar="FILE", help="write the score as one results.json record")
    p.add_argument("--max-missing", type=float, default=MAX_MISSING_PCT, metavar="PCT",
                   help=f"refuse a log with more than PCT %% of its steps missing (default {MAX_MISSING_PCT:g})")
    p.add_argument("--plant", default=None, metavar="bench|nominal|FILE.toml",
                   help="the plant the time-optimal limits are computed on (default: the bench unit)")
    p.add_argument("--plant-set", action="append", default=[], metavar="NAME=VALUE",
                   help="a throttle-body parameter of that plant (repeatable; refused if the plant's frames cannot "
                        "carry it: supply_V within ETC_SUPPLY's range, the stops within ETC_PLANT_TRUTH's)")
    p.set_defaults(func=_do_analyze, outputs={"json": "file"}, inputs=("log",))


def _do_analyze(args: argparse.Namespace) -> int:
    import json
    import math

    from bench.logs import read_log
    from bench.metrics import score
    from bench.report import sanitize
    from dbc.cli import parse_assignments
    from plant import units

    if args.start is not None and not (math.isfinite(args.start) and args.start >= 0):
        raise UsageError(f"--start must be a time >= 0 s, got {args.start:g}")
    if not (math.isfinite(args.max_missing) and 0 <= args.max_missing <= 100):
        raise UsageError(f"--max-missing must be a percentage in 0..100, got {args.max_missing:g}")
    try:
        plant = units.load(args.plant)
        params = plant.params.with_overrides(parse_assignments(args.plant_set, "--plant-set"))
        units.check_bus(params, dbc.Codec(dbc.load()))    # (a plant whose frames this DBC cannot carry)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    run = read_log(args.log)
    if run.etc_frames == 0:
        raise UsageError(_foreign(args.log, run))
    if len(run) == 0:
        rejected = ", ".join(f"{k} {v}" for k, v in sorted(run.bad_frames.items()))
        raise UsageError(f"{args.log}: no control steps in this log (no {dbc.STATUS} frames answering a {dbc.TRUTH} frame)"
                         + (f"; rejected frames: {rejected} (recorded under another DBC?)" if rejected else ""))
    end = float(run.t[-1])
    if args.start is not None and args.start > end:
        raise UsageError(f"{args.log}: --start {args.start:g} s is past the end: the log ends at {end:.3f} s "
                         "(its last step)")
    check_losses(run, args.log, args.max_missing)
    s = score(run, args.start)
    print(f"{args.log}: {len(run)} steps ({run.t[-1] - run.t[0] + 1e-3:.3f} s), scored from {s.start_s:.3f} s")
    print(format_score(s))
    if run.bad_frames:
        print("rejected frames: " + ", ".join(f"{k} {v}" for k, v in sorted(run.bad_frames.items())))
    if args.json:
        from bench.scoring import score_record    # (the time-optimal limits: scipy's integrator)

        rec = {"controller": None, "test": None, "seed": None, "noise": None, "noise_level_deg": None}
        rec.update(score_record(run, params, args.start))
        rec.update({"log": str(args.log), "plant": plant.name, "plant_set": list(args.plant_set),
                    "bad_frames": dict(run.bad_frames)})
        try:
            write_file(args.json, json.dumps(sanitize(rec), indent=2) + "\n")
        except OSError as exc:
            raise UsageError(f"cannot write {args.json}: {exc.strerror or exc}") from None
    return 0


def _foreign(log: str, run) -> str:
    """The error for a log that holds none of the frames analyze reads (recorded under another
    DBC, or of another bus): the DBC used, the frames read and the IDs it does not know."""
    names = ", ".join((dbc.TRUTH, dbc.TPS, dbc.PEDAL, dbc.STATUS, dbc.MOTOR_CMD))
    out = (f"{log}: no control steps: the log holds none of the frames {names} of {dbc.DBC_PATH} "
           f"({run.frames} frame(s) read")
    if run.unknown_ids:
        ids = sorted(run.unknown_ids)
        shown = ", ".join(f"0x{i:03X}" for i in ids[:5]) + (", ..." if len(ids) > 5 else "")
        out += (f", {sum(run.unknown_ids.values())} of them on {len(ids)} ID(s) that DBC does not know: "
                f"{shown}); recorded under another DBC?")
        return out
    return out + ")"
