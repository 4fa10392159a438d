"""Path tracker: linear time-varying MPC on the dynamic single-track model (Falcone-style).

Prediction model (method.md section 6). States relative to the reference path, plus the steer:

    x = [e_y, e_psi, v_y, r, delta]        input u = d(delta)/dt

with ``e_y`` the lateral offset of the CG from the path (left positive) [m],
``e_psi = psi - course`` the heading error [rad], ``v_y``, ``r`` the body lateral velocity [m/s]
and yaw rate [rad/s] and ``delta`` the road-wheel steer [rad]. Carrying the steer as a state makes
the steer limit a state bound and the steer-rate limit an input bound, and keeps the cost
stage-wise. The dynamics are

    de_y/dt = v_x e_psi + v_y,   de_psi/dt = r - w,   d[v_y, r]/dt = A(v_x) [v_y, r] + B delta

where ``w`` is the reference course rate (curvature feed-forward, ``kappa v_x``) and ``A``, ``B``
the linear-tyre matrices of :func:`pfr_mujoco.control.bicycle.lateral_matrices`. Each stage is
linearised at its own predicted speed (the current ``v_x`` plus the change of the reference speed
profile, floored at ``min_speed``) and discretised with a zero-order hold on ``u`` and ``w``
(:class:`pfr_mujoco.control.bicycle.ZohTable`: exact matrix exponentials tabulated over speed at
set-up, interpolated each step; entry error below 1e-5).

Heading versus course: the planner's ``course`` is the direction of travel of its point mass, the
car's heading differs from it by the sideslip. The cost therefore penalises the *course error*
``e_psi + v_y / v_x`` (direction of travel of the CG relative to the path, first order), not the
heading error, so a steady turn with sideslip costs nothing; ``v_y``, ``r`` and ``delta`` are
weighted lightly towards their linear steady-state cornering values on the reference.

The QP (sparse, states and inputs as variables) is set up once with OSQP; each step only updates
its values (``Px``, ``Ax``, ``q``, ``l``, ``u``) in the fixed sparsity pattern, then solves warm
started. A failed or non-finite solve returns the previous solution shifted in time, rate-limited
from the measured steer, and flags the status; the command is never NaN.
"""

from __future__ import annotations

import enum
import math
import time
from dataclasses import dataclass, fields
from typing import Protocol

import numpy as np
import osqp
import scipy.sparse as sp

from pfr_mujoco.control.bicycle import (
    EPSI,
    EY,
    NX,
    STEER,
    VY,
    W_COL,
    YAW_RATE,
    ZohTable,
    steady_state_lateral_velocity,
    steady_state_steer,
)
from pfr_mujoco.vehicle import VehicleParams


@dataclass(frozen=True)
class TrackerParams:
    """Tuning of the LTV-MPC path tracker. Weights are on squared errors, summed over stages."""

    horizon: int = 20
    """Number of prediction stages N [-]."""
    dt: float = 0.05
    """Prediction stage length [s]."""
    control_dt: float = 0.05
    """Period between ``step()`` calls; the steer command is ``delta_0 + u_0 control_dt`` [s]."""
    w_lateral: float = 1.0
    """Weight on the lateral error e_y [1/m^2]."""
    w_course: float = 10.0
    """Weight on the course error e_psi + v_y / v_x [1/rad^2]."""
    w_lateral_velocity: float = 0.01
    """Weight on v_y minus its steady-state value on the reference [s^2/m^2]."""
    w_yaw_rate: float = 0.05
    """Weight on r minus the reference course rate [s^2/rad^2]."""
    w_steer: float = 0.1
    """Weight on delta minus its steady-state value on the reference [1/rad^2]."""
    w_steer_rate: float = 0.5
    """Weight on the steer rate [s^2/rad^2]."""
    terminal_factor: float = 5.0
    """Multiplier of the state weights at the last stage [-]."""
    max_steer: float | None = None
    """Road-wheel steer limit; ``None`` = ``VehicleParams.max_steer`` [rad]."""
    max_steer_rate: float | None = None
    """Road-wheel steer-rate limit; ``None`` = ``VehicleParams.max_steer_rate`` [rad/s]."""
    min_speed: float = 2.0
    """Floor of the linearisation speed (the linear-tyre model is singular at v_x = 0) [m/s]."""
    table_speed_ratio: float = 0.0025
    """Relative speed spacing of the tabulated discrete-time models (log-spaced grid) [-]."""
    table_max_speed: float = 70.0
    """Highest tabulated speed; faster stages are discretised directly [m/s]."""
    speed_gain: float = 1.0
    """Proportional gain of the speed error in ``a_x_cmd`` [1/s]."""
    eps_abs: float = 1e-5
    """OSQP absolute tolerance [-]."""
    eps_rel: float = 1e-5
    """OSQP relative tolerance [-]."""
    max_iter: int = 4000
    """OSQP iteration limit [-]."""
    check_termination: int = 5
    """OSQP checks convergence every this many iterations [-]."""

    def validate(self) -> None:
        """Raise ValueError naming the first bad field."""
        if not isinstance(self.horizon, int) or self.horizon < 2:
            raise ValueError(f"TrackerParams.horizon must be an int >= 2, got {self.horizon!r}")
        for name in ("max_iter", "check_termination"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"TrackerParams.{name} must be an int >= 1, got {value!r}")
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in ("horizon", "max_iter", "check_termination") or value is None:
                continue
            positive = f.name not in ("w_lateral_velocity", "w_yaw_rate", "w_steer", "speed_gain")
            if not math.isfinite(value) or value < 0 or (positive and value == 0):
                need = "> 0" if positive else ">= 0"
                raise ValueError(f"TrackerParams.{f.name} must be finite and {need}, got {value!r}")
        if self.table_max_speed <= self.min_speed:
            raise ValueError("TrackerParams.table_max_speed must exceed min_speed")
        if self.control_dt > self.dt:
            raise ValueError(
                f"TrackerParams.control_dt ({self.control_dt}) must not exceed dt ({self.dt})"
            )


class TrackerStatus(str, enum.Enum):
    """Outcome of one tracker step (a str, so it logs and compares as text)."""

    SOLVED = "solved"
    INACCURATE = "solved_inaccurate"
    """OSQP stopped at reduced accuracy; the (finite) solution is used."""
    FALLBACK = "fallback"
    """The QP failed or returned non-finite values; the previous solution is shifted."""
    INVALID_INPUT = "invalid_input"
    """The state or the reference was not finite; the previous solution is shifted."""


class VehicleStateLike(Protocol):
    """What the tracker reads from the vehicle state (e.g. ``bicycle.BicycleState``)."""

    X: float  # global CG position [m]
    Y: float  # global CG position [m]
    yaw: float  # heading psi [rad]
    v_x: float  # body longitudinal velocity [m/s]
    v_y: float  # body lateral velocity [m/s]
    r: float  # yaw rate [rad/s]
    steer: float  # actual road-wheel angle [rad]


@dataclass(frozen=True)
class ReferencePath:
    """A planned path sampled in time (planner: 0.1 s over 2 s). All arrays have the same length.

    Any object with these five array attributes is accepted by :meth:`PathTracker.step`.
    """

    t: np.ndarray
    """Sample times, strictly increasing [s]."""
    X: np.ndarray
    """Global x of the planned point mass [m]."""
    Y: np.ndarray
    """Global y of the planned point mass [m]."""
    course: np.ndarray
    """Direction of travel of the planned point mass [rad]."""
    speed: np.ndarray
    """Planned speed [m/s]."""


@dataclass(frozen=True)
class TrackerOutput:
    """Commands and diagnostics of one tracker step."""

    steer_cmd: float
    """Road-wheel steer command to hold until the next step [rad]."""
    steer_rate: float
    """Steer rate implied by the command, from the measured steer [rad/s]."""
    a_x_cmd: float
    """Longitudinal acceleration command, ``a_ref + speed_gain (v_ref - v_x)``; on a fallback the
    last solved step's value [m/s^2]."""
    status: TrackerStatus
    """Outcome; anything but SOLVED / INACCURATE means a fallback command."""
    solve_time_s: float
    """CPU time of the whole step (time.process_time) [s]."""
    e_y_pred: np.ndarray
    """Predicted lateral error at stages 0..N, shape (N + 1,) [m]."""
    e_y: float
    """Current lateral error (left of the path positive); this and the next three are NaN when
    the status is INVALID_INPUT [m]."""
    e_psi: float
    """Current heading error psi - course [rad]."""
    v_ref: float
    """Reference speed at the projection of the car on the path [m/s]."""
    a_ref: float
    """Reference acceleration (slope of the speed profile) at the projection [m/s^2]."""
    iterations: int
    """OSQP iterations (0 when the solver was not called)."""

    @property
    def ok(self) -> bool:
        """True when the command comes from this step's QP solution."""
        return self.status in (TrackerStatus.SOLVED, TrackerStatus.INACCURATE)


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def _clip(value: float, lo: float, hi: float) -> float:
    return min(max(value, lo), hi)


def _unwrap(angle: np.ndarray) -> np.ndarray:
    d = np.diff(angle)
    if np.abs(d).max() < math.pi:
        return angle
    d -= (2.0 * math.pi) * np.round(d / (2.0 * math.pi))
    return angle[0] + np.concatenate(([0.0], np.cumsum(d)))


class _Triplets:
    """COO entries in a fixed order and their permutation into CSC data order."""

    def __init__(self, shape: tuple[int, int], rows: np.ndarray, cols: np.ndarray):
        self.shape = shape
        self.rows, self.cols = rows, cols
        # Data 1..nnz tags each entry, so explicit zeros survive and the CSC order is recoverable.
        tags = sp.coo_matrix((np.arange(1, rows.size + 1, dtype=float), (rows, cols)), shape=shape)
        csc = tags.tocsc()
        csc.sort_indices()
        if csc.nnz != rows.size:
            raise AssertionError("duplicate entries in a QP matrix pattern")
        self.perm = csc.data.astype(np.int64) - 1
        self.indices, self.indptr = csc.indices.copy(), csc.indptr.copy()

    def csc(self, values: np.ndarray) -> sp.csc_matrix:
        return sp.csc_matrix((values[self.perm], self.indices, self.indptr), shape=self.shape)


class PathTracker:
    """LTV-MPC lateral path tracker with a speed-profile acceleration command.

    Args:
        vehicle: Vehicle parameters (the prediction model and the default limits).
        params: Tuning; validated.
        rebuild_each_step: Re-run the OSQP setup every step instead of updating (benchmarks only).
    """

    def __init__(
        self,
        vehicle: VehicleParams,
        params: TrackerParams | None = None,
        *,
        rebuild_each_step: bool = False,
    ):
        self.vehicle = vehicle
        self.params = params = params or TrackerParams()
        params.validate()
        self.max_steer = vehicle.max_steer if params.max_steer is None else params.max_steer
        self.max_rate = (
            vehicle.max_steer_rate if params.max_steer_rate is None else params.max_steer_rate
        )
        self._rebuild = rebuild_each_step
        N = params.horizon
        self._N = N
        self._n = NX * (N + 1) + N
        self._iu = NX * (N + 1)  # index of u_0 in the decision vector
        self._build_pattern()
        nd = NX * (N + 1)
        self._lower = np.zeros(self._m)
        self._upper = np.zeros(self._m)
        self._lower[nd:nd + N], self._upper[nd:nd + N] = -self.max_steer, self.max_steer
        self._lower[nd + N:], self._upper[nd + N:] = -self.max_rate, self.max_rate
        self.model = ZohTable(vehicle, dt=params.dt, v_min=params.min_speed,
                              v_max=params.table_max_speed, ratio=params.table_speed_ratio)
        self.reset()

    # ---- QP structure -------------------------------------------------------------------
    def _build_pattern(self) -> None:
        N, iu = self._N, self._iu
        nd = NX * (N + 1)  # rows of the initial-state and dynamics equalities
        self._m = nd + 2 * N
        # Dynamics rows x_{k+1} - Phi_k x_k - Gamma_k u_k: per stage and row, the 5 state
        # columns then the input column, i.e. the row-major layout of exp(M dt)[:NX, :NX + 1].
        k, i, j = np.meshgrid(np.arange(N), np.arange(NX), np.arange(NX + 1), indexing="ij")
        stages = np.arange(1, N + 1)
        rows = np.concatenate([
            np.arange(nd),  # +x_k (identity)
            (NX * (k + 1) + i).ravel(),  # -Phi_k x_k, -Gamma_k u_k
            nd + stages - 1,  # steer bound rows
            nd + N + np.arange(N),  # steer-rate bound rows
        ])
        cols = np.concatenate([
            np.arange(nd),
            np.where(j < NX, NX * k + j, iu + k).ravel(),
            NX * stages + STEER,
            iu + np.arange(N),
        ])
        self._A = _Triplets((self._m, self._n), rows, cols)
        self._Ax = np.ones(rows.size)  # values in pattern order; the model part is rewritten
        self._Ax_model = slice(nd, nd + N * NX * (NX + 1))
        # Upper-triangular cost pattern per stage k = 1..N, then the inputs.
        diag = [EY, EPSI, VY, YAW_RATE, STEER]
        prow = [NX * stages[:, None] + np.array(diag), NX * stages[:, None] + EPSI]
        pcol = [NX * stages[:, None] + np.array(diag), NX * stages[:, None] + VY]
        prows = np.concatenate([np.concatenate(prow, axis=1).ravel(), iu + np.arange(N)])
        pcols = np.concatenate([np.concatenate(pcol, axis=1).ravel(), iu + np.arange(N)])
        self._P = _Triplets((self._n, self._n), prows, pcols)
        # Index maps that advance a solution by one stage (the last stage repeated).
        nxt = np.minimum(np.arange(N + 1) + 1, N)
        nxt_u = np.minimum(np.arange(N) + 1, N - 1)
        x_shift = (NX * nxt[:, None] + np.arange(NX)).ravel()
        self._z_shift = np.concatenate([x_shift, iu + nxt_u])
        self._y_shift = np.concatenate([x_shift, nd + nxt_u, nd + N + nxt_u])
        self._shift_ok = math.isclose(self.params.control_dt, self.params.dt)
        p = self.params
        self._stage_idx = NX * stages
        self._stage_factor = np.ones(N)
        self._stage_factor[-1] = p.terminal_factor
        f = self._stage_factor
        base = np.stack([p.w_lateral * f, p.w_course * f, p.w_lateral_velocity * f,
                         p.w_yaw_rate * f, p.w_steer * f, 0 * f], axis=1)
        self._Px_base = 2.0 * np.concatenate([base.ravel(), np.full(N, p.w_steer_rate)])

    def _setup(self, v_x: float) -> None:
        N = self._N
        Px, _ = self._cost_values(np.full(N, v_x), np.zeros(N))
        Phi = self.model(np.full(N, v_x))
        self._solver.setup(
            P=self._P.csc(Px), q=np.zeros(self._n), A=self._A.csc(self._constraint_values(Phi)),
            l=np.zeros(self._m), u=np.zeros(self._m), **self._osqp_settings()
        )

    def _osqp_settings(self) -> dict:
        p = self.params
        return dict(
            eps_abs=p.eps_abs, eps_rel=p.eps_rel, max_iter=p.max_iter, verbose=False,
            warm_starting=True, polishing=False, check_termination=p.check_termination,
            # Rho adapted on an iteration count, not on measured time: runs are deterministic.
            adaptive_rho=1, adaptive_rho_interval=25,
            # Measured on braking lane changes: about 30 % fewer iterations than the defaults
            # (alpha 1.6, duality-gap check on) at the same eps.
            alpha=1.4, check_dualgap=False,
        )

    def _constraint_values(self, Phi: np.ndarray) -> np.ndarray:
        """A values in pattern order from the discrete models ``Phi``, shape (N, >= NX, 7)."""
        self._Ax[self._Ax_model] = -Phi[:, :NX, :NX + 1].ravel()
        return self._Ax

    def _cost_values(self, v_stage: np.ndarray, w_stage: np.ndarray) -> tuple[np.ndarray, ...]:
        """P values (pattern order) and q for stages 1..N.

        Args:
            v_stage: Linearisation speed at stages 1..N, shape (N,) [m/s].
            w_stage: Reference course rate after stages 1..N, shape (N,) [rad/s].
        """
        p, N, veh, f = self.params, self._N, self.vehicle, self._stage_factor
        Px = self._Px_base.copy()
        stage = Px[:6 * N].reshape(N, 6)  # per stage: diagonal EY, EPSI, VY, R, STEER; EPSI-VY
        wc = (2.0 * p.w_course) * f
        stage[:, 2] += wc / v_stage**2  # the course error e_psi + v_y / v_x, squared
        stage[:, 5] = wc / v_stage
        q = np.zeros(self._n)
        st = self._stage_idx
        q[st + VY] = (-2.0 * p.w_lateral_velocity) * f * steady_state_lateral_velocity(
            veh, v_stage, w_stage)
        q[st + YAW_RATE] = (-2.0 * p.w_yaw_rate) * f * w_stage
        q[st + STEER] = (-2.0 * p.w_steer) * f * steady_state_steer(veh, v_stage, w_stage)
        return Px, q

    # ---- public -------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the previous solution (fallback memory and warm start)."""
        self._plan_delta: np.ndarray | None = None
        self._plan_ey = np.zeros(self._N + 1)
        self._plan_age = 0
        self._z = self._y = None  # last primal / dual solution, for the shifted warm start
        self._last_cmd = 0.0
        self._last_ax = 0.0
        # A fresh OSQP workspace: OSQP adapts rho and keeps its iterates and factorisation, so
        # only a new set-up makes a reset tracker repeat a run bit for bit. Once per run; every
        # step only updates.
        self._solver = osqp.OSQP()
        self._setup(v_x=20.0)
        self._solver.warm_start(x=np.zeros(self._n), y=np.zeros(self._m))

    def step(self, state: VehicleStateLike, ref: ReferencePath) -> TrackerOutput:
        """One control step: project, resample the reference, update and solve the QP.

        Args:
            state: Vehicle state (X, Y, yaw, v_x, v_y, r, steer; SI, body-frame velocities).
            ref: Reference path (t, X, Y, course, speed arrays of equal length >= 2).

        Returns:
            The commands; finite and within the steer and steer-rate limits in every case.

        Raises:
            ValueError: The reference arrays are not 1-D of one common length >= 2.
        """
        t0 = time.process_time()
        arrays = [np.asarray(getattr(ref, k), dtype=float) for k in ("t", "X", "Y", "course",
                                                                    "speed")]
        if any(a.ndim != 1 or a.size != arrays[0].size for a in arrays) or arrays[0].size < 2:
            raise ValueError("reference t, X, Y, course, speed must be 1-D, equal length >= 2")
        x_meas = np.array([state.X, state.Y, state.yaw, state.v_x, state.v_y, state.r, state.steer],
                          dtype=float)
        finite = np.isfinite(x_meas).all() and all(np.isfinite(a).all() for a in arrays)
        if not finite or np.any(np.diff(arrays[0]) <= 0):
            return self._fallback(state.steer, TrackerStatus.INVALID_INPUT, t0, 0, (np.nan,) * 4)
        return self._solve(x_meas, *arrays, t0)

    # ---- internals ----------------------------------------------------------------------
    def _solve(self, xm, t, X, Y, course, speed, t0) -> TrackerOutput:
        p, N, dt = self.params, self._N, self.params.dt
        course = _unwrap(course)
        pts = np.stack([X, Y], axis=1)
        seg = np.diff(pts, axis=0)
        keep = np.concatenate(([True], np.hypot(seg[:, 0], seg[:, 1]) > 1e-6))
        if not keep.all():  # the plan dwells (stops): keep the first arrival at each point
            pts, t_s, c_s = pts[keep], t[keep], course[keep]
        else:
            t_s, c_s = t, course
        if pts.shape[0] < 2:  # the plan stands still: continue straight along its course
            pts = np.vstack([pts, pts[0] + [math.cos(c_s[0]), math.sin(c_s[0])]])
            t_s, c_s = np.append(t_s, t_s[0]), np.append(c_s, c_s[0])
        seg = np.diff(pts, axis=0)
        seg_len = np.hypot(seg[:, 0], seg[:, 1])
        s = np.concatenate(([0.0], np.cumsum(seg_len)))
        # Nearest segment; the first and last segments extend beyond the ends of the path.
        rel = xm[:2] - pts[:-1]
        lam = (rel[:, 0] * seg[:, 0] + rel[:, 1] * seg[:, 1]) / seg_len**2
        lam[1:] = np.maximum(lam[1:], 0.0)
        lam[:-1] = np.minimum(lam[:-1], 1.0)
        foot = rel - lam[:, None] * seg
        i = int(np.argmin(foot[:, 0] ** 2 + foot[:, 1] ** 2))
        s0 = s[i] + lam[i] * seg_len[i]
        e_y = float(seg[i, 0] * rel[i, 1] - seg[i, 1] * rel[i, 0]) / seg_len[i]
        e_psi = _wrap(xm[2] - float(np.interp(s0, s, c_s)))
        t_proj = float(np.interp(s0, s, t_s))
        j = min(max(int(np.searchsorted(t, t_proj, side="right")) - 1, 0), t.size - 2)
        a_ref = float((speed[j + 1] - speed[j]) / (t[j + 1] - t[j]))
        v_ref = float(np.interp(t_proj, t, speed))
        # Predicted speed: the current speed plus the change of the reference profile.
        v_pred = np.interp(t_proj + dt * np.arange(N + 1), t, speed) + (xm[3] - v_ref)
        np.maximum(v_pred, 0.0, out=v_pred)
        s_k = s0 + np.concatenate(([0.0], np.cumsum((0.5 * dt) * (v_pred[1:] + v_pred[:-1]))))
        w = np.diff(np.interp(s_k, s, c_s)) * (1.0 / dt)  # reference course rate per interval
        v_lin = np.maximum(v_pred, p.min_speed)
        Phi = self.model.rows(v_lin[:N])
        w_stage = np.append(w[1:], w[-1])  # the rate acting during the interval after stage k
        Px, q = self._cost_values(v_lin[1:], w_stage)
        delta0 = _clip(float(xm[6]), -self.max_steer, self.max_steer)
        nd = NX * (N + 1)
        lower, upper = self._lower, self._upper
        lower[:NX] = (e_y, e_psi, xm[4], xm[5], delta0)
        lower[NX:nd] = (Phi[:, :NX, W_COL] * w[:, None]).ravel()
        upper[:nd] = lower[:nd]
        Ax = self._constraint_values(Phi)
        if self._rebuild:
            self._solver = osqp.OSQP()
            self._solver.setup(P=self._P.csc(Px), q=q, A=self._A.csc(Ax), l=lower, u=upper,
                               **self._osqp_settings())
        else:
            self._solver.update(q=q, l=lower, u=upper, Px=Px[self._P.perm], Ax=Ax[self._A.perm])
        if self._z is not None:
            # The previous solution advanced by one stage is the natural warm start.
            self._solver.warm_start(x=self._z[self._z_shift], y=self._y[self._y_shift])
        res = self._solver.solve(raise_error=False)
        diag = (e_y, e_psi, v_ref, a_ref)
        status = res.info.status_val
        z = res.x
        if status not in self._GOOD or z is None or not np.isfinite(z).all():
            self._z = self._y = None
            self._solver.warm_start(x=np.zeros(self._n), y=np.zeros(self._m))
            return self._fallback(xm[6], TrackerStatus.FALLBACK, t0, int(res.info.iter), diag)
        traj = z[:nd].reshape(N + 1, NX)
        u0 = _clip(float(z[self._iu]), -self.max_rate, self.max_rate)
        cmd = _clip(delta0 + u0 * p.control_dt, -self.max_steer, self.max_steer)
        self._plan_delta, self._plan_ey = traj[:, STEER].copy(), traj[:, EY].copy()
        self._plan_age = 0
        if self._shift_ok:
            self._z, self._y = z.copy(), res.y.copy()
        self._last_cmd = cmd
        self._last_ax = a_ref + p.speed_gain * (v_ref - float(xm[3]))
        solved = status == osqp.SolverStatus.OSQP_SOLVED
        return TrackerOutput(
            steer_cmd=cmd, steer_rate=(cmd - delta0) / p.control_dt, a_x_cmd=self._last_ax,
            status=TrackerStatus.SOLVED if solved else TrackerStatus.INACCURATE,
            solve_time_s=time.process_time() - t0, e_y_pred=traj[:, EY].copy(), e_y=e_y,
            e_psi=e_psi, v_ref=v_ref, a_ref=a_ref, iterations=int(res.info.iter),
        )

    _GOOD = (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)

    def _fallback(self, steer_meas, status, t0, iters, diag) -> TrackerOutput:
        """The previous solution shifted by the time since it was computed, rate-limited."""
        p, N = self.params, self._N
        base = float(steer_meas) if math.isfinite(steer_meas) else self._last_cmd
        base = _clip(base, -self.max_steer, self.max_steer)
        self._plan_age += 1
        k_time = p.dt * np.arange(N + 1)
        shift = self._plan_age * p.control_dt
        if self._plan_delta is None:
            target, e_y_pred = base, np.full(N + 1, diag[0] if math.isfinite(diag[0]) else 0.0)
        else:
            target = float(np.interp(shift + p.control_dt, k_time, self._plan_delta))
            e_y_pred = np.interp(k_time + shift, k_time, self._plan_ey)
        step = self.max_rate * p.control_dt
        cmd = _clip(_clip(target, base - step, base + step), -self.max_steer, self.max_steer)
        self._last_cmd = cmd
        e_y, e_psi, v_ref, a_ref = diag
        return TrackerOutput(
            steer_cmd=cmd, steer_rate=(cmd - base) / p.control_dt, a_x_cmd=self._last_ax,
            status=status, solve_time_s=time.process_time() - t0, e_y_pred=e_y_pred,
            e_y=e_y, e_psi=e_psi, v_ref=v_ref, a_ref=a_ref, iterations=iters,
        )
