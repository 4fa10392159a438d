"""Obstacle/field penalties for the path-generation MPC (method.md sections 2-5, 7).

A penalty is a stage cost ``U(k)`` built symbolically (CasADi SX or MX) from one stage's predicted AV
state, its acceleration and the predicted obstacle states at that stage. The MPC multiplies it by
its field weight ``c4`` and sums it over the horizon. The same planner machinery thus serves
PFR-BPPS (:class:`PFRPenalty`), the PF-MP baseline (:class:`GaussianPenalty`) and the field-free
MB-MP baseline (:class:`NoPenalty`). PF-MP adds lane ridges (:class:`LaneLinePenalty`, summed with
:class:`SumPenalty`); MB-MP's moment-based collision chance constraint (:func:`cantelli_clearance`)
lives here too, as a function the MPC uses for its distance rows.

Every obstacle term is multiplied by the obstacle's ``active`` flag (0 before detection), so an
inactive obstacle contributes exactly zero, value and derivatives.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import casadi as ca

from ..envelope import Envelope
from ..vehicle import ParameterError, VehicleParams

# Index of each entry of the MPC state x = [X, Y, Xdot, Ydot, ax_prev, ay_prev].
IX, IY, IVX, IVY, IAX, IAY = range(6)


@dataclass(frozen=True)
class ObstacleStage:
    """Symbolic predicted state of one obstacle at one stage (global frame)."""

    p: Any
    """Position (X, Y), 2 x 1 symbol [m]."""
    v: Any
    """Velocity (Xdot, Ydot), 2 x 1 symbol [m/s]."""
    yaw: Any
    """Heading, scalar symbol [rad]."""
    active: Any
    """1 once detected, 0 before (a parameter, constant over the horizon) [-]."""


@runtime_checkable
class StagePenalty(Protocol):
    """A stage cost of the predicted AV and obstacle states.

    Attributes:
        n_params: number of extra per-solve parameters ``theta`` (held over the horizon).
    """

    n_params: int

    def build(self, xk: Any, uk: Any, obs_k: list[ObstacleStage], theta: Any) -> Any:
        """Symbolic stage cost, called once per predicted stage j = 1..p when the NLP is built.

        Args:
            xk: AV state at stage j, 6 x 1 ``[X, Y, Xdot, Ydot, ax_prev, ay_prev]``
                [m, m, m/s, m/s, m/s^2, m/s^2].
            uk: global acceleration (a_x, a_y) over the interval that ends at stage j, i.e. the
                carried ``xk[4:6]``, so the cost stays inside stage j (fatrop) [m/s^2].
            obs_k: predicted obstacles at stage j (time j T), one per obstacle slot.
            theta: extra per-solve parameters, ``n_params`` x 1, the same at every stage.

        Returns:
            Scalar cost [-] of the same symbol type (SX or MX) as ``xk``; every obstacle term
            must be multiplied by its ``active`` flag so that it vanishes before detection.
        """
        ...


class NoPenalty:
    """No field at all (the MB-MP baseline relies on constraints alone)."""

    n_params = 0

    def build(self, xk, uk, obs_k, theta):
        """Zero stage cost (of the symbol type of ``xk``)."""
        return 0.0 * xk[0]


@dataclass(frozen=True)
class GaussianPenalty:
    """Super-Gaussian potential around each predicted obstacle (PF-MP, Rasekhipour et al. 2017).

    ``U = A exp(-(dx/sigma_x)^(2 beta) - (dy/sigma_y)^(2 beta))`` with (dx, dy) the AV position
    relative to the obstacle in the obstacle's heading frame; a box-like plateau for beta > 1.
    """

    amplitude: float = 1.0
    """Peak value A [-]."""
    sigma_x: float = 6.0
    """Longitudinal half-size (along the obstacle heading) [m]."""
    sigma_y: float = 2.0
    """Lateral half-size [m]."""
    beta: int = 2
    """Shape exponent (integer >= 1; 1 is an ordinary Gaussian) [-]."""
    n_params: int = 0

    def __post_init__(self):
        for name in ("amplitude", "sigma_x", "sigma_y"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ParameterError(f"GaussianPenalty.{name} must be finite and > 0, "
                                     f"got {value!r}")
        if not (isinstance(self.beta, int) and self.beta >= 1):
            raise ParameterError(f"GaussianPenalty.beta must be an integer >= 1, got {self.beta!r}")

    def build(self, xk, uk, obs_k, theta):
        """Sum of active obstacles' super-Gaussians at the AV position."""
        total = 0.0 * xk[0]
        for ob in obs_k:
            dX = xk[IX] - ob.p[0]
            dY = xk[IY] - ob.p[1]
            c, s = ca.cos(ob.yaw), ca.sin(ob.yaw)
            dx = (c * dX + s * dY) / self.sigma_x
            dy = (-s * dX + c * dY) / self.sigma_y
            e = (dx * dx) ** self.beta + (dy * dy) ** self.beta
            total += ob.active * self.amplitude * ca.exp(-e)
        return total


def stability_states_sx(xk, uk, vehicle: VehicleParams, *, v_guard: float = 1.0):
    """Predicted (v_x, v_y, r) of the AV from the point-mass plan (method.md section 5).

    Yaw rate is the course rate ``r = (Xdot a_y - Ydot a_x) / |v|^2``; lateral speed from the
    steady-state single-track model ``v_y = (b - m a |v|^2 / (L C_ar)) r``; ``v_x = |v|``.

    Args:
        xk: 6 x 1 state; only Xdot, Ydot are read [m/s].
        uk: 2 x 1 global acceleration [m/s^2].
        vehicle: the AV parameters.
        v_guard: smooth floor of the speed in the divisions, ``|v|^2 + v_guard^2`` [m/s].

    Returns:
        (v_x, v_y, r) as scalar symbols [m/s, m/s, rad/s].
    """
    vX, vY = xk[IVX], xk[IVY]
    v2 = vX * vX + vY * vY + v_guard * v_guard
    r = (vX * uk[1] - vY * uk[0]) / v2
    L = vehicle.wheelbase
    v_y = (vehicle.b - vehicle.mass * vehicle.a * v2 / (L * vehicle.cornering_stiffness_rear)) * r
    return ca.sqrt(v2), v_y, r


class PFRPenalty:
    """PFR-BPPS fused field ``U = fused(U_v, U_s, c0)`` (method.md eqs 6-20, 30).

    ``theta = [c0]``: the fusion weight, computed once per planning step by the fuzzy module.
    ``U_v`` sums over the active obstacles; the whole field is gated by "any obstacle active", so
    before detection it vanishes exactly (the planner then only tracks its references).
    """

    n_params = 1

    def __init__(self, field_params=None, *, envelope: Envelope, vehicle: VehicleParams,
                 v_guard: float = 1.0):
        """Build the penalty.

        Args:
            field_params: a ``pfr_mujoco.planning.fields.FieldParams``; its defaults when None.
            envelope: the stability envelope (same vehicle and mu as the plant).
            vehicle: the AV parameters (for the steady-state v_y prediction).
            v_guard: speed floor of the course-rate division [m/s].
        """
        from . import fields  # lazily: the other penalties do not need the field module

        self._fields = fields
        self.field_params = fields.FieldParams() if field_params is None else field_params
        self.field_params.validate()
        if not (math.isfinite(v_guard) and v_guard > 0):
            raise ParameterError(f"PFRPenalty.v_guard must be finite and > 0, got {v_guard!r}")
        self.envelope = envelope
        self.vehicle = vehicle
        self.v_guard = float(v_guard)

    def build(self, xk, uk, obs_k, theta):
        """Fused field at one stage."""
        f, fp = self._fields, self.field_params
        p = ca.vertcat(xk[IX], xk[IY])
        v = ca.vertcat(xk[IVX], xk[IVY])
        u_v = 0.0 * xk[0]
        none_active = 1.0
        for ob in obs_k:
            u_v += ob.active * f.velocity_field_sx(p, v, ob.p, ob.v, fp)
            none_active *= 1.0 - ob.active
        v_x, v_y, r = stability_states_sx(xk, uk, self.vehicle, v_guard=self.v_guard)
        rho = f.rho_sx(v_x, v_y, r, self.envelope, fp)
        u_s = f.stability_field_sx(rho, fp)
        return (1.0 - none_active) * f.fused_field_sx(u_v, u_s, theta[0], fp)


@dataclass(frozen=True)
class LaneLinePenalty:
    """Gaussian ridges on the lane markings (the lane term of PF-MP, Rasekhipour et al. 2017).

    ``U = A sum_l exp(-(Y - Y_l)^2 / (2 sigma^2))``: crossing a marking costs a little, so the
    planner prefers lane centres. Independent of the obstacles (it also acts before detection;
    at the lane centre it is ``A exp(-(w/2)^2 / (2 sigma^2))``, 2e-3 A for w = 3.5 m, sigma 0.5 m).
    """

    amplitude: float = 0.4
    """Peak value A on a marking [-]."""
    sigma: float = 0.5
    """Half-width of the ridge [m]."""
    lines: tuple[float, ...] = (1.75,)
    """Lateral positions of the markings between lanes [m] (the scenarios' two 3.5 m lanes)."""
    n_params: int = 0

    def __post_init__(self):
        for name in ("amplitude", "sigma"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ParameterError(f"LaneLinePenalty.{name} must be finite and > 0, "
                                     f"got {value!r}")
        if not all(math.isfinite(y) for y in self.lines):
            raise ParameterError(f"LaneLinePenalty.lines must be finite, got {self.lines!r}")

    def build(self, xk, uk, obs_k, theta):
        """Sum of the ridges at the AV's lateral position."""
        total = 0.0 * xk[0]
        for y_l in self.lines:
            total += self.amplitude * ca.exp(-0.5 * ((xk[IY] - y_l) / self.sigma) ** 2)
        return total


@dataclass(frozen=True)
class SumPenalty:
    """The sum of parameter-free penalties (PF-MP: obstacle super-Gaussians + lane ridges)."""

    terms: tuple
    """The penalties to add; each must have ``n_params == 0``."""
    n_params: int = 0

    def __post_init__(self):
        if any(int(t.n_params) != 0 for t in self.terms):
            raise ParameterError("SumPenalty: every term must take no per-solve parameters")

    def build(self, xk, uk, obs_k, theta):
        """Sum of the terms' stage costs."""
        total = 0.0 * xk[0]
        for t in self.terms:
            total += t.build(xk, uk, obs_k, theta)
        return total


# ---- MB-MP: moment-based (Cantelli) collision chance constraint -----------------------------
def cantelli_kappa(risk: float) -> float:
    """Cantelli factor ``sqrt((1 - Delta) / Delta)`` of a risk level Delta in (0, 1) [-]."""
    if not 0.0 < risk < 1.0:
        raise ParameterError(f"risk level must be in (0, 1), got {risk!r}")
    return math.sqrt((1.0 - risk) / risk)


def distance_moments(dX, dY, yaw, var, *, keepout=None, safe_distance: float = 2.0, xp=ca):
    """First two moments of the collision function ``g`` for an uncertain obstacle position.

    The obstacle position is Gaussian about its prediction with covariance
    ``R(yaw) diag(var_long, var_lat) R(yaw)^T`` (along and across its heading); the AV position is
    the (deterministic) plan. In the obstacle frame ``d = R^T (p - mean)``. With the circle of
    radius R, ``g = |p - p_o|^2 - R^2``: ``E[g] = |d|^2 + tr S - R^2``,
    ``Var[g] = 4 d^T S d + 2 tr S^2`` with ``S = diag(var_long, var_lat)``. With the elliptical
    keep-out (semi-axes a, b in the obstacle frame), ``g = |d~|^2 - 1`` with
    ``d~ = diag(1/a, 1/b) d`` and ``S = diag(var_long/a^2, var_lat/b^2)``, the same formulas with
    R = 1 (Gaussian fourth moments; the odd cross moments vanish).

    Args:
        dX, dY: AV position minus the mean obstacle position (global frame) [m].
        yaw: obstacle heading [rad].
        var: (var_long, var_lat) obstacle position variances along and across its heading [m^2].
        keepout: (a, b) semi-axes [m], or None for the circle.
        safe_distance: R of the circle [m].
        xp: ``casadi`` (symbols) or ``numpy`` (arrays).

    Returns:
        (E[g], Var[g]) [m^2 and m^4 for the circle; - for the keep-out].
    """
    var_long, var_lat = var
    c, s = xp.cos(yaw), xp.sin(yaw)
    dx, dy = c * dX + s * dY, -s * dX + c * dY
    if keepout is None:
        r2 = safe_distance**2
    else:
        a_k, b_k = keepout
        dx, dy, r2 = dx / a_k, dy / b_k, 1.0
        var_long, var_lat = var_long / a_k**2, var_lat / b_k**2
    mean = dx * dx + dy * dy + var_long + var_lat - r2
    var_g = 4.0 * (var_long * dx * dx + var_lat * dy * dy) + 2.0 * (var_long**2 + var_lat**2)
    return mean, var_g


def cantelli_clearance(dX, dY, yaw, var, *, risk: float, keepout=None,
                       safe_distance: float = 2.0, xp=ca):
    """Margin of the Cantelli chance constraint, >= 0 where ``P(g <= 0) <= risk`` is guaranteed.

    Cantelli's inequality ``P(g <= E[g] - t) <= Var / (Var + t^2)`` with ``t = E[g]`` gives
    ``P(collision) <= risk`` whenever ``E[g] >= kappa sqrt(Var[g])``, ``kappa`` from
    :func:`cantelli_kappa`; a smaller risk level needs a larger mean margin (a smaller feasible
    set). The margin ``E[g] - kappa sqrt(Var[g])`` is scaled to metres at first order (by
    ``1/(2R)`` for the circle, ``b/2`` for the keep-out: ``|d~|^2 - 1 ~ 2 (|d~| - 1)``), so the
    MPC's distance slack and its weights keep their meaning.

    Args:
        dX, dY, yaw, var, keepout, safe_distance, xp: as in :func:`distance_moments`.
        risk: risk level Delta in (0, 1) [-].

    Returns:
        The margin [m]; the constraint is ``margin >= 0``.
    """
    kappa = cantelli_kappa(risk)
    mean, var_g = distance_moments(dX, dY, yaw, var, keepout=keepout,
                                   safe_distance=safe_distance, xp=xp)
    scale = 0.5 / safe_distance if keepout is None else 0.5 * keepout[1]
    return scale * (mean - kappa * xp.sqrt(var_g + 1e-12))
