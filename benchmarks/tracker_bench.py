"""CPU time of one path-tracker step: QP updated in place versus set up again every step.

A thin front end of :func:`pfr_mujoco.bench_sections.tracker_section`, the tracker section of
``pfr-mujoco bench``: a braking lane change on the single-track simulator, both variants in
lockstep. Prints JSON.

    python benchmarks/tracker_bench.py [--steps 60] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json

from pfr_mujoco.bench import blas_threads, clean
from pfr_mujoco.bench_sections import tracker_section


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    with blas_threads(1):
        result = tracker_section(args.steps, args.repeats)
    print(json.dumps(clean(result), indent=2))


if __name__ == "__main__":
    main()
