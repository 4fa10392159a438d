"""Solve-time benchmark of the path-generation MPC setups (not a test).

A thin front end of :mod:`pfr_mujoco.bench_planner`, the planner section of ``pfr-mujoco bench``:
the default planner (fatrop, warm start), tuned IPOPT, Opti + IPOPT defaults cold and scipy
SLSQP on the same NLP, driven through the closed test-2 sequence in lockstep. Prints JSON.

    python benchmarks/planner_bench.py [--horizon 20 40] [--steps 30] [--repeats 3]
                                       [--setups default,opti_default]
"""

from __future__ import annotations

import argparse
import json

from pfr_mujoco.bench import blas_threads, clean
from pfr_mujoco.bench_planner import SETUPS, PlannerBench


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizon", type=int, nargs="+", default=[20])
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--setups", default=",".join(SETUPS), help="comma-separated subset")
    args = ap.parse_args()
    setups = tuple(s for s in args.setups.split(",") if s)
    out = {}
    with blas_threads(1):
        for p in args.horizon:
            out[f"p{p}"] = PlannerBench(p, setups=setups).run(steps=args.steps,
                                                              repeats=args.repeats)
    print(json.dumps(clean(out), indent=2))


if __name__ == "__main__":
    main()
