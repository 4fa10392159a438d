"""The stable-handling envelope (method.md section 1; Beal & Gerdes) and its gauge rho.

The envelope is the parallelogram ``{|r| <= r_max, |v_y - b r| <= v_x tan(alpha_sat_r)}`` in the
(r, v_y) plane. ``rho = max(|r| / r_max, |v_y - b r| / (v_x tan(alpha_sat_r)))`` is < 1 inside,
1 on the boundary and > 1 outside; it is NaN (not evaluated) for ``v_x < v_min``.

Pure numpy; it reads the same :class:`~pfr_mujoco.vehicle.VehicleParams` as the MuJoCo plant.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .vehicle import G, ParameterError, VehicleParams, validate_mu


@dataclass(frozen=True)
class Envelope:
    """Stability envelope of one vehicle on one road friction."""

    mu: float
    """Road friction coefficient [-]."""
    mass: float
    """Vehicle mass [kg]."""
    a: float
    """CG to front axle [m]."""
    b: float
    """CG to rear axle [m]."""
    fz_front: float
    """Static front axle load [N]."""
    fz_rear: float
    """Static rear axle load [N]."""
    c_alpha_front: float
    """Front axle cornering stiffness [N/rad]."""
    c_alpha_rear: float
    """Rear axle cornering stiffness [N/rad]."""
    eta_front: float = 1.0
    """Front derating for longitudinal force, sqrt(mu^2 Fz^2 - Fx^2)/(mu Fz) [-]."""
    eta_rear: float = 1.0
    """Rear derating [-]."""
    v_min: float = 1.0
    """Speed below which rho is not evaluated [m/s]."""

    @classmethod
    def from_vehicle(
        cls,
        params: VehicleParams,
        *,
        mu: float,
        eta_front: float = 1.0,
        eta_rear: float = 1.0,
        v_min: float = 1.0,
    ) -> Envelope:
        """Envelope of ``params`` on friction ``mu`` (static axle loads)."""
        validate_mu(mu)
        for name, eta in (("eta_front", eta_front), ("eta_rear", eta_rear)):
            if not (0.0 < eta <= 1.0):
                raise ParameterError(f"envelope.{name} must be in (0, 1], got {eta!r}")
        if not (math.isfinite(v_min) and v_min > 0):
            raise ParameterError(f"envelope.v_min must be > 0, got {v_min!r}")
        fzf, fzr = params.static_axle_loads
        return cls(
            mu=float(mu),
            mass=params.mass,
            a=params.a,
            b=params.b,
            fz_front=fzf,
            fz_rear=fzr,
            c_alpha_front=params.cornering_stiffness_front,
            c_alpha_rear=params.cornering_stiffness_rear,
            eta_front=eta_front,
            eta_rear=eta_rear,
            v_min=v_min,
        )

    @property
    def wheelbase(self) -> float:
        return self.a + self.b

    @property
    def alpha_sat_front(self) -> float:
        """Front saturation slip angle atan(3 eta mu Fz / C) [rad] (eq 11)."""
        return math.atan(3 * self.eta_front * self.mu * self.fz_front / self.c_alpha_front)

    @property
    def alpha_sat_rear(self) -> float:
        """Rear saturation slip angle [rad] (eq 11)."""
        return math.atan(3 * self.eta_rear * self.mu * self.fz_rear / self.c_alpha_rear)

    def r_max(self, v_x):
        """Yaw-rate bound from steady-state axle forces [rad/s] (eq 13); inf below v_min."""
        v_x = np.asarray(v_x, dtype=float)
        vx = np.where(v_x >= self.v_min, v_x, np.nan)
        fyf = self.eta_front * self.mu * self.fz_front
        fyr = self.eta_rear * self.mu * self.fz_rear
        with np.errstate(invalid="ignore", divide="ignore"):
            rf = fyf * self.wheelbase / (self.mass * self.b * vx)
            rr = fyr * self.wheelbase / (self.mass * self.a * vx)
        return np.minimum(rf, rr)

    def vy_half_width(self, v_x):
        """Half-width of the rear-saturation band v_x tan(alpha_sat_r) [m/s] (eq 12)."""
        v_x = np.asarray(v_x, dtype=float)
        return np.where(v_x >= self.v_min, v_x, np.nan) * math.tan(self.alpha_sat_rear)

    def beta_max(self, v_x, r=0.0):
        """Sideslip bound at yaw rate r: atan((b r + v_x tan(alpha_sat_r)) / v_x) [rad]."""
        v_x = np.asarray(v_x, dtype=float)
        vx = np.where(v_x >= self.v_min, v_x, np.nan)
        return np.arctan((self.b * np.abs(r) + self.vy_half_width(v_x)) / vx)

    def scalar(self, v_x: float, v_y: float, r: float) -> tuple[float, float, float]:
        """(rho, r_max, beta_max at r = 0) for one state, in plain floats (the loop's sampler);
        NaN below v_min. Same formulas as :meth:`rho`, :meth:`r_max`, :meth:`beta_max`."""
        if not v_x >= self.v_min:
            return math.nan, math.nan, math.nan
        fyf = self.eta_front * self.mu * self.fz_front
        fyr = self.eta_rear * self.mu * self.fz_rear
        L = self.wheelbase
        r_max = min(fyf * L / (self.mass * self.b * v_x), fyr * L / (self.mass * self.a * v_x))
        half = v_x * math.tan(self.alpha_sat_rear)
        rho = max(abs(r) / r_max, abs(v_y - self.b * r) / half)
        return rho, r_max, math.atan(half / v_x)

    def rho(self, v_x, v_y, r):
        """Envelope gauge rho = d/d0 (eqs 14-15), vectorised; NaN where v_x < v_min."""
        v_x, v_y, r = np.broadcast_arrays(
            np.asarray(v_x, dtype=float), np.asarray(v_y, dtype=float), np.asarray(r, dtype=float)
        )
        with np.errstate(invalid="ignore", divide="ignore"):
            g_r = np.abs(r) / self.r_max(v_x)
            g_v = np.abs(v_y - self.b * r) / self.vy_half_width(v_x)
            out = np.maximum(g_r, g_v)
        out = np.where(v_x >= self.v_min, out, np.nan)
        return out if out.ndim else float(out)

    def polygon(self, v_x: float) -> np.ndarray:
        """Envelope corners in the (r, v_y) plane at speed v_x, closed (5 x 2) [rad/s, m/s]."""
        if not v_x >= self.v_min:
            raise ValueError(f"v_x = {v_x!r} is below v_min = {self.v_min}: no envelope")
        rm = float(self.r_max(v_x))
        c = float(self.vy_half_width(v_x))
        b = self.b
        pts = [(rm, b * rm + c), (rm, b * rm - c), (-rm, -b * rm - c), (-rm, -b * rm + c)]
        pts.append(pts[0])
        return np.array(pts)

    def yaw_rate_limit_g(self, v_x):
        """r_max expressed as the lateral acceleration v_x r_max [g] (1 = mu g with eta 1)."""
        return np.asarray(v_x, dtype=float) * self.r_max(v_x) / G
