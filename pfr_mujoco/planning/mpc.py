"""Path-generation MPC (method.md section 5, eqs 21-34), generic over the field penalty.

A point mass in the global frame (road straight along X, ego lane centred on Y = 0, left lane at
Y = +3.5 m), state ``x = [X, Y, Xdot, Ydot, ax_prev, ay_prev]`` (the previous input is carried as a
state so that the input-rate penalty stays inside one stage: fatrop needs stage-local Hessians),
input ``u = [a_x, a_y, s_1..s_n]`` with one distance slack per obstacle slot. Exact discretisation
``X+ = X + T Xdot + T^2 a_x / 2``, ``Xdot+ = Xdot + T a_x`` (and the same for Y).

Cost over j = 1..p: ``c4 U(j) + W (Y - Y_ref)^2 + Q (Xdot - v_ref)^2 + w_ydot Ydot^2``, plus
over the inputs ``r_u |a|^2 + r_du |a - a_prev|^2 / T^2 + l1 s + l2 s^2``. Constraints: friction
circle, a_x bounds, course ``|Ydot| <= tan(psi_max) Xdot``, road edges on Y (inset by half the car
width), soft distance ``D >= R`` to every active predicted obstacle (``distance_model``
"deterministic"), or its moment-based chance-constrained form for an obstacle position whose
covariance grows over the horizon ("chance", the MB-MP baseline).

The NLP is built once (SX); obstacles, penalty parameters and references are NLP parameters.
Solves are warm-started from the shifted previous solution; a guess that runs through an active
obstacle is first bent around it (a straight guess is a symmetric saddle the solver does not
leave). A failed fatrop solve is retried once with IPOPT (``fallback_solver``). A numerical failure
never raises: the returned :class:`Plan` has ``success=False``, the reason in ``status`` and NaN
arrays; :func:`shifted` and :func:`braking_plan` give the caller's fallback ladder.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import math
import os
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

from ..vehicle import G, ParameterError, VehicleParams, validate_mu
from .penalties import (
    IAX,
    IAY,
    IVX,
    IVY,
    IX,
    IY,
    NoPenalty,
    ObstacleStage,
    StagePenalty,
    cantelli_clearance,
)

NX = 6
"""Number of MPC states [X, Y, Xdot, Ydot, ax_prev, ay_prev]."""
N_OBS_FIELDS = 5
"""Predicted obstacle entries per stage: X, Y, Xdot, Ydot, yaw."""
SOLVERS = ("fatrop", "ipopt")
DISTANCE_MODELS = ("deterministic", "chance")
_V_BOX = 200.0
"""Loose box on the predicted velocities [m/s] and carried accelerations [m/s^2]."""


@dataclass(frozen=True)
class PlannerParams:
    """Parameters of the path-generation MPC (SI units)."""

    horizon: int = 20
    """Prediction horizon p [steps]."""
    dt: float = 0.1
    """Sample time T [s]."""
    c4: float = 1.0
    """Weight of the obstacle/field penalty [-]."""
    w_y: float = 0.5
    """Lateral reference weight W [1/m^2]."""
    q_v: float = 0.5
    """Speed reference weight Q [s^2/m^2]."""
    w_ydot: float = 0.05
    """Lateral speed weight (damps lane returns) [s^2/m^2]."""
    r_u: float = 0.02
    """Input weight [s^4/m^2]."""
    r_du: float = 0.01
    """Input-rate weight on (a - a_prev)/T [s^6/m^2]."""
    a_x_min: float = -G
    """Lower bound of a_x (the friction circle clips it anyway) [m/s^2]."""
    a_x_max: float = 3.0
    """Upper bound of a_x [m/s^2]."""
    psi_max: float = math.radians(30.0)
    """Course-angle limit [rad]."""
    road_y_min: float = -1.75
    """Right road edge [m]."""
    road_y_max: float = 5.25
    """Left road edge (two lanes of 3.5 m) [m]."""
    safe_distance: float = 2.0
    """Minimum centre distance R to a predicted obstacle [m]. Note: with 4.8 m x 1.85 m cars a
    2 m centre distance still lets the bodies overlap; see ``keepout``."""
    keepout: tuple[float, float] | None = None
    """Semi-axes (along the obstacle's heading, lateral) of an elliptical keep-out around each
    obstacle that replaces the circle of radius ``safe_distance`` (ours, not the paper's) [m]."""
    distance_model: str = "deterministic"
    """"deterministic": clearance to the keep-out (or circle) of the predicted obstacle >= 0;
    "chance" (MB-MP): Cantelli's bound on the first two moments of ``g = |d~|^2 - 1`` (keep-out)
    or ``D^2 - R^2`` (circle) for an obstacle position ~ N(prediction, var(t) I), see
    :func:`~pfr_mujoco.planning.penalties.cantelli_clearance`. The three fields below are read
    only by "chance"."""
    risk_level: float = 0.05
    """Collision risk level Delta of the chance constraint (Cantelli factor sqrt(19) = 4.36) [-]."""
    obstacle_sigma0: tuple[float, float] = (0.2, 0.2)
    """Standard deviations of the obstacle position now, along and across its heading [m]."""
    obstacle_sigma_rate: tuple[float, float] = (0.5, 0.1)
    """Standard deviations of the obstacle velocity along and across its heading, so that the
    position variances grow as ``var(t) = sigma0^2 + (sigma_rate t)^2`` over the horizon
    (constant-velocity propagation) [m/s]."""
    slack_linear: float = 1.0e3
    """Exact-penalty weight of the distance slack [1/m]."""
    slack_quadratic: float = 1.0e2
    """Quadratic weight of the distance slack [1/m^2]."""
    max_obstacles: int = 1
    """Number of obstacle slots in the NLP [-]."""
    soft_bounds: bool = True
    """Road edges and the course limit as exact-penalty soft constraints (one slack per stage,
    weighted like the distance slack), so that a state already outside them (a car sliding off
    its plan) still has a plan back; False: hard bounds, as in method.md (34) [ours]."""
    solver: str = "fatrop"
    """"fatrop" (default) or "ipopt"."""
    max_iter: int = 100
    """Iteration limit of the NLP solver [-]."""
    tol: float = 1.0e-4
    """Convergence tolerance of the NLP solver [-]."""
    feas_tol: float = 1.0e-3
    """Largest accepted constraint violation of a returned solution [m, m/s, (m/s^2)^2]."""
    fallback_solver: str | None = "ipopt"
    """Solver retried from a cold guess when the first fails ("ipopt", "fatrop" or None)."""
    jit: bool = False
    """Compile the NLP functions with the system C compiler at build (10-45 s; solves about 2x
    faster). Use with ``jit_cache_dir`` so that the compiled solver is built once."""
    jit_cache_dir: str | None = None
    """Directory of compiled solvers, keyed by a hash of the NLP and the solver options."""

    def validate(self) -> None:
        """Raise :class:`~pfr_mujoco.vehicle.ParameterError` naming the first bad field."""
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float) and not math.isfinite(v):
                raise ParameterError(f"planner.{f.name} must be finite, got {v!r}")
        for name in ("horizon", "max_iter"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 2):
                raise ParameterError(f"planner.{name} must be an integer >= 2, got {v!r}")
        if not (isinstance(self.max_obstacles, int) and self.max_obstacles >= 0):
            raise ParameterError(f"planner.max_obstacles must be an integer >= 0, got "
                                 f"{self.max_obstacles!r}")
        for name in ("dt", "safe_distance", "slack_linear", "tol", "feas_tol"):
            if not getattr(self, name) > 0:
                raise ParameterError(f"planner.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("c4", "w_y", "q_v", "w_ydot", "r_u", "r_du", "slack_quadratic"):
            if getattr(self, name) < 0:
                raise ParameterError(f"planner.{name} must be >= 0, got {getattr(self, name)!r}")
        if not self.a_x_min < 0 < self.a_x_max:
            raise ParameterError(f"planner.a_x_min < 0 < planner.a_x_max is required, got "
                                 f"{self.a_x_min!r}, {self.a_x_max!r}")
        if not 0 < self.psi_max < math.pi / 2:
            raise ParameterError(f"planner.psi_max must be in (0, pi/2), got {self.psi_max!r}")
        if self.keepout is not None and not (
                len(self.keepout) == 2 and all(math.isfinite(v) and v > 0 for v in self.keepout)):
            raise ParameterError(f"planner.keepout must be None or two semi-axes > 0, got "
                                 f"{self.keepout!r}")
        if not self.road_y_min < self.road_y_max:
            raise ParameterError("planner.road_y_min must be below planner.road_y_max")
        if self.distance_model not in DISTANCE_MODELS:
            raise ParameterError(f"planner.distance_model must be one of {DISTANCE_MODELS}, got "
                                 f"{self.distance_model!r}")
        if not 0.0 < self.risk_level < 1.0:
            raise ParameterError(f"planner.risk_level must be in (0, 1), got {self.risk_level!r}")
        for name in ("obstacle_sigma0", "obstacle_sigma_rate"):
            v = getattr(self, name)
            if not (len(v) == 2 and all(math.isfinite(x) and x >= 0 for x in v)):
                raise ParameterError(f"planner.{name} must be two standard deviations >= 0 "
                                     f"(along, across the obstacle heading), got {v!r}")
        if self.solver not in SOLVERS:
            raise ParameterError(f"planner.solver must be one of {SOLVERS}, got {self.solver!r}")
        if self.fallback_solver not in (None, *SOLVERS):
            raise ParameterError(f"planner.fallback_solver must be None or one of {SOLVERS}, "
                                 f"got {self.fallback_solver!r}")


@dataclass(frozen=True)
class ObstacleState:
    """Measured state of an obstacle vehicle (global frame)."""

    X: float
    """Position along the road [m]."""
    Y: float
    """Lateral position [m]."""
    vx: float
    """Global velocity along X [m/s]."""
    vy: float
    """Global velocity along Y [m/s]."""
    yaw: float | None = None
    """Heading [rad]; the velocity direction (or 0 at standstill) when None."""
    yaw_rate: float = 0.0
    """Yaw rate, held constant over the prediction [rad/s]."""
    active: bool = True
    """Detected (inside the trigger distance); an inactive obstacle has no effect."""


def predict_obstacle(ob: ObstacleState, times: np.ndarray) -> np.ndarray:
    """Constant speed and yaw rate prediction (method.md eqs 28-29).

    The velocity vector turns at the yaw rate; the position is its exact integral.

    Args:
        ob: measured obstacle state.
        times: prediction times from now [s].

    Returns:
        (len(times), 5) array of X, Y, Xdot, Ydot, yaw [m, m, m/s, m/s, rad].
    """
    t = np.asarray(times, dtype=float)
    w = float(ob.yaw_rate)
    yaw0 = ob.yaw if ob.yaw is not None else (
        math.atan2(ob.vy, ob.vx) if math.hypot(ob.vx, ob.vy) > 1e-6 else 0.0)
    c, s = np.cos(w * t), np.sin(w * t)
    if abs(w) > 1e-6:
        i_c, i_s = np.sin(w * t) / w, (1.0 - np.cos(w * t)) / w  # integrals of cos, sin
    else:
        i_c, i_s = t, 0.5 * w * t * t
    out = np.empty((t.size, N_OBS_FIELDS))
    out[:, 0] = ob.X + i_c * ob.vx - i_s * ob.vy
    out[:, 1] = ob.Y + i_s * ob.vx + i_c * ob.vy
    out[:, 2] = c * ob.vx - s * ob.vy
    out[:, 3] = s * ob.vx + c * ob.vy
    out[:, 4] = yaw0 + w * t
    return out


@dataclass(frozen=True)
class Plan:
    """A planned trajectory over the horizon (global frame, times relative to the plan start)."""

    t: np.ndarray
    """Stage times, p + 1 [s]."""
    X: np.ndarray
    """Positions along the road, p + 1 [m]."""
    Y: np.ndarray
    """Lateral positions, p + 1 [m]."""
    Xdot: np.ndarray
    """Velocities along X, p + 1 [m/s]."""
    Ydot: np.ndarray
    """Velocities along Y, p + 1 [m/s]."""
    a_x: np.ndarray
    """Accelerations along X over each interval, p [m/s^2]."""
    a_y: np.ndarray
    """Accelerations along Y over each interval, p [m/s^2]."""
    course: np.ndarray
    """Course angle atan2(Ydot, Xdot), p + 1 [rad]."""
    status: str
    """"ok" or the failure reason (or "shifted" / "braking" for fallback plans)."""
    success: bool
    """True only for a converged, finite, feasible optimiser solution."""
    solve_time_s: float = 0.0
    """CPU time of the solve (time.process_time) [s]."""
    iterations: int = 0
    """NLP iterations [-]."""
    cost: float = float("nan")
    """Optimal cost [-]."""
    slack: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    """Distance slacks (p, n_obstacles) [m]."""
    source: str = "mpc"
    """"mpc", "shifted" or "braking"."""

    def is_finite(self) -> bool:
        """Every trajectory array is finite."""
        arrs = (self.t, self.X, self.Y, self.Xdot, self.Ydot, self.a_x, self.a_y, self.course)
        return all(bool(np.all(np.isfinite(a))) for a in arrs)


def _rollout(x0: np.ndarray, a: np.ndarray, dt: float) -> np.ndarray:
    """Exact point-mass states (len(a)+1, 4) from x0 = [X, Y, Xdot, Ydot] and inputs (n, 2)."""
    xs = np.empty((len(a) + 1, 4))
    xs[0] = x0[:4]
    for k, ak in enumerate(a):
        p, v = xs[k, :2], xs[k, 2:]
        xs[k + 1, :2] = p + dt * v + 0.5 * dt * dt * ak
        xs[k + 1, 2:] = v + dt * ak
    return xs


def _plan_from(xs, a, dt, **kw) -> Plan:
    t = dt * np.arange(len(xs))
    return Plan(t=t, X=xs[:, 0].copy(), Y=xs[:, 1].copy(), Xdot=xs[:, 2].copy(),
                Ydot=xs[:, 3].copy(), a_x=a[:, 0].copy(), a_y=a[:, 1].copy(),
                course=np.arctan2(xs[:, 3], xs[:, 2]), **kw)


def shifted(plan: Plan, dt: float) -> Plan:
    """The plan advanced by ``dt`` on the same grid, with zero acceleration past its end.

    The start state at plan time ``dt`` is integrated exactly; from there each new interval takes
    the plan's input active at its start, so the result is the plan's own tail when ``dt`` is a
    multiple of T, and a re-gridded approximation otherwise. Shift the last *successful* plan: a
    failed plan is all NaN.

    Args:
        plan: the plan to shift (grid spacing T).
        dt: time advance [s], >= 0.

    Returns:
        A fallback plan (source "shifted", success False) starting at ``plan`` time ``dt``.
    """
    if not dt >= 0:
        raise ValueError(f"dt must be >= 0, got {dt!r}")
    T = float(plan.t[1] - plan.t[0])
    n = len(plan.a_x)
    a = np.column_stack([plan.a_x, plan.a_y])
    x0 = np.array([plan.X[0], plan.Y[0], plan.Xdot[0], plan.Ydot[0]])
    k = int(math.floor(dt / T + 1e-9))
    tau = max(dt - k * T, 0.0)
    a_ext = np.vstack([a, np.zeros((k + n + 1, 2))])
    start = _rollout(_rollout(x0, a_ext[:k], T)[-1], a_ext[k:k + 1], tau)[-1]
    a_new = a_ext[k:k + n].copy()
    n_obs = plan.slack.shape[1] if plan.slack.ndim == 2 else 0
    return _plan_from(_rollout(start, a_new, T), a_new, T, status="shifted", success=False,
                      source="shifted", slack=np.zeros((n, n_obs)))


def braking_plan(state: Sequence[float], mu: float, params: PlannerParams) -> Plan:
    """Friction-limited straight-line braking along the current velocity to standstill.

    The deceleration is ``min(mu g, -a_x_min)`` along ``-v/|v|``; the interval in which the car
    stops brakes only as much as needed, so the speed never reverses.

    Args:
        state: [X, Y, Xdot, Ydot, ...] [m, m, m/s, m/s].
        mu: road friction [-].
        params: planner parameters (horizon, dt, a_x_min).

    Returns:
        A fallback plan (source "braking", success False); all zeros but the position when the
        state is not finite.
    """
    x0 = np.asarray(state, dtype=float)[:4].copy()
    if not np.all(np.isfinite(x0)):
        x0 = np.where(np.isfinite(x0), x0, 0.0)
        x0[2:] = 0.0
    decel = min(float(mu) * G, -params.a_x_min)
    T, n = params.dt, params.horizon
    a = np.zeros((n, 2))
    v = x0[2:].copy()
    for k in range(n):
        speed = float(np.hypot(*v))
        if speed < 1e-9:
            break
        mag = min(decel, speed / T)
        a[k] = -mag * v / speed
        v = v + T * a[k]
    return _plan_from(_rollout(x0, a, T), a, T, status="braking", success=False,
                      source="braking", slack=np.zeros((n, params.max_obstacles)))


JIT_ENV = "PFR_MUJOCO_JIT"
"""Set to "1" to build every planner with compiled functions (cached; see PlannerParams.jit)."""


def default_jit_cache_dir() -> Path:
    """Where compiled planners are cached: $PFR_MUJOCO_CACHE or ~/.cache/pfr_mujoco/jit."""
    root = os.environ.get("PFR_MUJOCO_CACHE")
    return Path(root) / "jit" if root else Path.home() / ".cache" / "pfr_mujoco" / "jit"


@contextlib.contextmanager
def _in_jit_workdir():
    """Run a CasADi JIT build or load inside ``<tmp>/pfr_mujoco_jit``.

    CasADi 3.8's shell compiler writes its C sources to the working directory, and a loaded
    solver with an embedded binary unpacks its library there (and keeps it): this keeps them out
    of the caller's directory. It changes the process' working directory for the duration, so
    build JIT planners from one thread at a time.
    """
    work = Path(tempfile.gettempdir()) / "pfr_mujoco_jit"
    work.mkdir(parents=True, exist_ok=True)
    old = os.getcwd()
    os.chdir(work)
    try:
        yield
    finally:
        os.chdir(old)


class PathPlanner:
    """The path-generation MPC, built once and solved every planning step.

    Example:
        >>> planner = PathPlanner(PlannerParams(), vehicle=VehicleParams(), mu=0.85)
        >>> plan = planner.solve([0.0, 0.0, 20.0, 0.0], [ObstacleState(35.0, 0.0, -5.0, 0.0)])
    """

    def __init__(self, params: PlannerParams | None = None, *, vehicle: VehicleParams,
                 mu: float, penalty: StagePenalty | None = None):
        """Build the symbolic NLP and the solver (about 0.1-0.5 s).

        Args:
            params: planner parameters (defaults when None); validated.
            vehicle: the AV (half its width insets the road edges).
            mu: road friction of the friction circle [-].
            penalty: obstacle/field stage penalty; :class:`NoPenalty` when None.
        """
        params = params if params is not None else PlannerParams()
        if os.environ.get(JIT_ENV) == "1" and not params.jit:
            params = dataclasses.replace(params, jit=True, jit_cache_dir=params.jit_cache_dir
                                         or str(default_jit_cache_dir()))
        self.params = params
        self.params.validate()
        self.vehicle = vehicle
        self.mu = validate_mu(mu)
        self.penalty = penalty if penalty is not None else NoPenalty()
        self.n_theta = int(self.penalty.n_params)
        self.nu = 2 + self.params.max_obstacles + (1 if self.params.soft_bounds else 0)
        """Inputs per stage: a_x, a_y, one distance slack per obstacle slot and (soft bounds)
        one slack of the road and course rows."""
        self._a_max = self.mu * G
        self._build()
        self.reset()

    def reset(self) -> None:
        """Forget the warm start and the previous input."""
        self._w_prev: np.ndarray | None = None
        self._lam: dict | None = None
        self._a_prev = np.zeros(2)

    # ---- the NLP ---------------------------------------------------------------------------
    def _sl(self, k: int, part: str) -> slice:
        """Slice of stage k's state ("x") or input ("u") in the decision vector."""
        o = k * (NX + self.nu) + (NX if part == "u" else 0)
        return slice(o, o + (NX if part == "x" else self.nu))

    def _obstacles_at(self, k: int, P) -> list[ObstacleStage]:
        n, no = self.params.horizon, self.params.max_obstacles
        out = []
        for i in range(no):
            o = (i * (n + 1) + k) * N_OBS_FIELDS
            active = P[no * (n + 1) * N_OBS_FIELDS + i]
            out.append(ObstacleStage(p=P[o:o + 2], v=P[o + 2:o + 4], yaw=P[o + 4], active=active))
        return out

    def _build(self) -> None:
        p, T = self.params, self.params.dt
        n, no = p.horizon, p.max_obstacles
        n_pred = no * (n + 1) * N_OBS_FIELDS
        P = ca.SX.sym("p", n_pred + no + self.n_theta + 4)
        theta = P[n_pred + no:n_pred + no + self.n_theta]
        y_lo, y_hi, y_ref, v_ref = P[-4], P[-3], P[-2], P[-1]
        soft = p.soft_bounds
        tan_psi = math.tan(p.psi_max)
        xs = [ca.SX.sym(f"x{k}", NX) for k in range(n + 1)]
        us = [ca.SX.sym(f"u{k}", self.nu) for k in range(n)]
        inf = np.inf
        w, g, lbg, ubg, ng = [], [], [], [], []
        J = ca.SX(0.0)
        for k in range(n + 1):
            x = xs[k]
            w.append(x)
            rows, lo, hi = [], [], []
            if k >= 1:  # predicted state j = k: its cost and course limit (x_0 is fixed)
                acc = x[IAX:IAY + 1]  # the acceleration that led into x_k
                field_u = self.penalty.build(x, acc, self._obstacles_at(k, P), theta)
                J += (p.c4 * field_u + p.w_y * (x[IY] - y_ref) ** 2
                      + p.q_v * (x[IVX] - v_ref) ** 2 + p.w_ydot * x[IVY] ** 2)
                if not soft:
                    rows += [x[IVY] - tan_psi * x[IVX], -x[IVY] - tan_psi * x[IVX]]
                    lo += [-inf, -inf]
                    hi += [0.0, 0.0]
            if k < n:
                u = us[k]
                w.append(u)
                a = u[0:2]
                x_next = ca.vertcat(x[IX] + T * x[IVX] + 0.5 * T * T * a[0],
                                    x[IY] + T * x[IVY] + 0.5 * T * T * a[1],
                                    x[IVX] + T * a[0], x[IVY] + T * a[1], a[0], a[1])
                # Gap-closing rows first, as x_{k+1} - F(x_k, u_k): the form fatrop requires.
                g.append(xs[k + 1] - x_next)
                lbg += [0.0] * NX
                ubg += [0.0] * NX
                rows.append(ca.sumsqr(a))
                lo.append(-inf)
                hi.append(self._a_max**2)
                # Distance at the *next* position, so that the slack u_k stays in this stage.
                for i, ob in enumerate(self._obstacles_at(k + 1, P)):
                    s = u[2 + i]
                    margin = self._distance_margin(x_next[IX], x_next[IY], ob, (k + 1) * T)
                    rows.append(ob.active * margin + s)
                    lo.append(0.0)
                    hi.append(inf)
                    J += p.slack_linear * s + p.slack_quadratic * s * s
                if soft:  # road edges and course limit of the next state, with slack sigma_k
                    sig = u[2 + no]
                    rows += [x_next[IY] - y_hi - sig, y_lo - x_next[IY] - sig,
                             x_next[IVY] - tan_psi * x_next[IVX] - sig,
                             -x_next[IVY] - tan_psi * x_next[IVX] - sig]
                    lo += [-inf] * 4
                    hi += [0.0] * 4
                    J += p.slack_linear * sig + p.slack_quadratic * sig * sig
                J += p.r_u * ca.sumsqr(a) + p.r_du * ca.sumsqr(a - x[IAX:IAY + 1]) / (T * T)
            g += rows
            lbg += lo
            ubg += hi
            ng.append(len(rows))
        self._lbg, self._ubg = np.array(lbg), np.array(ubg)
        self._n_pred = n_pred
        self._np = P.numel()
        nlp = {"x": ca.vertcat(*w), "f": J, "g": ca.vertcat(*g), "p": P}
        self._nw = nlp["x"].numel()
        structure = {"N": n, "nx": [NX] * (n + 1), "nu": [self.nu] * n + [0], "ng": ng}
        self._solver = self._make_solver(p.solver, nlp, structure)
        # IPOPT warm-started with multipliers needs its own instance (an option set at build).
        self._solver_warm = (self._make_solver("ipopt", nlp, structure, warm=True)
                             if p.solver == "ipopt" else self._solver)
        # The fallback is rarely called: never worth a compiler run.
        self._fallback = (self._make_solver(p.fallback_solver, nlp, structure, jit=False)
                          if p.fallback_solver not in (None, p.solver) else None)
        lbx, ubx = np.full(self._nw, -inf), np.full(self._nw, inf)
        for k in range(n):
            su = self._sl(k, "u")
            lbx[su] = [p.a_x_min, -self._a_max] + [0.0] * (self.nu - 2)
            ubx[su] = [p.a_x_max, self._a_max] + [inf] * (self.nu - 2)
        self._lbx, self._ubx = lbx, ubx

    def _clearance(self, X, Y, ob, xp=ca):
        """Signed clearance to the keep-out, D - R (circle) or b (|d|_ellipse - 1) [m].

        ``xp`` is ``casadi`` for the NLP, ``numpy`` for arrays.
        """
        dX, dY = X - ob.p[0], Y - ob.p[1]
        if self.params.keepout is None:
            return xp.sqrt(dX * dX + dY * dY + 1e-6) - self.params.safe_distance
        a_k, b_k = self.params.keepout
        c, sn = xp.cos(ob.yaw), xp.sin(ob.yaw)
        dx, dy = (c * dX + sn * dY) / a_k, (-sn * dX + c * dY) / b_k
        return b_k * (xp.sqrt(dx * dx + dy * dy + 1e-9) - 1.0)

    def obstacle_variance(self, t):
        """(along, across) obstacle position variances at prediction time t [s], each
        ``sigma0^2 + (sigma_rate t)^2`` [m^2] (chance model)."""
        p = self.params
        return tuple(s0**2 + (sr * t) ** 2
                     for s0, sr in zip(p.obstacle_sigma0, p.obstacle_sigma_rate, strict=True))

    def _distance_margin(self, X, Y, ob, t: float, xp=ca):
        """The distance row's margin (>= 0 when satisfied) at prediction time t [m]."""
        p = self.params
        if p.distance_model == "deterministic":
            return self._clearance(X, Y, ob, xp)
        return cantelli_clearance(X - ob.p[0], Y - ob.p[1], ob.yaw, self.obstacle_variance(t),
                                  risk=p.risk_level, keepout=p.keepout,
                                  safe_distance=p.safe_distance, xp=xp)

    def _make_solver(self, name: str, nlp: dict, structure: dict, *, warm: bool = False,
                     jit: bool = True):
        p = self.params
        opts = {"print_time": False, "error_on_fail": False}
        if name == "fatrop":
            opts.update(structure_detection="manual", **structure)
            opts["fatrop"] = {"print_level": 0, "max_iter": p.max_iter, "tol": p.tol,
                              "mu_init": 1e-2}
        else:
            opts["ipopt"] = {"print_level": 0, "sb": "yes", "max_iter": p.max_iter, "tol": p.tol,
                             "mu_init": 1e-2}
            if warm:
                opts["ipopt"].update(warm_start_init_point="yes", warm_start_bound_push=1e-6,
                                     warm_start_mult_bound_push=1e-6, mu_init=1e-4)
        label = f"pfr_path_mpc_{name}{'_warm' if warm else ''}"
        if not (p.jit and jit):
            return ca.nlpsol(label, name, nlp, opts)
        opts.update(jit=True, compiler="shell", jit_serialize="embed",
                    jit_options={"flags": ["-O1"]})
        cache_dir = Path(p.jit_cache_dir).resolve() if p.jit_cache_dir is not None else None
        with _in_jit_workdir():
            if cache_dir is None:
                return ca.nlpsol(label, name, nlp, opts)
            # The key covers the whole NLP expression, the options and the CasADi version.
            expr = ca.Function("key", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]]).serialize()
            key = hashlib.sha256(f"{ca.__version__}|{label}|{opts!r}|{expr}".encode())
            path = cache_dir / f"{label}_{key.hexdigest()[:20]}.casadi"
            if path.exists():
                try:
                    return ca.Function.load(str(path))
                except RuntimeError:  # a stale or truncated file: rebuild it
                    pass
            solver = ca.nlpsol(label, name, nlp, opts)
            path.parent.mkdir(parents=True, exist_ok=True)
            part = path.with_name(f"{path.name}.{os.getpid()}.part")
            solver.save(str(part))
            os.replace(part, path)  # atomic: concurrent builders never see half a file
            return solver

    def variable_bounds(self, x0: np.ndarray, road: tuple[float, float] | None = None
                        ) -> tuple[np.ndarray, np.ndarray]:
        """The decision-variable boxes (lbx, ubx) of a solve from state ``x0`` (6-vector).

        Stage 0 is pinned to ``x0``; loose boxes on every predicted state keep the
        interior-point iterates finite (fatrop does not stop when an evaluation returns Inf/NaN)
        and are never active in practice; with hard bounds the road edges are boxes on Y.
        """
        n = self.params.horizon
        y_lo, y_hi = self._road_bounds(road)
        lbx, ubx = self._lbx.copy(), self._ubx.copy()
        lbx[self._sl(0, "x")] = ubx[self._sl(0, "x")] = x0
        reach = n * self.params.dt * (abs(x0[IVX]) + abs(x0[IVY]) + _V_BOX)
        for k in range(1, n + 1):
            o = self._sl(k, "x").start
            lbx[o + IX], ubx[o + IX] = x0[IX] - reach, x0[IX] + reach
            if self.params.soft_bounds:  # loose box only; the road rows are soft
                lbx[o + IY] = min(y_lo, x0[IY]) - reach
                ubx[o + IY] = max(y_hi, x0[IY]) + reach
            else:
                lbx[o + IY], ubx[o + IY] = y_lo, y_hi
            lbx[o + IVX:o + NX] = -_V_BOX
            ubx[o + IVX:o + NX] = _V_BOX
        return lbx, ubx

    def _road_bounds(self, road: tuple[float, float] | None) -> tuple[float, float]:
        lo, hi = road if road is not None else (self.params.road_y_min, self.params.road_y_max)
        half = 0.5 * self.vehicle.width
        return lo + half, hi - half

    # ---- solving ---------------------------------------------------------------------------
    def parameters(self, obstacles: Sequence[ObstacleState | None] = (), *,
                   theta: Sequence[float] = (), y_ref: float = 0.0,
                   v_ref: float = 0.0, road: tuple[float, float] | None = None) -> np.ndarray:
        """The NLP parameter vector: predicted obstacles, active flags, theta, the CG's road
        bounds (soft-bound rows), y_ref, v_ref."""
        n, no = self.params.horizon, self.params.max_obstacles
        if len(obstacles) > no:
            raise ValueError(f"{len(obstacles)} obstacles given, the planner has {no} slots "
                             f"(PlannerParams.max_obstacles)")
        if len(theta) != self.n_theta:
            raise ValueError(f"theta must have {self.n_theta} entries, got {len(theta)}")
        P = np.zeros(self._np)
        times = self.params.dt * np.arange(n + 1)
        for i, ob in enumerate(obstacles):
            if ob is None or not ob.active:
                continue  # an inactive slot: zeros, multiplied by active = 0 everywhere
            o = i * (n + 1) * N_OBS_FIELDS
            P[o:o + (n + 1) * N_OBS_FIELDS] = predict_obstacle(ob, times).ravel()
            P[self._n_pred + i] = 1.0
        P[self._n_pred + no:self._n_pred + no + self.n_theta] = theta
        P[-4], P[-3] = self._road_bounds(road)
        P[-2], P[-1] = y_ref, v_ref
        return P

    def _initial_guess(self, x0: np.ndarray) -> np.ndarray:
        n, T = self.params.horizon, self.params.dt
        if self._w_prev is not None:  # shift by one stage, repeat the last input
            wp = self._w_prev
            guess = np.empty_like(wp)
            step = NX + self.nu
            guess[:(n - 1) * step + NX] = wp[step:n * step + NX]
            guess[self._sl(n - 1, "u")] = wp[self._sl(n - 1, "u")]
            xl = wp[self._sl(n, "x")]
            a = guess[self._sl(n - 1, "u")][:2]
            guess[self._sl(n, "x")] = np.r_[_rollout(xl, a[None], T)[-1], a]
        else:  # constant velocity, zero input, zero slack
            guess = np.zeros(self._nw)
            xs = _rollout(x0, np.zeros((n, 2)), T)
            for k in range(n + 1):
                guess[self._sl(k, "x")] = np.r_[xs[k], 0.0, 0.0]
        guess[self._sl(0, "x")] = x0
        return guess

    def _detour(self, guess: np.ndarray, P: np.ndarray, y_lo: float, y_hi: float) -> np.ndarray:
        """Bend a guess that runs through an active obstacle to pass it on the freer side.

        Head-on geometry is symmetric about the obstacle's line: a straight guess sits on a saddle
        where the distance constraint has no lateral gradient, and the solver then accepts the
        slack (drives "through" the obstacle) instead of swerving. The detour ramps the guess'
        Y linearly to ``Y_o +/- (R + 0.5 m)`` (R the lateral keep-out size) at the first stage
        inside the keep-out (the side nearer the current guess and inside the road; the left on a
        tie) and holds it after.
        """
        n, no, T = self.params.horizon, self.params.max_obstacles, self.params.dt
        half = self.params.keepout[1] if self.params.keepout else self.params.safe_distance
        iX = np.array([self._sl(k, "x").start for k in range(n + 1)])
        for i in range(no):
            if P[self._n_pred + i] == 0.0:
                continue
            pred = P[i * (n + 1) * N_OBS_FIELDS:(i + 1) * (n + 1) * N_OBS_FIELDS]
            pred = pred.reshape(n + 1, N_OBS_FIELDS)
            X, Y = guess[iX + IX], guess[iX + IY]
            ob = ObstacleStage(p=pred[:, 0:2].T, v=pred[:, 2:4].T, yaw=pred[:, 4], active=1.0)
            margin = self._distance_margin(X, Y, ob, T * np.arange(n + 1), np)
            hits = np.flatnonzero(margin[1:] < 0.0) + 1
            if hits.size == 0:
                continue
            k = int(hits[0])
            sides = [pred[k, 1] + sgn * (half + 0.5) for sgn in (1.0, -1.0)]
            inside = [y for y in sides if y_lo <= y <= y_hi] or [float(np.clip(sides[0], y_lo,
                                                                                y_hi))]
            target = min(inside, key=lambda y: abs(y - Y[k]))
            ramp = np.minimum(np.arange(n + 1) / k, 1.0)
            Y_new = Y + (target - Y[k]) * ramp
            guess[iX + IY] = Y_new
            guess[iX[1:] + IVY] = np.r_[np.diff(Y_new[1:]), 0.0] / T  # x_0 stays as measured
        return guess

    def solve(self, state: Sequence[float], obstacles: Sequence[ObstacleState | None] = (), *,
              c0: float = 0.5, theta: Sequence[float] | None = None, y_ref: float = 0.0,
              v_ref: float | None = None, road: tuple[float, float] | None = None,
              a_prev: Sequence[float] | None = None) -> Plan:
        """Plan from ``state``; never raises for a numerical failure.

        Args:
            state: AV [X, Y, Xdot, Ydot] (global frame) [m, m, m/s, m/s]; a 6-vector also gives
                the previous input (ax_prev, ay_prev) [m/s^2].
            obstacles: up to ``max_obstacles`` measured obstacles (None or inactive: no effect).
            c0: fusion weight, used as ``theta = [c0]`` by a one-parameter penalty [-].
            theta: the penalty's parameters (overrides ``c0``).
            y_ref: lateral reference [m].
            v_ref: speed reference along X [m/s]; the current Xdot when None.
            road: (y_min, y_max) road edges overriding the parameters; the CG is kept half the
                car width inside them at stages 1..p [m].
            a_prev: previous input [m/s^2]; else from a 6-vector state, else the first input of
                the last successful plan (zero after a failure or :meth:`reset`).

        Returns:
            The plan. On failure ``success`` is False, the reason is in ``status`` and every
            trajectory array is NaN (use :func:`shifted` on the last good plan, or
            :func:`braking_plan`). Consecutive calls are assumed one T apart (the warm start
            shifts by one stage); call :meth:`reset` otherwise.
        """
        s = np.asarray(state, dtype=float).ravel()
        if s.size not in (4, NX):
            raise ValueError(f"state must have 4 or 6 entries, got {s.size}")
        if a_prev is not None:
            ap = np.asarray(a_prev, dtype=float)
        elif s.size == NX:
            ap = s[4:6]
        else:
            ap = self._a_prev
        x0 = np.r_[s[:4], ap]
        if theta is None:
            theta = [c0] * self.n_theta if self.n_theta <= 1 else None
            if theta is None:
                raise ValueError(f"the penalty takes {self.n_theta} parameters: pass theta")
        v_ref = float(x0[IVX]) if v_ref is None else float(v_ref)
        P = self.parameters(obstacles, theta=theta, y_ref=y_ref, v_ref=v_ref, road=road)
        if not (np.all(np.isfinite(x0)) and np.all(np.isfinite(P))):
            return self._failed("non-finite input (state, obstacles or references)")
        y_lo, y_hi = self._road_bounds(road)
        lbx, ubx = self.variable_bounds(x0, road)
        args = {"p": P, "lbx": lbx, "ubx": ubx, "lbg": self._lbg, "ubg": self._ubg}

        def guess():  # inside the boxes, so that the first evaluations are finite
            return np.clip(self._detour(self._initial_guess(x0), P, y_lo, y_hi), lbx, ubx)

        warm = self._w_prev is not None
        if warm and self._lam is not None and self._solver_warm is not self._solver:
            plan, sol = self._run(self._solver_warm, "ipopt", guess(), args, self._lam)
        else:
            plan, sol = self._run(self._solver, self.params.solver, guess(), args)
        if not plan.success and self._fallback is not None:
            self.reset()
            first = plan
            plan, sol = self._run(self._fallback, self.params.fallback_solver, guess(), args)
            plan = dataclasses.replace(
                plan, status=plan.status if not plan.success else
                f"ok (fallback {self.params.fallback_solver}; {first.status})",
                solve_time_s=plan.solve_time_s + first.solve_time_s,
                iterations=plan.iterations + first.iterations)
        if plan.success:
            self._w_prev = np.asarray(sol["x"]).ravel()
            self._lam = {"lam_x0": sol["lam_x"], "lam_g0": sol["lam_g"]}
            self._a_prev = np.array([plan.a_x[0], plan.a_y[0]])
        else:
            self.reset()
        return plan

    def _run(self, solver, name: str, guess: np.ndarray, args: dict, lam: dict | None = None):
        """One solver call, checked: converged, finite and feasible within ``feas_tol``."""
        t0 = time.process_time()
        try:
            sol = solver(x0=guess, **args, **(lam or {}))
        except RuntimeError as err:  # casadi raises for evaluation errors (NaN/Inf)
            msg = str(err).strip().splitlines()
            return self._failed(f"{name} error: {msg[-1][:200] if msg else 'unknown'}",
                                time.process_time() - t0), None
        elapsed = time.process_time() - t0
        stats = solver.stats()
        iters = int(stats.get("iter_count", 0) or 0)
        w, gv = np.asarray(sol["x"]).ravel(), np.asarray(sol["g"]).ravel()
        cost = float(sol["f"])
        with np.errstate(invalid="ignore"):
            viol = max(float(np.max(np.r_[args["lbx"] - w, w - args["ubx"]], initial=0.0)),
                       float(np.max(np.r_[self._lbg - gv, gv - self._ubg], initial=0.0)))
        status = "ok"
        if not stats.get("success", False):
            status = f"{name} not converged: {stats.get('return_status', 'unknown')}"
        elif not (np.all(np.isfinite(w)) and np.all(np.isfinite(gv)) and math.isfinite(cost)):
            status = "non-finite solution"
        elif not viol <= self.params.feas_tol:
            status = f"infeasible solution: max violation {viol:.3g}"
        if status != "ok":  # never hand out an unchecked iterate
            return self._failed(status, elapsed, iters), sol
        return self._plan_from_w(w, status=status, success=True, solve_time_s=elapsed,
                                 iterations=iters, cost=cost), sol

    def _plan_from_w(self, w: np.ndarray, **kw) -> Plan:
        n = self.params.horizon
        xs = np.array([w[self._sl(k, "x")] for k in range(n + 1)])
        us = np.array([w[self._sl(k, "u")] for k in range(n)])
        no = self.params.max_obstacles
        return _plan_from(xs[:, :4], us[:, :2], self.params.dt, slack=us[:, 2:2 + no].copy(), **kw)

    def _failed(self, reason: str, elapsed: float = 0.0, iterations: int = 0) -> Plan:
        """A failure: every trajectory array NaN, the reason in ``status``."""
        n = self.params.horizon
        nan_x, nan_u = np.full(n + 1, np.nan), np.full(n, np.nan)
        return Plan(t=self.params.dt * np.arange(n + 1), X=nan_x, Y=nan_x.copy(),
                    Xdot=nan_x.copy(), Ydot=nan_x.copy(), a_x=nan_u, a_y=nan_u.copy(),
                    course=nan_x.copy(), status=reason, success=False, solve_time_s=elapsed,
                    iterations=iterations, slack=np.full((n, self.params.max_obstacles), np.nan))
