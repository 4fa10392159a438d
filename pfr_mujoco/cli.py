"""Command line: ``pfr-mujoco run | check | compare | sweep | bench | maneuver | vehicle``.

Exit codes: 0 pass, 1 verdict failure, 2 invalid input, 3 simulation/solver fault, 4 I/O error,
130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

from . import __version__

EXIT_PASS = 0
EXIT_VERDICT = 1
EXIT_INVALID = 2
EXIT_FAULT = 3
EXIT_IO = 4
EXIT_INTERRUPTED = 130


def _cmd_vehicle(args: argparse.Namespace) -> int:
    from .vehicle import VehicleParams, parse_mu

    params = VehicleParams()
    mu = parse_mu(args.mu)
    summary = params.summary_json(mu)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        for k, val in summary.items():
            print(f"{k:36s} {val}")
    return EXIT_PASS


def _cmd_maneuver(args: argparse.Namespace) -> int:
    from .maneuvers import run_maneuver
    from .vehicle import VehicleParams, parse_mu

    amplitude = None if args.amplitude_deg is None else math.radians(args.amplitude_deg)
    args.mu = parse_mu(args.mu)
    vehicle = VehicleParams()
    if args.tyre:
        vehicle = vehicle.replace(tyre=vehicle.tyre.__class__(law=args.tyre))
    print(
        f"{args.name}: {args.speed_kmh:.1f} km/h, mu {args.mu}, "
        f"amplitude {args.amplitude_deg if args.amplitude_deg is not None else 'default'} deg "
        f"(road wheel), tyre {vehicle.tyre.law}",
        file=sys.stderr,
    )
    res = run_maneuver(args.name, speed=args.speed_kmh / 3.6, amplitude=amplitude, mu=args.mu,
                       vehicle=vehicle)
    if args.trace:
        res.write_csv(args.trace)
        print(f"trace: {args.trace} ({len(res.trace['t'])} rows)", file=sys.stderr)
    width = max(len(k) for k in res.summary)
    for k, val in res.summary.items():
        shown = f"{val:.4f}" if isinstance(val, float) else str(val)
        print(f"{k:{width}s}  {shown}")
    if args.json:
        print(json.dumps(res.summary))
    return EXIT_PASS


def _cmd_run(args: argparse.Namespace) -> int:
    import os
    from pathlib import Path

    from .planning.mpc import JIT_ENV
    from .sim.runner import OutputError, run_scenario, summary_line

    if args.jit:
        os.environ[JIT_ENV] = "1"
    out = Path(args.out) if args.out else Path("runs") / f"{Path(args.scenario).stem}-{args.planner}"
    print(f"running {args.scenario} with planner {args.planner} -> {out}/", file=sys.stderr)
    try:
        res = run_scenario(args.scenario, planner=args.planner, out=out,
                           overrides=tuple(args.set or ()), record=not args.no_record)
    except OutputError as exc:
        print(f"pfr-mujoco: I/O error: {exc}", file=sys.stderr)
        return EXIT_IO
    print(summary_line(res.verdict))
    print(f"verdict: {out / 'verdict.json'}")
    return res.exit_code


def _cmd_check(args: argparse.Namespace) -> int:
    from .record.check import check_main

    return check_main(args.recording, args.json)


def build_parser() -> argparse.ArgumentParser:
    from .bench import register as register_bench
    from .compare import register as register_compare
    from .maneuvers import MANEUVERS
    from .planning.pfr import PLANNERS
    from .sweep import register as register_sweep

    p = argparse.ArgumentParser(prog="pfr-mujoco", description=__doc__.splitlines()[0])
    p.add_argument("--version", action="version", version=f"pfr-mujoco {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    v = sub.add_parser("vehicle", help="print the vehicle parameter set (SI)")
    v.add_argument("--json", action="store_true", help="print JSON")
    v.add_argument("--mu", default="dry", help="road friction: a number or dry|wet|snow|ice")
    v.set_defaults(func=_cmd_vehicle)

    m = sub.add_parser("maneuver", help="open-loop handling manoeuvre on the MuJoCo plant")
    m.add_argument("name", choices=MANEUVERS)
    m.add_argument("--speed-kmh", type=float, required=True, help="entry speed [km/h]")
    m.add_argument("--amplitude-deg", type=float, default=None,
                   help="road-wheel steer amplitude [deg] (steering wheel = 16 x this)")
    m.add_argument("--mu", default="dry",
                   help="road friction: a number or dry (0.85) | wet (0.5) | snow (0.25) | ice (0.1)")
    m.add_argument("--tyre", choices=("fiala", "linear", "pacejka"), default=None, help="tyre law")
    m.add_argument("--trace", default=None, help="write the time trace to this CSV file")
    m.add_argument("--json", action="store_true", help="also print the summary as one JSON line")
    m.set_defaults(func=_cmd_maneuver)

    r = sub.add_parser("run", help="run a scenario headless and write a verdict")
    r.add_argument("scenario", help="scenario TOML file (see scenarios/)")
    r.add_argument("--planner", default="pfr", choices=PLANNERS,
                   help="planner: pfr (PFR-BPPS, default), pf_mp, mb_mp")
    r.add_argument("--out", default=None, help="output directory (default runs/SCENARIO-PLANNER)")
    r.add_argument("--no-record", action="store_true", help="do not write the Rerun recording")
    r.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a scenario key, e.g. --set ego.speed=25 (repeatable)")
    r.add_argument("--jit", action="store_true",
                   help="compile the planner's functions (about 2x faster solves; the first "
                        "build of a configuration takes 10-30 s and is cached)")
    r.set_defaults(func=_cmd_run)

    c = sub.add_parser("check", help="recompute the verdict of a recording (run.rrd)")
    c.add_argument("recording", help="a run.rrd written by pfr-mujoco run")
    c.add_argument("--json", default=None, metavar="OUT", help="also write the verdict JSON here")
    c.set_defaults(func=_cmd_check)

    register_compare(sub)
    register_sweep(sub)
    register_bench(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    import os

    # The loop is single-threaded by design (one core per run, one run per core in sweeps):
    # BLAS worker threads only spin on the tiny arrays of the hot path. Must precede numpy.
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    from .vehicle import ParameterError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ParameterError as exc:
        print(f"pfr-mujoco: invalid input: {exc}", file=sys.stderr)
        return EXIT_INVALID
    except OSError as exc:
        print(f"pfr-mujoco: I/O error: {exc}", file=sys.stderr)
        return EXIT_IO
    except KeyboardInterrupt:
        print("pfr-mujoco: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
