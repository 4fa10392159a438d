"""The paper's baselines as planning modules (method.md section 7): PF-MP and MB-MP.

Both share everything with PFR-BPPS but the obstacle model: the same path-generation MPC
(:class:`~.mpc.PathPlanner` with the default :class:`~.mpc.PlannerParams`: horizon, weights, friction
circle, road edges), the same footprint keep-out (:func:`~.pfr.footprint_keepout`), the same tracker
and plant (the closed loop is planner-agnostic), and one parameter set for every scenario.

- **PF-MP** (Rasekhipour et al., IEEE T-ITS 2017): a position-only potential, a super-Gaussian
  around each predicted obstacle box plus Gaussian ridges on the lane markings, added to the cost
  with the same weight ``c4`` as the PFR fused field; the distance constraint is the deterministic
  keep-out. No velocity field, no stability field.
- **MB-MP** (moment-based chance-constrained MPC, after Wang, Jasour and Williams): no field at all;
  the distance constraint is Cantelli's bound on the first two moments of the keep-out function
  for an obstacle position whose covariance grows over the horizon
  (``PlannerParams.distance_model = "chance"``).

The baselines do not use U_v or U_s. Their :meth:`readout` still evaluates both (and t_c) at the
current state with the same numpy field functions as PFR-BPPS, purely as *diagnostics*, so that the
comparison's U_v/U_s-over-time plots and the verdicts' field peaks exist for every planner; c0 is
NaN (there is no fusion).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from ..envelope import Envelope
from ..vehicle import ParameterError, VehicleParams
from . import fields
from .mpc import ObstacleState, PathPlanner, Plan, PlannerParams
from .penalties import GaussianPenalty, LaneLinePenalty, NoPenalty, StagePenalty, SumPenalty
from .pfr import EgoGlobal, FieldReadout, footprint_keepout


@dataclass(frozen=True)
class PFMPParams:
    """The PF-MP potential (one set for every scenario)."""

    amplitude: float = 4.0
    """Peak of each obstacle's super-Gaussian [-]. Chosen equal to the scale the PFR fused field
    reaches with the default FieldParams: the head-on peak of U_v, 0.5 c2 / c1^2 = 4.0 (and
    U_s(rho = 1) = 4.34), so that with the shared weight c4 = 1 the obstacle term weighs in the
    cost like PFR-BPPS' field does. Check (one solve each, AV 20 m/s, oncoming obstacle 22.5 m
    ahead at -5 m/s): the field term summed over the optimal plan is 7.7 for PF-MP and 8.2 for
    PFR-BPPS. Not tuned on any test."""
    beta: int = 2
    """Super-Gaussian exponent: ``exp(-(dx/sx)^(2 beta) - (dy/sy)^(2 beta))``, a box-like plateau
    (Rasekhipour et al. use a box-shaped obstacle potential) [-]."""
    size_scale: float = 1.0
    """The super-Gaussian's half-sizes (sx, sy) are this times the keep-out semi-axes (6.8 m and
    2.6 m for two sedans): the potential is e^-1 of its peak on the keep-out ellipse's axes and
    covers the Minkowski box where the bodies would touch [-]."""
    lane_amplitude: float = 0.4
    """Peak of the lane-marking ridges, a tenth of the obstacle peak (the PF-MP ordering: an
    obstacle costs far more than a lane change) [-]."""
    lane_sigma: float = 0.5
    """Half-width of a lane-marking ridge [m]."""
    lane_lines: tuple[float, ...] = (1.75,)
    """Lateral positions of the markings between lanes [m] (the scenarios' road: two 3.5 m lanes,
    ego lane centred on Y = 0). Road edges are the MPC's shared hard constraints."""

    def validate(self) -> None:
        """Raise :class:`~pfr_mujoco.vehicle.ParameterError` naming the first bad field."""
        for name in ("amplitude", "size_scale", "lane_amplitude", "lane_sigma"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ParameterError(f"pf_mp.{name} must be finite and > 0, got {v!r}")
        if not (isinstance(self.beta, int) and self.beta >= 1):
            raise ParameterError(f"pf_mp.beta must be an integer >= 1, got {self.beta!r}")

    def penalty(self, keepout: tuple[float, float]) -> StagePenalty:
        """The MPC stage penalty: obstacle super-Gaussians + lane ridges."""
        obstacle = GaussianPenalty(amplitude=self.amplitude, sigma_x=self.size_scale * keepout[0],
                                   sigma_y=self.size_scale * keepout[1], beta=self.beta)
        lanes = LaneLinePenalty(amplitude=self.lane_amplitude, sigma=self.lane_sigma,
                                lines=tuple(self.lane_lines))
        return SumPenalty((obstacle, lanes))


MB_MP_RISK_LEVEL = 0.05
"""Delta of MB-MP: at most 5 % collision probability per stage, the usual level of the
chance-constrained planning literature; Cantelli factor sqrt(19) = 4.36 [-]."""
MB_MP_SIGMA0 = (0.2, 0.2)
"""Obstacle position standard deviations at the planning instant, along and across its heading: a
perception error of the order of an automotive radar/lidar fusion (the testbed's perception itself
is exact) [m]."""
MB_MP_SIGMA_RATE = (0.5, 0.1)
"""Obstacle velocity standard deviations along and across its heading: the speed of a car is far
less predictable than its lateral motion while it keeps its lane, so the position standard
deviations grow to 1.02 m and 0.28 m at the end of the 2 s horizon [m/s]."""


def mb_mp_params(keepout: tuple[float, float], **changes) -> PlannerParams:
    """The MB-MP planner parameters: the shared defaults with the Cantelli chance constraint."""
    base = PlannerParams(keepout=keepout, distance_model="chance", risk_level=MB_MP_RISK_LEVEL,
                         obstacle_sigma0=MB_MP_SIGMA0, obstacle_sigma_rate=MB_MP_SIGMA_RATE)
    return dataclasses.replace(base, **changes)


class _Baseline:
    """Shared construction, reset, diagnostic readout and planning step of the baselines."""

    name = "baseline"

    def __init__(self, *, vehicle: VehicleParams, mu: float, envelope: Envelope,
                 obstacle_size: tuple[float, float], planner_params: PlannerParams,
                 penalty: StagePenalty, field_params: fields.FieldParams | None):
        self.keepout = footprint_keepout(vehicle, obstacle_size)
        # Diagnostics only: the same field parameters as PFR-BPPS' defaults.
        self.field_params = (fields.FieldParams(safe_distance=self.keepout[1])
                             if field_params is None else field_params)
        self.field_params.validate()
        self.envelope = envelope
        self.mpc = PathPlanner(planner_params, vehicle=vehicle, mu=mu, penalty=penalty)

    def reset(self) -> None:
        """Forget the warm start."""
        self.mpc.reset()

    def readout(self, ego: EgoGlobal, obstacle: ObstacleState | None) -> FieldReadout:
        """U_v, U_s, t_c and rho at the current state, as diagnostics (the planner ignores them).

        The same numpy field functions as PFR-BPPS' readout; c0 is NaN (no fusion).
        """
        fp = self.field_params
        rho = float(self.envelope.rho(ego.vx, ego.vy, ego.r))
        u_s = float(fields.stability_field(rho, fp))
        if obstacle is None or not obstacle.active:
            return FieldReadout(u_v=0.0, u_s=u_s, c0=math.nan, t_c=fp.tc_max, rho=rho)
        p, v = np.array([ego.X, ego.Y]), np.array([ego.Xdot, ego.Ydot])
        po, vo = np.array([obstacle.X, obstacle.Y]), np.array([obstacle.vx, obstacle.vy])
        u_v = float(fields.velocity_field(p, v, po, vo, fp))
        t_c = float(fields.time_to_collision(p, v, po, vo, fp.tc_max))
        return FieldReadout(u_v=u_v, u_s=u_s, c0=math.nan, t_c=t_c, rho=rho)

    def plan(self, ego: EgoGlobal, obstacle: ObstacleState | None, *, v_ref: float, y_ref: float,
             road: tuple[float, float]) -> tuple[Plan, FieldReadout]:
        """Solve one planning step; the readout is diagnostic only."""
        info = self.readout(ego, obstacle)
        obstacles = [obstacle] if obstacle is not None else []
        plan = self.mpc.solve([ego.X, ego.Y, ego.Xdot, ego.Ydot], obstacles, y_ref=y_ref,
                              v_ref=v_ref, road=road)
        return plan, info


class PFMPPlanner(_Baseline):
    """PF-MP: the shared MPC with a position-only obstacle potential and lane ridges.

    Args:
        vehicle: the AV.
        mu: road friction [-].
        envelope: the stability envelope (diagnostic readout only).
        obstacle_size: (length, width) of the obstacle vehicle [m] (sets the keep-out).
        planner_params: MPC parameters; the shared defaults with the footprint keep-out when None.
        potential: the PF-MP potential; :class:`PFMPParams` defaults when None.
        field_params: field parameters of the diagnostic readout (PFR-BPPS' defaults when None).
    """

    name = "pf_mp"

    def __init__(self, *, vehicle: VehicleParams, mu: float, envelope: Envelope,
                 obstacle_size: tuple[float, float] = (4.8, 1.85),
                 planner_params: PlannerParams | None = None,
                 potential: PFMPParams | None = None,
                 field_params: fields.FieldParams | None = None):
        keepout = footprint_keepout(vehicle, obstacle_size)
        self.potential = PFMPParams() if potential is None else potential
        self.potential.validate()
        if planner_params is None:
            planner_params = PlannerParams(keepout=keepout)
        super().__init__(vehicle=vehicle, mu=mu, envelope=envelope, obstacle_size=obstacle_size,
                         planner_params=planner_params, penalty=self.potential.penalty(keepout),
                         field_params=field_params)


class MBMPPlanner(_Baseline):
    """MB-MP: the shared MPC without fields, with the Cantelli collision chance constraint.

    Args:
        vehicle: the AV.
        mu: road friction [-].
        envelope: the stability envelope (diagnostic readout only).
        obstacle_size: (length, width) of the obstacle vehicle [m] (sets the keep-out).
        planner_params: MPC parameters; :func:`mb_mp_params` of the footprint keep-out when None
            (it must have ``distance_model="chance"``).
        field_params: field parameters of the diagnostic readout (PFR-BPPS' defaults when None).
    """

    name = "mb_mp"

    def __init__(self, *, vehicle: VehicleParams, mu: float, envelope: Envelope,
                 obstacle_size: tuple[float, float] = (4.8, 1.85),
                 planner_params: PlannerParams | None = None,
                 field_params: fields.FieldParams | None = None):
        if planner_params is None:
            planner_params = mb_mp_params(footprint_keepout(vehicle, obstacle_size))
        if planner_params.distance_model != "chance":
            raise ParameterError("MB-MP needs planner.distance_model = 'chance', got "
                                 f"{planner_params.distance_model!r}")
        super().__init__(vehicle=vehicle, mu=mu, envelope=envelope, obstacle_size=obstacle_size,
                         planner_params=planner_params, penalty=NoPenalty(),
                         field_params=field_params)
