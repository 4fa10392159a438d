"""Planner section of ``pfr-mujoco bench``: four ways to solve one NLP, on one closed sequence.

Every setup solves the PFR-BPPS path-generation problem of
:class:`~pfr_mujoco.planning.pfr.PFRPlanner` with the same horizon, cost terms (fused PFR field,
references, input and input-rate weights, slack penalties), constraints (point-mass dynamics,
friction circle, a_x bounds, course limit, road edges, elliptical footprint keep-out) and
parameters (predicted obstacle, fusion weight c0 from the fuzzy module, references):

- ``default``: the planner as the closed loop runs it (fatrop, warm start from the shifted
  previous solution, IPOPT retry on a failure: its time is counted);
- ``ipopt_tuned``: the same :class:`~pfr_mujoco.planning.mpc.PathPlanner` with ``solver="ipopt"``
  (SX expanded, tol 1e-4, warm start with multipliers);
- ``opti_default``: the same NLP written stage by stage with ``casadi.Opti`` (MX) and solved with
  IPOPT's defaults, cold: from the planner's own cold guess (constant velocity, bent around the
  obstacle) at every step;
- ``slsqp``: ``scipy.optimize.minimize(method="SLSQP")`` (the fmincon-style approach) on the
  planner's own NLP function (the CasADi oracle of its solver, exact gradients, dense Jacobians),
  warm-started like the default;
- ``default_jit`` (optional): the default with ``PlannerParams(jit=True)``, functions compiled by
  the system C compiler once (about 10 s per horizon, cached in ``<tmp>/pfr_mujoco_jit_cache``).

The sequence is the paper test-2 geometry from the detection on (AV at 20 m/s on Y = 0, obstacle
35 m ahead in its lane oncoming at -5 m/s); each setup drives its own copy by executing the first
input of its plan exactly over T = 0.1 s (on a failure the loop's ladder: the previous plan's next
inputs for up to 3 steps, then friction-limited braking). All setups advance in lockstep, in a
rotating order, so machine noise hits them alike.
"""

from __future__ import annotations

import dataclasses
import math
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .bench_nlp import (
    EGO_SPEED,
    MU,
    OBSTACLE_SIZE,
    OptiSetup,
    PlannerSetup,
    SlsqpSetup,
    obstacle_at,
    stage_cost_function,
)
from .envelope import Envelope
from .geometry import box_clearance, box_corners
from .planning.mpc import ObstacleState, PathPlanner, PlannerParams
from .planning.penalties import ObstacleStage
from .planning.pfr import EgoGlobal, PFRPlanner, footprint_keepout
from .vehicle import G, VehicleParams

SETUPS = ("default", "ipopt_tuned", "opti_default", "slsqp")
"""The compared setups; ``default_jit`` (the default with compiled functions) is optional."""
JIT_SETUP = "default_jit"
MAX_SHIFTED = 3


@dataclass
class _Run:
    """One setup's copy of the closed sequence."""

    name: str
    setup: object
    x: np.ndarray = field(default_factory=lambda: np.r_[0.0, 0.0, EGO_SPEED, 0.0, 0.0, 0.0])
    plan_a: np.ndarray | None = None
    plan_i: int = 0
    fails: int = 0
    solve_s: list = field(default_factory=list)
    step_s: list = field(default_factory=list)
    iters: list = field(default_factory=list)
    ok: list = field(default_factory=list)
    costs: list = field(default_factory=list)
    statuses: list = field(default_factory=list)
    cl_cost: float = 0.0
    min_dist: float = math.inf
    min_keepout: float = math.inf
    min_box: float = math.inf


class PlannerBench:
    """The four setups at one horizon, built once; :meth:`run` drives the closed sequence."""

    def __init__(self, horizon: int, setups=SETUPS, vehicle: VehicleParams | None = None):
        self.vehicle = veh = vehicle or VehicleParams()
        self.horizon = horizon
        self.build_s: dict[str, float] = {}
        env = Envelope.from_vehicle(veh, mu=MU)
        keepout = footprint_keepout(veh, OBSTACLE_SIZE)
        pp = PlannerParams(horizon=horizon, keepout=keepout)

        self.build_wall_s: dict[str, float] = {}

        def timed(name, make):
            t0, w0 = time.process_time(), time.perf_counter()
            obj = make()
            self.build_s[name] = time.process_time() - t0
            self.build_wall_s[name] = time.perf_counter() - w0
            return obj

        kw = dict(vehicle=veh, mu=MU, envelope=env, obstacle_size=OBSTACLE_SIZE)
        self.reader = PFRPlanner(**kw, planner_params=pp)  # fields and fusion (c0) only
        ref_mpc = timed("reference_nlp", lambda: PathPlanner(
            dataclasses.replace(pp, solver="ipopt", fallback_solver=None), vehicle=veh, mu=MU,
            penalty=self.reader.mpc.penalty))
        jit_dir = str(Path(tempfile.gettempdir()) / "pfr_mujoco_jit_cache")
        makers = {
            "default": lambda: PlannerSetup(PFRPlanner(**kw, planner_params=pp)),
            "ipopt_tuned": lambda: PlannerSetup(PFRPlanner(
                **kw, planner_params=dataclasses.replace(pp, solver="ipopt"))),
            "opti_default": lambda: OptiSetup(ref_mpc),
            "slsqp": lambda: SlsqpSetup(ref_mpc),
            JIT_SETUP: lambda: PlannerSetup(PFRPlanner(**kw, planner_params=dataclasses.replace(
                pp, jit=True, jit_cache_dir=jit_dir))),
        }
        self.setups = {name: timed(name, makers[name]) for name in setups}
        self.ref = ref_mpc
        self.cost_fn = stage_cost_function(ref_mpc)
        self.keepout = keepout

    def _c0(self, x: np.ndarray, ob: ObstacleState) -> float:
        v2 = x[2] ** 2 + x[3] ** 2
        r = (x[2] * x[5] - x[3] * x[4]) / max(v2, 1.0)
        ego = EgoGlobal(X=x[0], Y=x[1], Xdot=x[2], Ydot=x[3], vx=math.sqrt(v2), vy=0.0, r=r)
        c0 = self.reader.readout(ego, ob).c0
        return c0 if math.isfinite(c0) else 0.5

    def _step(self, run: _Run, k: int, quality: bool) -> None:
        T = self.ref.params.dt
        ob = obstacle_at(k * T)
        c0 = self._c0(run.x, ob)
        t0 = time.process_time()
        res = run.setup.solve(run.x.copy(), ob, c0)
        run.step_s.append(time.process_time() - t0)
        run.solve_s.append(res.solve_s)
        run.iters.append(res.iterations)
        run.ok.append(res.ok)
        run.costs.append(res.cost)
        if not res.ok:
            run.statuses.append(res.status[:120])
        if res.ok:
            run.plan_a, run.plan_i, run.fails = res.a, 1, 0
            a = res.a[0]
        else:
            run.fails += 1
            if run.plan_a is not None and run.fails <= MAX_SHIFTED and run.plan_i < len(run.plan_a):
                a = run.plan_a[run.plan_i]
                run.plan_i += 1
            else:  # friction-limited braking along the velocity
                v = run.x[2:4]
                sp = float(np.hypot(*v))
                a = -min(MU * G, sp / T) * v / sp if sp > 1e-9 else np.zeros(2)
        x, a = run.x, np.asarray(a, dtype=float)
        if quality:
            tau = np.linspace(0.0, T, 11)
            px = x[0] + x[2] * tau + 0.5 * a[0] * tau ** 2
            py = x[1] + x[3] * tau + 0.5 * a[1] * tau ** 2
            vx, vy = x[2] + a[0] * tau, x[3] + a[1] * tau
            oX = ob.X + ob.vx * tau
            run.min_dist = min(run.min_dist, float(np.min(np.hypot(px - oX, py - ob.Y))))
            st = ObstacleStage(p=(oX, np.full_like(oX, ob.Y)), v=None, yaw=ob.yaw, active=1.0)
            run.min_keepout = min(run.min_keepout,
                                  float(np.min(self.ref._clearance(px, py, st, np))))
            L, W = self.vehicle.length, self.vehicle.width
            for i in range(tau.size):
                if math.hypot(px[i] - oX[i], py[i] - ob.Y) < L + OBSTACLE_SIZE[0]:
                    ego = box_corners(px[i], py[i], math.atan2(vy[i], vx[i]), L, W)
                    other = box_corners(oX[i], ob.Y, ob.yaw, *OBSTACLE_SIZE)
                    run.min_box = min(run.min_box, box_clearance(ego, other))
        x_new = np.r_[x[0] + T * x[2] + 0.5 * T * T * a[0], x[1] + T * x[3] + 0.5 * T * T * a[1],
                      x[2] + T * a[0], x[3] + T * a[1], a]
        if quality:
            ob1 = obstacle_at((k + 1) * T)
            o = [ob1.X, ob1.Y, ob1.vx, ob1.vy, ob1.yaw]
            run.cl_cost += float(self.cost_fn(x_new, a, x[4:], o, [c0]))
        run.x = x_new

    def run(self, *, steps: int, repeats: int, warmup_steps: int = 3) -> dict:
        """Warm-up (excluded), then ``repeats`` measured passes of the ``steps``-step sequence."""
        names = list(self.setups)
        warm = {n: _Run(n, self.setups[n]) for n in names}
        t_w = time.process_time()
        for k in range(min(warmup_steps, steps)):
            for n in names:
                self._step(warm[n], k, quality=False)
        warm_s = time.process_time() - t_w
        runs = {n: [] for n in names}
        for rep in range(repeats):
            cur = {}
            for n in names:
                self.setups[n].reset()
                cur[n] = _Run(n, self.setups[n])
            for k in range(steps):
                shift = (k + rep) % len(names)
                for n in names[shift:] + names[:shift]:
                    self._step(cur[n], k, quality=(rep == 0))
            for n in names:
                runs[n].append(cur[n])
        out = {"horizon": self.horizon, "steps": steps, "repeats": repeats,
               "warmup_steps": min(warmup_steps, steps), "warmup_s": warm_s,
               "setups": names, "reference_nlp_build_s": self.build_s["reference_nlp"]}
        base_cost0 = runs[names[0]][0].costs[0]
        for n in names:
            rs = runs[n]
            first = rs[0]
            solve = np.concatenate([r.solve_s for r in rs]) * 1e3
            step = np.concatenate([r.step_s for r in rs]) * 1e3
            ok = np.concatenate([r.ok for r in rs])
            iters = np.concatenate([r.iters for r in rs])
            out[n] = {
                **summarize(solve), "n": int(solve.size),
                "step_median_ms": float(np.median(step)), "step_p95_ms": p95(step),
                "build_s": self.build_s[n], "build_wall_s": self.build_wall_s[n],
                "success_rate": float(np.mean(ok)),
                "iterations_median": float(np.median(iters)),
                "iterations_mean": float(np.mean(iters)),
                "closed_loop_cost": first.cl_cost,
                "min_distance_m": first.min_dist,
                "min_keepout_clearance_m": first.min_keepout,
                "min_box_clearance_m": first.min_box if math.isfinite(first.min_box) else None,
                "cost_step0": first.costs[0],
                "cost_step0_rel_diff_vs_default": (
                    abs(first.costs[0] - base_cost0) / max(abs(base_cost0), 1e-9)
                    if math.isfinite(first.costs[0]) else None),
                "failures": sorted(set(first.statuses))[:5],
            }
        return out


def p95(a) -> float:
    return float(np.percentile(a, 95))


def summarize(ms) -> dict:
    """median / p95 / mean / min / max of a sample in ms."""
    a = np.asarray(ms, dtype=float)
    return {"median_ms": float(np.median(a)), "p95_ms": p95(a), "mean_ms": float(np.mean(a)),
            "min_ms": float(np.min(a)), "max_ms": float(np.max(a))}
