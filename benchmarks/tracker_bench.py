"""CPU time of one path-tracker step: QP updated in place versus set up again every step.

Closed loop on the single-track simulator: a 3.5 m lane change over 40 m entered at 20 m/s while
braking at 6 m/s^2 (a time-varying model every step), replanned every 0.1 s, tracker every 0.05 s.
Prints median and p95 of ``TrackerOutput.solve_time_s`` (time.process_time of the whole step).

    python benchmarks/tracker_bench.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from pfr_mujoco.control.bicycle import BicycleSim, BicycleState
from pfr_mujoco.control.speed import SpeedController
from pfr_mujoco.control.tracker import PathTracker, ReferencePath, TrackerParams
from pfr_mujoco.vehicle import VehicleParams


def _plan(t_now: float, state: BicycleState, path: np.ndarray, s_path: np.ndarray, heading):
    i = int(np.argmin(np.hypot(path[:, 0] - state.X, path[:, 1] - state.Y)))
    tau = 0.1 * np.arange(21)
    v = np.maximum(20.0 - 6.0 * (t_now + tau), 0.0)
    s = s_path[i] + np.concatenate([[0.0], np.cumsum(0.05 * (v[1:] + v[:-1]))])
    return ReferencePath(t=t_now + tau, X=np.interp(s, s_path, path[:, 0]),
                         Y=np.interp(s, s_path, path[:, 1]),
                         course=np.interp(s, s_path, heading), speed=v)


def run(rebuild: bool, t_end: float = 3.0) -> np.ndarray:
    """Step times [s] of one closed-loop run."""
    veh = VehicleParams()
    x = np.linspace(-20.0, 200.0, 4401)
    u = np.clip((x - 10.0) / 40.0, 0.0, 1.0)
    path = np.stack([x, 3.5 * (10 * u**3 - 15 * u**4 + 6 * u**5)], axis=1)
    seg = np.diff(path, axis=0)
    s_path = np.concatenate([[0.0], np.cumsum(np.hypot(*seg.T))])
    heading = np.append(np.arctan2(seg[:, 1], seg[:, 0]), 0.0)
    tracker = PathTracker(veh, TrackerParams(), rebuild_each_step=rebuild)
    speed, sim = SpeedController(veh), BicycleSim(veh)
    state, times = BicycleState(Y=0.3, v_x=20.0), []
    for k in range(round(t_end / 0.05)):
        if k % 2 == 0:
            ref = _plan(0.05 * k, state, path, s_path, heading)
        out = tracker.step(state, ref)
        times.append(out.solve_time_s)
        torque = speed.step(state.v_x, out.v_ref, out.a_ref, 0.05)
        state = sim.step(state, steer_cmd=out.steer_cmd, wheel_torque=torque, dt=0.05)
    return np.array(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    result = {}
    for name, rebuild in (("update", False), ("re-setup", True)):
        run(rebuild, t_end=0.5)  # warm-up (imports, caches)
        times = np.concatenate([run(rebuild) for _ in range(args.repeats)])
        result[name] = {"steps": int(times.size), "median_ms": float(np.median(times) * 1e3),
                        "p95_ms": float(np.percentile(times, 95) * 1e3)}
    result["re-setup / update (median)"] = (result["re-setup"]["median_ms"]
                                            / result["update"]["median_ms"])
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
