"""Sweep throughput: the local backend with 2 workers against 1 worker (not a test).

An 8-variant sweep of short variants (ci_small's ego speed x friction, times two obstacle
speeds; 3 s of simulated time each) is run with ``--workers 1`` and ``--workers 2`` into fresh
directories, alternately, ``--repeats`` times; the fork server is started before the clock runs.
Prints the wall times and the speed-up: median of the 1-worker times / median of the 2-worker
times, and best / best (the runs least disturbed by other load, timeit's rule). Per sweep it also
prints the variants in flight on average (sum of the variants' wall times / the sweep's: 2.0
means both workers were busy all along) and the mean wall time of one variant (it grows when
other processes take CPU). Other load on the machine lowers the speed-up: report the load
average with the numbers.

    python benchmarks/sweep_bench.py [--repeats 2] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

from pfr_mujoco.sweep import run_sweep
from pfr_mujoco.sweep_exec import start_forkserver
from pfr_mujoco.sweep_spec import load_sweep_spec

ROOT = Path(__file__).resolve().parents[1]

SPEC = f"""\
format_version = 1
name = "bench8"
scenario = "{ROOT / 'scenarios' / 'paper_test1.toml'}"
planners = ["pfr"]
timeout = 300.0

[set]
"sim.duration" = 3.0
"obstacle.x0" = 40.0
"perception.trigger_distance" = 30.0

[grid]
"ego.speed" = [15.0, 20.0]
mu = [0.85, 0.4]
"obstacle.speed" = [0.0, -5.0]
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--json", default=None, help="also write the numbers here")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="pfr-sweep-bench-") as tmp:
        spec_path = Path(tmp) / "bench8.toml"
        spec_path.write_text(SPEC)
        spec = load_sweep_spec(spec_path)
        assert len(spec.variants) == 8
        start_forkserver()
        times: dict[int, list[float]] = {1: [], 2: []}
        run_times: dict[int, list[float]] = {1: [], 2: []}  # without results.csv and the maps
        in_flight: dict[int, list[float]] = {1: [], 2: []}  # variants running, on average
        per_variant: dict[int, list[float]] = {1: [], 2: []}  # mean wall time of one variant
        statuses = None
        for r in range(args.repeats):
            for workers in (1, 2):
                out = Path(tmp) / f"w{workers}-r{r}"
                t0 = time.perf_counter()
                res = run_sweep(spec, out=out, workers=workers, progress=False)
                dt = time.perf_counter() - t0
                times[workers].append(dt)
                run_times[workers].append(res.run_time_s)
                busy = sum(v["variant"]["elapsed_s"] for v in res.verdicts.values())
                in_flight[workers].append(busy / res.run_time_s)
                per_variant[workers].append(busy / len(res.verdicts))
                csv_text = (out / "results.csv").read_text()
                statuses = statuses or csv_text
                assert csv_text == statuses, "results differ between runs"
                print(f"repeat {r}: {workers} worker(s): {dt:6.2f} s (variants {res.run_time_s:.2f} s), "
                      f"{in_flight[workers][-1]:.2f} "
                      f"variants in flight, {per_variant[workers][-1]:.2f} s per variant, "
                      f"{dict(res.counts)}, load {os.getloadavg()[0]:.2f}", flush=True)
    m1, m2 = statistics.median(times[1]), statistics.median(times[2])
    r1, r2 = statistics.median(run_times[1]), statistics.median(run_times[2])
    result = {"variants": 8, "times_1_worker_s": times[1], "times_2_workers_s": times[2],
              "run_times_1_worker_s": run_times[1], "run_times_2_workers_s": run_times[2],
              "run_speedup": r1 / r2,
              "median_1_s": m1, "median_2_s": m2, "speedup": m1 / m2,
              "in_flight": in_flight, "per_variant_s": per_variant,
              "cores": os.cpu_count(), "loadavg_end": os.getloadavg()}
    b1, b2 = min(times[1]), min(times[2])
    result.update(best_1_s=b1, best_2_s=b2, best_speedup=b1 / b2)
    print(f"median 1 worker {m1:.2f} s, 2 workers {m2:.2f} s: speed-up {m1 / m2:.2f}x "
          f"(variants only: {r1:.2f} s / {r2:.2f} s = {r1 / r2:.2f}x)")
    print(f"best of {args.repeats}: 1 worker {b1:.2f} s, 2 workers {b2:.2f} s: speed-up "
          f"{b1 / b2:.2f}x (the least disturbed runs; timeit's rule)")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
