"""Dynamic single-track ("bicycle") model with linear tyres, in pure numpy.

Two uses: the linear lateral matrices and the path-error model built on them are the tracker's
prediction model (:func:`lateral_matrices`, :func:`path_error_matrices`, :class:`ZohTable`), and
the nonlinear-kinematics simulator (:class:`BicycleSim`) closes the loop with the tracker and the
speed controller in tests without MuJoCo.

Axes follow ISO 8855 (x forward, y left, z up, yaw counter-clockwise positive). The body-frame
velocities ``v_x``, ``v_y`` and the yaw rate ``r`` are those of the centre of gravity. Slip angles
are positive when the tyre force they produce points to the left:
``alpha_f = delta - atan((v_y + a r) / v_x)``, ``alpha_r = -atan((v_y - b r) / v_x)``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pfr_mujoco.vehicle import G, VehicleParams


def lateral_matrices(
    vehicle: VehicleParams, v_x: float | np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Linear single-track lateral dynamics ``d[v_y, r]/dt = A [v_y, r] + B delta``.

    Small slip angles, linear axle tyres (``F_y = C alpha``), constant ``v_x``.

    Args:
        vehicle: Vehicle parameters (mass, yaw inertia, a, b, axle cornering stiffnesses).
        v_x: Longitudinal speed [m/s], > 0; a scalar or an array of speeds.

    Returns:
        ``A`` of shape ``(..., 2, 2)`` [1/s, m/s^2 per rad/s, ...] and ``B`` of shape ``(..., 2)``
        [m/s^2 per rad, 1/s^2 per rad], broadcast over the shape of ``v_x``.
    """
    v = np.asarray(v_x, dtype=float)
    m, iz, a, b = vehicle.mass, vehicle.yaw_inertia, vehicle.a, vehicle.b
    cf, cr = vehicle.cornering_stiffness_front, vehicle.cornering_stiffness_rear
    A = np.empty(v.shape + (2, 2))
    A[..., 0, 0] = -(cf + cr) / (m * v)
    A[..., 0, 1] = -(a * cf - b * cr) / (m * v) - v
    A[..., 1, 0] = -(a * cf - b * cr) / (iz * v)
    A[..., 1, 1] = -(a * a * cf + b * b * cr) / (iz * v)
    B = np.empty(v.shape + (2,))
    B[..., 0] = cf / m
    B[..., 1] = a * cf / iz
    return A, B


def steady_state_lateral_velocity(
    vehicle: VehicleParams, v_x: float | np.ndarray, yaw_rate: float | np.ndarray
) -> np.ndarray:
    """Steady-state cornering lateral velocity of the linear model [m/s].

    From the rear-axle force balance ``C_r (b r - v_y) / v_x = m v_x r a / L``.

    Args:
        vehicle: Vehicle parameters.
        v_x: Longitudinal speed [m/s], > 0.
        yaw_rate: Yaw rate [rad/s].
    """
    v = np.asarray(v_x, dtype=float)
    lr = vehicle.wheelbase * vehicle.cornering_stiffness_rear
    return np.asarray(yaw_rate) * (vehicle.b - vehicle.mass * vehicle.a * v * v / lr)


def steady_state_steer(
    vehicle: VehicleParams, v_x: float | np.ndarray, yaw_rate: float | np.ndarray
) -> np.ndarray:
    """Steady-state road-wheel steer of the linear model, ``(L + K v^2) r / v`` [rad].

    Args:
        vehicle: Vehicle parameters.
        v_x: Longitudinal speed [m/s], > 0.
        yaw_rate: Yaw rate [rad/s].
    """
    v = np.asarray(v_x, dtype=float)
    return (vehicle.wheelbase + vehicle.understeer_gradient * v * v) * np.asarray(yaw_rate) / v


# ---- path-error model: the tracker's prediction model ------------------------------------
# Named indices of the error state [e_y, e_psi, v_y, r, delta] and of the extra columns of the
# augmented [x, u, w] matrix (u = steer rate, w = reference course rate).
EY, EPSI, VY, YAW_RATE, STEER = range(5)
NX = 5
U_COL, W_COL = 5, 6


def path_error_matrices(vehicle: VehicleParams, v_x: np.ndarray, dt: float) -> np.ndarray:
    """Augmented continuous path-error model times ``dt``, one per speed, shape (K, 7, 7).

    ``d/dt [x; u; w] = M [x; u; w]`` with ``x = [e_y, e_psi, v_y, r, delta]``, ``u`` the steer rate
    and ``w`` the reference course rate (both held, so their rows are zero):
    ``de_y/dt = v_x e_psi + v_y``, ``de_psi/dt = r - w``, ``d[v_y, r]/dt`` from
    :func:`lateral_matrices`, ``d delta/dt = u``. ``expm(M)`` is the zero-order-hold discretisation.

    Args:
        vehicle: Vehicle parameters.
        v_x: Linearisation speeds, shape (K,), > 0 [m/s].
        dt: Interval length [s].
    """
    v = np.asarray(v_x, dtype=float)
    M = np.zeros((v.size, 7, 7))
    A, B = lateral_matrices(vehicle, v)
    M[:, EY, EPSI] = v
    M[:, EY, VY] = 1.0
    M[:, EPSI, YAW_RATE] = 1.0
    M[:, EPSI, W_COL] = -1.0
    M[:, VY:YAW_RATE + 1, VY:YAW_RATE + 1] = A
    M[:, VY:YAW_RATE + 1, STEER] = B
    M[:, STEER, U_COL] = 1.0
    return M * dt


def expm_batch(M: np.ndarray, order: int = 8) -> np.ndarray:
    """Matrix exponentials of a stack of small matrices, shape (..., n, n).

    Scaling and squaring with a Horner-evaluated Taylor series; the scaled 1-norm is <= 0.5, so the
    relative truncation error is below ``0.5**(order + 1) / (order + 1)!`` (5e-9 for order 8).
    """
    norm = float(np.abs(M).sum(axis=-2).max())
    s = max(0, math.ceil(math.log2(norm / 0.5))) if norm > 0 else 0
    X = M * (1.0 / 2.0**s)
    E = X * (1.0 / order)
    np.einsum("...ii->...i", E)[...] += 1.0
    for k in range(order - 1, 0, -1):
        E = X @ E
        E *= 1.0 / k
        np.einsum("...ii->...i", E)[...] += 1.0
    for _ in range(s):
        E = E @ E
    return E


class ZohTable:
    """Zero-order-hold path-error models tabulated over speed, interpolated linearly.

    The grid is log-spaced (denser where the dynamics change fastest with speed, at low speed);
    speeds above ``v_max`` are discretised directly with :func:`expm_batch`.

    Args:
        vehicle: Vehicle parameters.
        dt: Interval length [s].
        v_min: Lowest tabulated speed; callers floor their speeds here [m/s].
        v_max: Highest tabulated speed [m/s].
        ratio: Relative spacing of the grid [-].
    """

    def __init__(self, vehicle: VehicleParams, *, dt: float, v_min: float, v_max: float,
                 ratio: float):
        self.vehicle, self.dt, self.v_min = vehicle, dt, v_min
        dlog = math.log1p(ratio)
        self._inv_dlog = 1.0 / dlog
        n_grid = math.ceil(math.log(v_max / v_min) / dlog) + 2
        self.speeds = v_min * np.exp(dlog * np.arange(n_grid))
        self.table = expm_batch(path_error_matrices(vehicle, self.speeds, dt))
        self._rows = np.ascontiguousarray(self.table[:, :NX])

    def _interp(self, v: np.ndarray, table: np.ndarray, n_rows: int) -> np.ndarray:
        pos = np.log(v * (1.0 / self.v_min)) * self._inv_dlog
        if pos.max() >= self.speeds.size - 1 or pos.min() < 0:
            return expm_batch(path_error_matrices(self.vehicle, v, self.dt))[:, :n_rows]
        i = pos.astype(np.int64)
        lo = table[i]
        return lo + (table[i + 1] - lo) * (pos - i)[:, None, None]

    def __call__(self, v: np.ndarray) -> np.ndarray:
        """``expm(M dt)`` at speeds ``v`` (shape (K,), [m/s]), shape (K, 7, 7): the top-left 5 x 5
        block is the state transition, column ``U_COL`` the steer-rate input, column ``W_COL``
        the course-rate feed-forward."""
        return self._interp(v, self.table, 7)

    def rows(self, v: np.ndarray) -> np.ndarray:
        """The state rows ``self(v)[:, :NX]`` only (what the QP uses), shape (K, NX, 7)."""
        return self._interp(v, self._rows, NX)


@dataclass(frozen=True)
class BicycleState:
    """State of the single-track model; also the state the tracker reads."""

    X: float = 0.0
    """Global x position of the CG [m]."""
    Y: float = 0.0
    """Global y position of the CG [m]."""
    yaw: float = 0.0
    """Heading psi, from the global x axis, counter-clockwise [rad]."""
    v_x: float = 0.0
    """Body-frame longitudinal velocity [m/s]."""
    v_y: float = 0.0
    """Body-frame lateral velocity (left positive) [m/s]."""
    r: float = 0.0
    """Yaw rate [rad/s]."""
    steer: float = 0.0
    """Actual front road-wheel angle [rad]."""

    def as_array(self) -> np.ndarray:
        """``[X, Y, yaw, v_x, v_y, r, steer]`` in SI units."""
        return np.array([self.X, self.Y, self.yaw, self.v_x, self.v_y, self.r, self.steer])

    @classmethod
    def from_array(cls, x: np.ndarray) -> BicycleState:
        """Inverse of :meth:`as_array`."""
        return cls(*(float(v) for v in x))


@dataclass(frozen=True)
class BicycleParams:
    """Simulation options of :class:`BicycleSim`."""

    mu: float | None = None
    """Road friction coefficient; ``None`` = unsaturated linear tyres, otherwise each axle force
    is clipped to ``mu F_z`` (static axle loads) [-]."""
    rolling_coefficient: float = 0.012
    """Rolling-resistance coefficient, force = c m g opposing motion [-]."""
    drag: bool = True
    """Apply aerodynamic drag ``0.5 rho CdA v_x^2`` from the vehicle parameters."""
    steer_time_constant: float = 0.0
    """First-order lag of the steering servo; 0 = the road wheel follows the command [s]."""
    substep: float = 0.002
    """RK4 integration step [s]."""
    v_slip_floor: float = 1.0
    """Speed floor in the slip-angle denominators [m/s]."""


class BicycleSim:
    """Nonlinear-kinematics dynamic single-track model driven by steer and wheel torque.

    The body-frame equations are
    ``m (dv_x/dt - v_y r) = F_x - F_yf sin(delta) - F_res``,
    ``m (dv_y/dt + v_x r) = F_yf cos(delta) + F_yr``,
    ``I_z dr/dt = a F_yf cos(delta) - b F_yr``; the pose integrates the velocities rotated into the
    global frame. ``F_x = T / R`` (total wheel torque over the loaded radius); a braking torque
    never drives the car backwards (``v_x`` is held at 0).

    Args:
        vehicle: Vehicle parameters.
        params: Simulation options.
    """

    def __init__(self, vehicle: VehicleParams, params: BicycleParams | None = None):
        self.vehicle = vehicle
        self.params = params or BicycleParams()
        if self.params.substep <= 0 or self.params.steer_time_constant < 0:
            raise ValueError("BicycleParams.substep must be > 0 and steer_time_constant >= 0")

    def resistance(self, v_x: float) -> float:
        """Rolling resistance plus aerodynamic drag opposing forward motion [N]."""
        veh, p = self.vehicle, self.params
        f = p.rolling_coefficient * veh.mass * G * math.tanh(v_x / 0.1)
        if p.drag:
            f += 0.5 * veh.air_density * veh.drag_area * v_x * abs(v_x)
        return f

    def derivatives(self, x: np.ndarray, steer_cmd: float, wheel_torque: float) -> np.ndarray:
        """Time derivative of ``[X, Y, yaw, v_x, v_y, r, steer]`` (SI units per second)."""
        veh, p = self.vehicle, self.params
        _, _, psi, vx, vy, r, delta = x
        vs = max(vx, p.v_slip_floor)
        alpha_f = delta - math.atan((vy + veh.a * r) / vs)
        alpha_r = -math.atan((vy - veh.b * r) / vs)
        fyf = veh.cornering_stiffness_front * alpha_f
        fyr = veh.cornering_stiffness_rear * alpha_r
        if p.mu is not None:
            fzf, fzr = veh.static_axle_loads
            fyf = min(max(fyf, -p.mu * fzf), p.mu * fzf)
            fyr = min(max(fyr, -p.mu * fzr), p.mu * fzr)
        fx = wheel_torque / veh.wheel_radius
        c, s = math.cos(psi), math.sin(psi)
        dvx = (fx - fyf * math.sin(delta) - self.resistance(vx)) / veh.mass + vy * r
        if vx <= 0.0 and dvx < 0.0:
            dvx = 0.0  # brakes and resistance stop the car; they do not reverse it
        dvy = (fyf * math.cos(delta) + fyr) / veh.mass - vx * r
        dr = (veh.a * fyf * math.cos(delta) - veh.b * fyr) / veh.yaw_inertia
        ddelta = 0.0 if p.steer_time_constant == 0 else (steer_cmd - delta) / p.steer_time_constant
        return np.array([vx * c - vy * s, vx * s + vy * c, r, dvx, dvy, dr, ddelta])

    def step(
        self, state: BicycleState, *, steer_cmd: float, wheel_torque: float, dt: float
    ) -> BicycleState:
        """Advance by ``dt`` [s] holding the commands (zero-order hold).

        Args:
            state: Current state.
            steer_cmd: Road-wheel steer command [rad], clipped to ``vehicle.max_steer``.
            wheel_torque: Total wheel torque [N m], positive drive, negative brake.
            dt: Duration [s].
        """
        cmd = float(np.clip(steer_cmd, -self.vehicle.max_steer, self.vehicle.max_steer))
        x = state.as_array()
        if self.params.steer_time_constant == 0:
            x[6] = cmd
        n = max(1, math.ceil(dt / self.params.substep - 1e-9))
        h = dt / n
        for _ in range(n):
            k1 = self.derivatives(x, cmd, wheel_torque)
            k2 = self.derivatives(x + 0.5 * h * k1, cmd, wheel_torque)
            k3 = self.derivatives(x + 0.5 * h * k2, cmd, wheel_torque)
            k4 = self.derivatives(x + h * k3, cmd, wheel_torque)
            x = x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
            x[3] = max(x[3], 0.0)
        return BicycleState.from_array(x)


def simulate_bicycle(
    vehicle: VehicleParams,
    x0: BicycleState,
    controller: Callable[[float, BicycleState], tuple[float, float]],
    *,
    t_end: float,
    dt: float,
    params: BicycleParams | None = None,
) -> tuple[np.ndarray, list[BicycleState]]:
    """Closed-loop simulation with a sampled controller.

    Args:
        vehicle: Vehicle parameters.
        x0: Initial state.
        controller: ``(t, state) -> (steer_cmd [rad], wheel_torque [N m])``, called every ``dt``.
        t_end: Final time [s].
        dt: Controller period [s].
        params: Simulation options.

    Returns:
        The sample times ``t`` [s] of shape ``(n + 1,)`` and the states at those times.
    """
    sim = BicycleSim(vehicle, params)
    n = round(t_end / dt)
    if n < 1 or not math.isclose(n * dt, t_end, rel_tol=1e-9, abs_tol=1e-12):
        raise ValueError(f"t_end ({t_end}) must be a positive integer multiple of dt ({dt})")
    states = [x0]
    for k in range(n):
        steer, torque = controller(k * dt, states[-1])
        states.append(sim.step(states[-1], steer_cmd=steer, wheel_torque=torque, dt=dt))
    return np.arange(n + 1) * dt, states

