"""Solve-time benchmark of the path-generation MPC (not a test).

Test-2 geometry of method.md section 8: AV at 20 m/s on Y = 0, obstacle in its lane 35 m ahead
oncoming at -5 m/s, detected from the start; closed loop by stepping the plan 0.1 s per call.
CPU time per solve (time.process_time), median / p95 over all calls of several repeats.

    python benchmarks/planner_bench.py [--repeats 5] [--steps 40] [--jit]
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np

from pfr_mujoco.envelope import Envelope
from pfr_mujoco.planning.mpc import NX, ObstacleState, PathPlanner, PlannerParams
from pfr_mujoco.planning.penalties import IAX, IAY, IVX, IVY, IX, IY, GaussianPenalty, PFRPenalty
from pfr_mujoco.vehicle import G, VehicleParams

MU = 0.85
VEH = VehicleParams()


def obstacle(step: int) -> ObstacleState:
    return ObstacleState(X=35.0 - 5.0 * 0.1 * step, Y=0.0, vx=-5.0, vy=0.0)


class OptiPlanner:
    """The same NLP written with casadi.Opti (MX), solved cold with IPOPT defaults."""

    def __init__(self, ref: PathPlanner, *, expand: bool = False):
        p, n, T = ref.params, ref.params.horizon, ref.params.dt
        self.ref = ref
        opti = ca.Opti()
        xs = opti.variable(NX, n + 1)
        us = opti.variable(ref.nu, n)
        P = opti.parameter(ref._np)
        self.x0 = opti.parameter(NX)
        y_lo, y_hi = ref._road_bounds(None)
        theta = P[ref._n_pred + p.max_obstacles:ref._n_pred + p.max_obstacles + ref.n_theta]
        J = 0
        opti.subject_to(xs[:, 0] == self.x0)
        tan_psi = math.tan(p.psi_max)
        for k in range(n + 1):
            x = xs[:, k]
            if k >= 1:
                obs = ref._obstacles_at(k, P)
                J += (p.c4 * ref.penalty.build(x, x[IAX:IAY + 1], obs, theta)
                      + p.w_y * (x[IY] - P[-2]) ** 2 + p.q_v * (x[IVX] - P[-1]) ** 2
                      + p.w_ydot * x[IVY] ** 2)
                opti.subject_to(ca.fabs(x[IVY]) <= tan_psi * x[IVX])
                opti.subject_to(opti.bounded(y_lo, x[IY], y_hi))
            if k == n:
                break
            u = us[:, k]
            a = u[0:2]
            x_next = ca.vertcat(x[IX] + T * x[IVX] + 0.5 * T * T * a[0],
                                x[IY] + T * x[IVY] + 0.5 * T * T * a[1],
                                x[IVX] + T * a[0], x[IVY] + T * a[1], a[0], a[1])
            opti.subject_to(xs[:, k + 1] == x_next)
            opti.subject_to(ca.sumsqr(a) <= (MU * G) ** 2)
            opti.subject_to(opti.bounded(p.a_x_min, a[0], p.a_x_max))
            for i, ob in enumerate(ref._obstacles_at(k + 1, P)):
                d = ca.sqrt((x_next[IX] - ob.p[0]) ** 2 + (x_next[IY] - ob.p[1]) ** 2 + 1e-6)
                s = u[2 + i]
                opti.subject_to(s >= 0)
                opti.subject_to(ob.active * (d - p.safe_distance) + s >= 0)
                J += p.slack_linear * s + p.slack_quadratic * s * s
            J += p.r_u * ca.sumsqr(a) + p.r_du * ca.sumsqr(a - x[IAX:IAY + 1]) / (T * T)
        opti.minimize(J)
        opti.solver("ipopt", {"print_time": False, "expand": expand},
                    {"print_level": 0, "sb": "yes"})
        self.opti, self.P, self.xs, self.J = opti, P, xs, J

    def solve(self, state, ob):
        self.opti.set_value(self.P, self.ref.parameters([ob], theta=[0.5] * self.ref.n_theta,
                                                       v_ref=20.0))
        self.opti.set_value(self.x0, np.r_[state[:4], 0.0, 0.0])
        t0 = time.process_time()
        sol = self.opti.solve()
        dt = time.process_time() - t0
        self.cost = float(sol.value(self.J))
        xs = np.asarray(sol.value(self.xs))
        return dt, xs[:, 1]


def run_planner(planner: PathPlanner, repeats: int, steps: int) -> list[float]:
    times = []
    for _ in range(repeats):
        planner.reset()
        state = np.array([0.0, 0.0, 20.0, 0.0])
        for step in range(steps):
            plan = planner.solve(state, [obstacle(step)], v_ref=20.0, c0=0.5)
            if not plan.success:
                raise RuntimeError(f"step {step}: {plan.status}")
            times.append(plan.solve_time_s)
            state = np.array([plan.X[1], plan.Y[1], plan.Xdot[1], plan.Ydot[1]])
    return times


def run_opti(ref: PathPlanner, repeats: int, steps: int, *, expand: bool) -> list[float]:
    op = OptiPlanner(ref, expand=expand)
    times = []
    for _ in range(repeats):
        state = np.array([0.0, 0.0, 20.0, 0.0])
        for step in range(steps):
            dt, x1 = op.solve(state, obstacle(step))
            if step == 0:  # the same NLP: the same optimum as the planner's cold solve
                ref.reset()
                plan = ref.solve(state, [obstacle(0)], v_ref=20.0, c0=0.5)
                assert abs(op.cost - plan.cost) <= 0.02 * abs(plan.cost), (op.cost, plan.cost)
            times.append(dt)
            state = x1[:4]
    return times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--jit", action="store_true",
                    help="also time fatrop with compiled functions (cached in the temp dir)")
    args = ap.parse_args()
    env = Envelope.from_vehicle(VEH, mu=MU)
    penalties = {"gaussian": GaussianPenalty(), "pfr": PFRPenalty(envelope=env, vehicle=VEH)}
    rows = []
    for pname, pen in penalties.items():
        setups = [("fatrop warm", {"solver": "fatrop"}), ("ipopt warm", {"solver": "ipopt"})]
        if args.jit:
            cache = str(Path(tempfile.gettempdir()) / "pfr_mujoco_jit_cache")
            setups.append(("fatrop warm jit", {"solver": "fatrop", "jit": True,
                                               "jit_cache_dir": cache}))
        for label, kw in setups:
            planner = PathPlanner(PlannerParams(**kw), vehicle=VEH, mu=MU, penalty=pen)
            rows.append((pname, label, run_planner(planner, args.repeats, args.steps)))
        ref = PathPlanner(PlannerParams(solver="ipopt"), vehicle=VEH, mu=MU, penalty=pen)
        for expand in (False, True):
            label = "Opti+IPOPT cold" + (" expand" if expand else " defaults")
            rows.append((pname, label, run_opti(ref, args.repeats, args.steps, expand=expand)))
    print(f"{'penalty':10s} {'setup':26s} {'median ms':>10s} {'p95 ms':>8s} {'n':>5s}")
    for pname, label, t in rows:
        t = 1e3 * np.asarray(t)
        print(f"{pname:10s} {label:26s} {np.median(t):10.2f} {np.percentile(t, 95):8.2f} "
              f"{t.size:5d}")


if __name__ == "__main__":
    main()
