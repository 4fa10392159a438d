"""PFR-BPPS as a planning module: fields at the current state, fuzzy fusion weight c0, and the
path-generation MPC with the fused-field penalty.

A planning module turns (ego state, measured obstacle) into a :class:`~.mpc.Plan` plus the field
values at the current state for the trace. The closed loop owns the fallback ladder.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..envelope import Envelope
from ..vehicle import VehicleParams
from . import fields
from .fusion import FuzzyFusion
from .mpc import ObstacleState, PathPlanner, Plan, PlannerParams
from .penalties import PFRPenalty


@dataclass(frozen=True)
class EgoGlobal:
    """Ego state as the planner sees it (global frame) plus body-frame stability states."""

    X: float
    Y: float
    Xdot: float
    Ydot: float
    vx: float
    vy: float
    r: float


@dataclass(frozen=True)
class FieldReadout:
    """Field values at the current state (for the trace and the recording)."""

    u_v: float
    u_s: float
    c0: float
    t_c: float
    rho: float


def footprint_keepout(vehicle: VehicleParams, obstacle_size: tuple[float, float]) -> tuple[float, float]:
    """Semi-axes (along, across the obstacle heading) of the elliptical keep-out [m].

    [ours] The paper treats the cars as points with a 2 m safe distance; with 4.8 m x 1.85 m car
    bodies a 2 m centre distance still lets them overlap. The keep-out is the smallest ellipse of
    the Minkowski box's aspect that contains it: semi-axes sqrt(2) (L_ego + L_obs) / 2 and
    sqrt(2) (W_ego + W_obs) / 2 (6.8 m and 2.6 m for two sedans). Outside it the bodies cannot touch
    (at equal headings) and the centre distance exceeds the safe distance.
    """
    length, width = obstacle_size
    return (math.sqrt(2) * (vehicle.length + length) / 2, math.sqrt(2) * (vehicle.width + width) / 2)


class PFRPlanner:
    """PFR-BPPS: potential velocity field + potential stability field, fuzzy fusion, MPC."""

    name = "pfr"

    def __init__(self, *, vehicle: VehicleParams, mu: float, envelope: Envelope,
                 obstacle_size: tuple[float, float] = (4.8, 1.85),
                 planner_params: PlannerParams | None = None,
                 field_params: fields.FieldParams | None = None):
        keepout = footprint_keepout(vehicle, obstacle_size)
        if planner_params is None:
            planner_params = PlannerParams(keepout=keepout)
        if field_params is None:
            # The velocity obstacle uses the keep-out's lateral semi-axis as its radius.
            field_params = fields.FieldParams(safe_distance=keepout[1])
        self.field_params = field_params
        self.field_params.validate()
        self.envelope = envelope
        self.fusion = FuzzyFusion(self.field_params)
        penalty = PFRPenalty(self.field_params, envelope=envelope, vehicle=vehicle)
        self.mpc = PathPlanner(planner_params, vehicle=vehicle, mu=mu, penalty=penalty)

    def reset(self) -> None:
        self.mpc.reset()

    def readout(self, ego: EgoGlobal, obstacle: ObstacleState | None) -> FieldReadout:
        """U_v, U_s, c0, t_c and rho at the current state."""
        fp = self.field_params
        rho = float(self.envelope.rho(ego.vx, ego.vy, ego.r))
        u_s = float(fields.stability_field(rho, fp))
        if obstacle is None or not obstacle.active:
            return FieldReadout(u_v=0.0, u_s=u_s, c0=float("nan"), t_c=fp.tc_max, rho=rho)
        p = np.array([ego.X, ego.Y])
        v = np.array([ego.Xdot, ego.Ydot])
        po = np.array([obstacle.X, obstacle.Y])
        vo = np.array([obstacle.vx, obstacle.vy])
        u_v = float(fields.velocity_field(p, v, po, vo, fp))
        t_c = float(fields.time_to_collision(p, v, po, vo, fp.tc_max))
        c0 = float(self.fusion(t_c, u_s))
        return FieldReadout(u_v=u_v, u_s=u_s, c0=c0, t_c=t_c, rho=rho)

    def plan(self, ego: EgoGlobal, obstacle: ObstacleState | None, *, v_ref: float, y_ref: float,
             road: tuple[float, float]) -> tuple[Plan, FieldReadout]:
        """Solve one planning step."""
        info = self.readout(ego, obstacle)
        c0 = info.c0 if math.isfinite(info.c0) else 0.5
        obstacles = [obstacle] if obstacle is not None else []
        plan = self.mpc.solve([ego.X, ego.Y, ego.Xdot, ego.Ydot], obstacles, c0=c0, y_ref=y_ref,
                              v_ref=v_ref, road=road)
        return plan, info


PLANNERS = ("pfr", "pf_mp", "mb_mp")
"""Planner names: PFR-BPPS and the paper's two baselines (method.md section 7)."""


def make_planner(name: str, **kwargs):
    """Planning module by name: "pfr", "pf_mp" or "mb_mp" (keyword arguments of its class)."""
    if name == "pfr":
        return PFRPlanner(**kwargs)
    if name in ("pf_mp", "mb_mp"):
        from .baselines import MBMPPlanner, PFMPPlanner  # baselines import this module

        return (PFMPPlanner if name == "pf_mp" else MBMPPlanner)(**kwargs)
    raise ValueError(f"planner must be one of {', '.join(PLANNERS)}, got {name!r}")
