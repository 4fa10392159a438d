"""The NLP setups that ``pfr-mujoco bench`` compares (see :mod:`pfr_mujoco.bench_planner`).

Each wraps one way of solving the PFR-BPPS path-generation NLP of a reference
:class:`~pfr_mujoco.planning.mpc.PathPlanner` (same horizon, cost terms, constraints and
parameters) behind ``reset()`` and ``solve(x0, obstacle, c0) -> Result``. The Opti and SLSQP
setups reuse the reference planner's building blocks (penalty, keep-out clearance, parameter
vector, cold/warm guess, variable boxes), so that only the solver differs.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .planning.mpc import IVX, IX, IY, NX, ObstacleState, PathPlanner
from .planning.penalties import IAX, IAY, IVY, ObstacleStage
from .planning.pfr import PFRPlanner

MU = 0.85
EGO_SPEED = 20.0
OBSTACLE_GAP = 35.0
OBSTACLE_SPEED = -5.0
OBSTACLE_SIZE = (4.8, 1.85)
ROAD = (-1.75 + 0.2, 5.25 - 0.2)
"""Road edges less the 0.2 m edge margin, as the closed loop passes them (two 3.5 m lanes)."""



@dataclass
class Result:
    """One solve."""

    ok: bool
    solve_s: float
    iterations: int
    cost: float
    a: np.ndarray | None = None
    """Planned inputs (p, 2) when ok."""
    status: str = "ok"


def obstacle_at(t: float) -> ObstacleState:
    return ObstacleState(X=OBSTACLE_GAP + OBSTACLE_SPEED * t, Y=0.0, vx=OBSTACLE_SPEED, vy=0.0,
                         yaw=math.pi)


def nlp_bounds(ref: PathPlanner, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The variable boxes of :meth:`PathPlanner.solve` for start state ``x0`` on :data:`ROAD`."""
    return ref.variable_bounds(x0, ROAD)


def initial_guess(ref: PathPlanner, w_prev, x0, P, lbx, ubx) -> np.ndarray:
    """The planner's own guess: shifted ``w_prev`` (or constant velocity), bent around the obstacle."""
    saved = ref._w_prev
    ref._w_prev = w_prev
    try:
        g = ref._initial_guess(x0)
    finally:
        ref._w_prev = saved
    return np.clip(ref._detour(g, P, *ref._road_bounds(ROAD)), lbx, ubx)


def _inputs(ref: PathPlanner, w: np.ndarray) -> np.ndarray:
    return np.array([w[ref._sl(k, "u")][:2] for k in range(ref.params.horizon)])


class PlannerSetup:
    """``default`` / ``ipopt_tuned``: the project's PathPlanner."""

    def __init__(self, planner: PFRPlanner):
        self.mpc = planner.mpc

    def reset(self) -> None:
        self.mpc.reset()

    def solve(self, x0: np.ndarray, ob: ObstacleState, c0: float) -> Result:
        plan = self.mpc.solve(x0[:4], [ob], c0=c0, y_ref=0.0, v_ref=EGO_SPEED, road=ROAD,
                              a_prev=x0[4:])
        a = np.column_stack([plan.a_x, plan.a_y]) if plan.success else None
        return Result(plan.success, plan.solve_time_s, plan.iterations, plan.cost, a, plan.status)


class OptiSetup:
    """``opti_default``: the NLP restated with casadi.Opti, IPOPT defaults, cold."""

    def __init__(self, ref: PathPlanner):
        self.ref = ref
        p, n, T = ref.params, ref.params.horizon, ref.params.dt
        opti = ca.Opti()
        xs, us = opti.variable(NX, n + 1), opti.variable(ref.nu, n)
        P, x0 = opti.parameter(ref._np), opti.parameter(NX)
        no = p.max_obstacles
        theta = P[ref._n_pred + no:ref._n_pred + no + ref.n_theta]
        y_ref, v_ref = P[-2], P[-1]
        y_lo, y_hi = ref._road_bounds(ROAD)
        tan_psi = math.tan(p.psi_max)
        J = 0
        opti.subject_to(xs[:, 0] == x0)
        for k in range(n + 1):
            x = xs[:, k]
            if k >= 1:
                J += (p.c4 * ref.penalty.build(x, x[IAX:IAY + 1], ref._obstacles_at(k, P), theta)
                      + p.w_y * (x[IY] - y_ref) ** 2 + p.q_v * (x[IVX] - v_ref) ** 2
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
            opti.subject_to(ca.sumsqr(a) <= ref._a_max ** 2)
            opti.subject_to(opti.bounded(p.a_x_min, a[0], p.a_x_max))
            for i, ob in enumerate(ref._obstacles_at(k + 1, P)):
                s = u[2 + i]
                opti.subject_to(s >= 0)
                opti.subject_to(ob.active * ref._clearance(x_next[IX], x_next[IY], ob) + s >= 0)
                J += p.slack_linear * s + p.slack_quadratic * s * s
            J += p.r_u * ca.sumsqr(a) + p.r_du * ca.sumsqr(a - x[IAX:IAY + 1]) / (T * T)
        opti.minimize(J)
        opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes"})
        self.opti, self.P, self.x0, self.xs, self.us, self.J = opti, P, x0, xs, us, J
        self.feas_tol = p.feas_tol

    def reset(self) -> None:
        pass

    def solve(self, x0: np.ndarray, ob: ObstacleState, c0: float) -> Result:
        ref, opti = self.ref, self.opti
        n = ref.params.horizon
        P = ref.parameters([ob], theta=[c0], y_ref=0.0, v_ref=EGO_SPEED)
        opti.set_value(self.P, P)
        opti.set_value(self.x0, x0)
        g0 = initial_guess(ref, None, x0, P, *nlp_bounds(ref, x0))
        step = NX + ref.nu
        opti.set_initial(self.xs, np.stack([g0[k * step:k * step + NX] for k in range(n + 1)], 1))
        opti.set_initial(self.us, np.stack([g0[ref._sl(k, "u")] for k in range(n)], 1))
        t0 = time.process_time()
        try:
            sol = opti.solve()
        except RuntimeError:  # IPOPT did not converge (Opti raises)
            dt = time.process_time() - t0
            stats = opti.stats()
            return Result(False, dt, int(stats.get("iter_count", 0)), math.nan, None,
                          str(stats.get("return_status", "error")))
        dt = time.process_time() - t0
        gv = np.atleast_1d(sol.value(opti.g))
        viol = max(float(np.max(sol.value(opti.lbg) - gv, initial=0.0)),
                   float(np.max(gv - sol.value(opti.ubg), initial=0.0)))
        us = np.atleast_2d(sol.value(self.us))
        a = us[0:2].T.copy()
        ok = bool(viol <= self.feas_tol and np.all(np.isfinite(a)))
        return Result(ok, dt, int(opti.stats()["iter_count"]), float(sol.value(self.J)),
                      a if ok else None, "ok" if ok else f"infeasible {viol:.3g}")


class SlsqpSetup:
    """``slsqp``: scipy SLSQP on the planner's NLP function (its solver's oracle)."""

    def __init__(self, ref: PathPlanner, *, maxiter: int | None = None, ftol: float = 1e-6):
        from scipy.optimize import minimize

        self._minimize = minimize
        self.ref = ref
        oracle = ref._solver.oracle()  # the planner's own (x, p) -> (f, g)
        w, P = ca.SX.sym("w", ref._nw), ca.SX.sym("p", ref._np)
        f, g = oracle(w, P)
        self.fn = ca.Function("slsqp_fg", [w, P], [f, ca.gradient(f, w), g, ca.jacobian(g, w)])
        lbg, ubg = ref._lbg, ref._ubg
        self.eq = np.flatnonzero(lbg == ubg)
        self.lo = np.flatnonzero(np.isfinite(lbg) & (lbg != ubg))
        self.up = np.flatnonzero(np.isfinite(ubg) & (lbg != ubg))
        self.lbg, self.ubg = lbg, ubg
        self.maxiter = maxiter if maxiter is not None else ref.params.max_iter
        self.ftol = ftol
        self.feas_tol = ref.params.feas_tol
        self.reset()

    def reset(self) -> None:
        self.w_prev: np.ndarray | None = None

    def solve(self, x0: np.ndarray, ob: ObstacleState, c0: float) -> Result:
        ref = self.ref
        P = ref.parameters([ob], theta=[c0], y_ref=0.0, v_ref=EGO_SPEED)
        lbx, ubx = nlp_bounds(ref, x0)
        w0 = initial_guess(ref, self.w_prev, x0, P, lbx, ubx)
        cache: dict = {}

        def ev(w):
            key = w.tobytes()
            if key not in cache:
                cache.clear()
                f, gf, g, jg = self.fn(w, P)
                cache[key] = (float(f), np.asarray(gf).ravel(), np.asarray(g).ravel(),
                              np.asarray(ca.densify(jg)))
            return cache[key]

        cons = [
            {"type": "eq", "fun": lambda w: ev(w)[2][self.eq] - self.lbg[self.eq],
             "jac": lambda w: ev(w)[3][self.eq]},
            {"type": "ineq", "fun": lambda w: np.r_[ev(w)[2][self.lo] - self.lbg[self.lo],
                                                    self.ubg[self.up] - ev(w)[2][self.up]],
             "jac": lambda w: np.vstack([ev(w)[3][self.lo], -ev(w)[3][self.up]])},
        ]
        bounds = list(zip(np.where(np.isfinite(lbx), lbx, None),
                          np.where(np.isfinite(ubx), ubx, None), strict=True))
        t0 = time.process_time()
        res = self._minimize(lambda w: ev(w)[0], w0, jac=lambda w: ev(w)[1], bounds=bounds,
                             constraints=cons, method="SLSQP",
                             options={"maxiter": self.maxiter, "ftol": self.ftol})
        dt = time.process_time() - t0
        w = np.asarray(res.x)
        _, _, gv, _ = ev(w)
        viol = max(float(np.max(np.r_[lbx - w, w - ubx], initial=0.0)),
                   float(np.max(np.r_[self.lbg - gv, gv - self.ubg], initial=0.0)))
        ok = bool(res.success and np.all(np.isfinite(w)) and viol <= self.feas_tol)
        self.w_prev = w if ok else None
        return Result(ok, dt, int(res.nit), float(res.fun) if ok else math.nan,
                      _inputs(ref, w) if ok else None,
                      "ok" if ok else f"{res.message} (violation {viol:.3g})")


def stage_cost_function(ref: PathPlanner) -> ca.Function:
    """Executed-step cost (x_next, a, a_prev, obstacle[5], theta) -> the NLP's stage-cost terms.

    The distance slack becomes the keep-out violation ``max(0, -clearance)`` with the same weights.
    """
    p, T = ref.params, ref.params.dt
    x, a, ap = ca.SX.sym("x", NX), ca.SX.sym("a", 2), ca.SX.sym("ap", 2)
    o, th = ca.SX.sym("o", 5), ca.SX.sym("th", max(ref.n_theta, 1))
    ob = ObstacleStage(p=o[0:2], v=o[2:4], yaw=o[4], active=1.0)
    s = ca.fmax(0.0, -ref._clearance(x[IX], x[IY], ob))
    J = (p.c4 * ref.penalty.build(x, a, [ob] * p.max_obstacles, th) + p.w_y * x[IY] ** 2
         + p.q_v * (x[IVX] - EGO_SPEED) ** 2 + p.w_ydot * x[IVY] ** 2 + p.r_u * ca.sumsqr(a)
         + p.r_du * ca.sumsqr(a - ap) / (T * T) + p.slack_linear * s + p.slack_quadratic * s * s)
    return ca.Function("stage_cost", [x, a, ap, o, th], [J])
