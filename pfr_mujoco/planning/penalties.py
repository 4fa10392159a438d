"""Obstacle/field penalties for the path-generation MPC (method.md sections 2-5, 7).

A penalty is a stage cost ``U(k)`` built symbolically (CasADi SX or MX) from one stage's predicted AV
state, its acceleration and the predicted obstacle states at that stage. The MPC multiplies it by
its field weight ``c4`` and sums it over the horizon. The same planner machinery thus serves
PFR-BPPS (:class:`PFRPenalty`), the PF-MP baseline (:class:`GaussianPenalty`) and the field-free
MB-MP baseline (:class:`NoPenalty`).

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
