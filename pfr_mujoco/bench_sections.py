"""Plant, tracker and closed-loop sections of ``pfr-mujoco bench`` (see :mod:`pfr_mujoco.bench`).

Each section builds its objects first (build time reported apart), runs one excluded warm-up
round, then measured rounds in which its variants take turns (round-robin, the order rotating
every round). Times are CPU times (``time.process_time``) of this process.
"""

from __future__ import annotations

import math
import shutil
import tempfile
import time
from pathlib import Path

import mujoco
import numpy as np

from .bench_planner import summarize
from .vehicle import VehicleParams

PLANT_DTS = (0.001, 0.0005)
PLANT_CHUNK_S = 0.1
"""Simulated time per measured chunk [s]."""
PLANT_RESET_S = 3.0
"""The plant is reset (outside the timing) once it has simulated this long [s]."""


def _rotate(items: list, r: int) -> list:
    if not items:
        return items
    s = r % len(items)
    return items[s:] + items[:s]


# ---- plant ------------------------------------------------------------------------------------
def plant_section(chunks: int, vehicle: VehicleParams | None = None) -> dict:
    """Physics steps per second and real-time factor of the plant against bare ``mj_step``.

    Variants per time step: ``plant`` (:meth:`Plant.step` in blocks of 10 as the closed loop calls
    it: Fiala tyre forces at the contacts, implicit wheel spin, drag, contact scan), ``mj_step``
    (a Python loop of bare ``mujoco.mj_step`` on the same model, a separate MjData started from the
    plant's initial state: the floor of any Python plant) and ``mj_step_nstep`` (one
    ``mj_step(m, d, nstep)`` call: the floor without Python). The car drives a gentle curve at
    about 20 m/s with constant commands.
    """
    from .plant.plant import Plant

    veh = vehicle or VehicleParams()
    build, plants, floors = {}, {}, {}
    for dt in PLANT_DTS:
        t0 = time.process_time()
        plants[dt] = Plant(veh, mu=0.85, timestep=dt, ego_speed=20.0)
        build[dt] = time.process_time() - t0
        floors[dt] = mujoco.MjData(plants[dt].model)

    def restart(dt):
        p = plants[dt]
        p.reset()
        p.set_commands(steer=0.02, wheel_torque=150.0)
        f = floors[dt]
        mujoco.mj_resetData(p.model, f)
        f.qpos[:], f.qvel[:] = p.data.qpos, p.data.qvel
        mujoco.mj_forward(p.model, f)

    def run(kind, dt):
        n = round(PLANT_CHUNK_S / dt)
        p, f = plants[dt], floors[dt]
        if p.data.time > PLANT_RESET_S or f.time > PLANT_RESET_S:
            restart(dt)
        m = p.model
        t0 = time.process_time()
        if kind == "plant":
            for _ in range(n // 10):
                p.step(10)
        elif kind == "mj_step":
            for _ in range(n):
                mujoco.mj_step(m, f)
        else:
            mujoco.mj_step(m, f, nstep=n)
        return (time.process_time() - t0) / n

    variants = [(k, dt) for dt in PLANT_DTS for k in ("plant", "mj_step", "mj_step_nstep")]
    for dt in PLANT_DTS:
        restart(dt)
    for v in variants:  # warm-up
        run(*v)
    per_step = {v: [] for v in variants}
    for r in range(chunks):
        for v in _rotate(variants, r):
            per_step[v].append(run(*v))
    out = {"tyre": veh.tyre.law, "chunk_sim_s": PLANT_CHUNK_S, "chunks": chunks}
    for (kind, dt), xs in per_step.items():
        us = np.asarray(xs) * 1e6
        med = float(np.median(us))
        out[f"{kind}_{dt * 1e3:g}ms"] = {
            "median_us_per_step": med, "p95_us_per_step": float(np.percentile(us, 95)),
            "steps_per_s": 1e6 / med, "real_time_factor": dt * 1e6 / med,
            "build_s": build[dt] if kind == "plant" else 0.0}
    for dt in PLANT_DTS:
        tag = f"{dt * 1e3:g}ms"
        pl, fl = out[f"plant_{tag}"], out[f"mj_step_{tag}"]
        out[f"real_time_factor_{tag}"] = pl["real_time_factor"]
        out[f"overhead_vs_mj_step_{tag}"] = pl["median_us_per_step"] / fl["median_us_per_step"]
    return out


# ---- tracker ----------------------------------------------------------------------------------
class _TrackerLoop:
    """A 3.5 m lane change over 40 m entered at 20 m/s while braking at 6 m/s^2 (a new
    linearisation every step), on the single-track simulator; replanned every 0.1 s, tracker
    every 0.05 s (as benchmarks/tracker_bench.py did)."""

    def __init__(self, rebuild: bool, vehicle: VehicleParams):
        from .control.bicycle import BicycleSim
        from .control.speed import SpeedController
        from .control.tracker import PathTracker, TrackerParams

        x = np.linspace(-20.0, 200.0, 4401)
        u = np.clip((x - 10.0) / 40.0, 0.0, 1.0)
        self.path = np.stack([x, 3.5 * (10 * u**3 - 15 * u**4 + 6 * u**5)], axis=1)
        seg = np.diff(self.path, axis=0)
        self.s_path = np.concatenate([[0.0], np.cumsum(np.hypot(*seg.T))])
        self.heading = np.append(np.arctan2(seg[:, 1], seg[:, 0]), 0.0)
        self.tracker = PathTracker(vehicle, TrackerParams(), rebuild_each_step=rebuild)
        self.speed, self.sim = SpeedController(vehicle), BicycleSim(vehicle)
        self.reset()

    def reset(self) -> None:
        from .control.bicycle import BicycleState

        self.tracker.reset()
        self.speed.reset()
        self.state, self.k, self.ref = BicycleState(Y=0.3, v_x=20.0), 0, None

    def _plan(self, t_now: float):
        from .control.tracker import ReferencePath

        st = self.state
        i = int(np.argmin(np.hypot(self.path[:, 0] - st.X, self.path[:, 1] - st.Y)))
        tau = 0.1 * np.arange(21)
        v = np.maximum(20.0 - 6.0 * (t_now + tau), 0.0)
        s = self.s_path[i] + np.concatenate([[0.0], np.cumsum(0.05 * (v[1:] + v[:-1]))])
        return ReferencePath(t=t_now + tau, X=np.interp(s, self.s_path, self.path[:, 0]),
                             Y=np.interp(s, self.s_path, self.path[:, 1]),
                             course=np.interp(s, self.s_path, self.heading), speed=v)

    def step(self) -> tuple[float, bool, int]:
        if self.k % 2 == 0:
            self.ref = self._plan(0.05 * self.k)
        out = self.tracker.step(self.state, self.ref)
        torque = self.speed.step(self.state.v_x, out.v_ref, out.a_ref, 0.05)
        self.state = self.sim.step(self.state, steer_cmd=out.steer_cmd, wheel_torque=torque,
                                   dt=0.05)
        self.k += 1
        return out.solve_time_s, out.ok, out.iterations


def tracker_section(steps: int, repeats: int, vehicle: VehicleParams | None = None) -> dict:
    """CPU time of one tracker step (``TrackerOutput.solve_time_s``: the whole step), QP updated
    in place (the default) versus set up again every step; the two loops run in lockstep."""
    veh = vehicle or VehicleParams()
    t0 = time.process_time()
    loops = {"update": _TrackerLoop(False, veh), "re_setup": _TrackerLoop(True, veh)}
    build_s = time.process_time() - t0
    names = list(loops)
    for _ in range(min(steps, 10)):  # warm-up
        for n in names:
            loops[n].step()
    rec = {n: ([], [], []) for n in names}
    for r in range(repeats):
        for n in names:
            loops[n].reset()
        for k in range(steps):
            for n in _rotate(names, k + r):
                t, ok, it = loops[n].step()
                rec[n][0].append(t * 1e3)
                rec[n][1].append(ok)
                rec[n][2].append(it)
    out = {"steps": steps, "repeats": repeats, "build_s": build_s}
    for n in names:
        out[n] = {**summarize(rec[n][0]), "n": len(rec[n][0]),
                  "ok_rate": float(np.mean(rec[n][1])),
                  "iterations_median": float(np.median(rec[n][2]))}
    out["median_ms"] = out["update"]["median_ms"]
    out["p95_ms"] = out["update"]["p95_ms"]
    out["re_setup_over_update"] = out["re_setup"]["median_ms"] / out["update"]["median_ms"]
    return out


# ---- closed loop ------------------------------------------------------------------------------
def loop_section(tests: dict[str, tuple[str, tuple[str, ...]]], planners: tuple[str, ...],
                 repeats: int) -> dict:
    """Real-time factor (simulated time / CPU time) of whole closed-loop runs.

    Args:
        tests: name -> (scenario file, overrides).
        planners: planner names; those :func:`make_planner` does not know are listed as
            unavailable.
        repeats: measured runs of every (test, planner, recording) combination.

    One :class:`~pfr_mujoco.sim.loop.ClosedLoop` per (test, planner) is built first (plant,
    NLP; reported as ``build_s``). A run's CPU time covers :meth:`ClosedLoop.run`, the verdict and,
    with recording, the Rerun recorder from its creation to the closed file (what
    ``pfr-mujoco run`` does after its set-up).
    """
    from .checks import verdict_from_trace
    from .config import load_scenario
    from .record.recorder import Recorder
    from .sim.loop import ClosedLoop

    out: dict = {"repeats": repeats, "unavailable_planners": {}, "runs": {}}
    loops, scen = {}, {}
    for test, (path, overrides) in tests.items():
        scen[test] = load_scenario(path, overrides)
        for planner in planners:
            if planner in out["unavailable_planners"]:
                continue
            t0 = time.process_time()
            try:
                loops[test, planner] = ClosedLoop(scen[test], planner=planner)
            except ValueError as exc:
                out["unavailable_planners"][planner] = str(exc)
                continue
            out["runs"][f"{test}/{planner}"] = {"build_s": time.process_time() - t0,
                                                "sim_s": scen[test].sim.duration}
    tmp = Path(tempfile.mkdtemp(prefix="pfr_bench_"))
    combos = [(t, p, rec) for (t, p) in loops for rec in (False, True)]
    samples = {c: [] for c in combos}
    try:
        for r in range(repeats):
            for test, planner, record in _rotate(combos, r):
                sc, loop = scen[test], loops[test, planner]
                path = tmp / f"{test}-{planner}-{r}.rrd"
                c0, w0 = time.process_time(), time.perf_counter()
                sink = Recorder(path, scenario=sc, planner=planner) if record else None
                outcome = loop.run(sink=sink)
                verdict = verdict_from_trace(outcome.trace, safe_distance=sc.checks.safe_distance,
                                             rho_limit=sc.checks.rho_limit, status=outcome.fault)
                if sink is not None:
                    sink.close(outcome.trace, verdict)
                cpu, wall = time.process_time() - c0, time.perf_counter() - w0
                tr = outcome.trace
                samples[test, planner, record].append({
                    "cpu_s": cpu, "wall_s": wall, "status": verdict["status"],
                    "min_distance_m": verdict.get("min_distance_m"),
                    "planner_ms": np.asarray(tr.planner["solve_ms"], dtype=float),
                    "tracker_ms": np.asarray(tr.tracker["solve_ms"], dtype=float),
                    "rrd_bytes": path.stat().st_size if record and path.exists() else 0})
                path.unlink(missing_ok=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    for (test, planner, record), runs in samples.items():
        row = out["runs"][f"{test}/{planner}"]
        sim_s = row["sim_s"]
        cpu = np.array([s["cpu_s"] for s in runs])
        wall = np.array([s["wall_s"] for s in runs])
        tag = "record" if record else "no_record"
        row[tag] = {"cpu_s_median": float(np.median(cpu)),
                    "real_time_factor": sim_s / float(np.median(cpu)),
                    "real_time_factor_wall": sim_s / float(np.median(wall)),
                    "status": runs[0]["status"], "min_distance_m": runs[0]["min_distance_m"]}
        if record:
            row[tag]["rrd_bytes"] = runs[0]["rrd_bytes"]
        else:
            pm = np.concatenate([s["planner_ms"] for s in runs])
            tm = np.concatenate([s["tracker_ms"] for s in runs])
            row["in_loop_planner_median_ms"] = float(np.median(pm)) if pm.size else math.nan
            row["in_loop_planner_p95_ms"] = float(np.percentile(pm, 95)) if pm.size else math.nan
            row["in_loop_tracker_median_ms"] = float(np.median(tm)) if tm.size else math.nan
    rtf = {k: v["no_record"]["real_time_factor"] for k, v in out["runs"].items()
           if k.endswith("/pfr") and "no_record" in v}
    if rtf:
        slowest = min(rtf, key=rtf.get)
        out["real_time_factor"] = rtf[slowest]
        out["slowest_test"] = slowest.split("/")[0]
        rec = out["runs"][slowest].get("record")
        out["real_time_factor_record"] = rec["real_time_factor"] if rec else math.nan
    return out
