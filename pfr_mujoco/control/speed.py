"""Longitudinal loop: wheel torque from the planned speed profile (PI with feed-forward).

The desired acceleration is the reference acceleration plus a PI correction of the speed error;
the torque is ``T = R (m a_des + F_roll + F_drag)`` with a rolling-resistance and drag estimate,
saturated to the vehicle's drive and brake limits. The integrator is frozen while the output
saturates in the direction it would push (conditional integration) and is clamped, so it does not
wind up during a full-brake manoeuvre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from pfr_mujoco.vehicle import G, VehicleParams


@dataclass(frozen=True)
class SpeedParams:
    """Gains and the resistance model of the speed loop."""

    kp: float = 1.0
    """Proportional gain, acceleration per speed error [1/s]."""
    ki: float = 0.3
    """Integral gain [1/s^2]."""
    integral_limit: float = 2.0
    """Clamp of the integral term's acceleration contribution [m/s^2]."""
    rolling_coefficient: float = 0.012
    """Rolling-resistance estimate, force = c m g [-]."""
    drag: bool = True
    """Add the aerodynamic drag estimate 0.5 rho CdA v^2 from the vehicle parameters."""
    standstill_speed: float = 0.1
    """Below this speed with a non-positive reference the car is held by the brakes [m/s]."""
    standstill_torque: float = 2000.0
    """Brake torque that holds the car at a standstill [N m]."""

    def validate(self) -> None:
        """Raise ValueError naming the first bad field."""
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool):
                continue
            if not math.isfinite(value) or value < 0:
                raise ValueError(f"SpeedParams.{f.name} must be finite and >= 0, got {value!r}")


class SpeedController:
    """PI speed controller with acceleration and resistance feed-forward.

    Args:
        vehicle: Vehicle parameters (mass, wheel radius, drag, torque limits).
        params: Gains; validated.
    """

    def __init__(self, vehicle: VehicleParams, params: SpeedParams | None = None):
        self.vehicle = vehicle
        self.params = params or SpeedParams()
        self.params.validate()
        self.reset()

    def reset(self) -> None:
        """Zero the integrator."""
        self._integral = 0.0  # acceleration contribution of the integral term [m/s^2]

    @property
    def integral(self) -> float:
        """Current integral term [m/s^2]."""
        return self._integral

    def resistance(self, v_x: float) -> float:
        """Estimated rolling resistance plus drag at ``v_x`` [N] (0 at standstill)."""
        veh, p = self.vehicle, self.params
        f = p.rolling_coefficient * veh.mass * G if v_x > 0 else 0.0
        if p.drag:
            f += 0.5 * veh.air_density * veh.drag_area * v_x * abs(v_x)
        return f

    def step(self, v_x: float, v_ref: float, a_ref: float, dt: float) -> float:
        """One control period.

        Args:
            v_x: Measured longitudinal speed [m/s].
            v_ref: Reference speed [m/s].
            a_ref: Reference acceleration (feed-forward) [m/s^2].
            dt: Control period [s], > 0.

        Returns:
            Total wheel torque [N m]: positive drive, negative brake, within
            ``[-max_brake_torque, max_drive_torque]``; finite for finite inputs, 0 otherwise.
        """
        veh, p = self.vehicle, self.params
        if not all(math.isfinite(x) for x in (v_x, v_ref, a_ref, dt)) or dt <= 0:
            return 0.0
        if v_ref <= p.standstill_speed and a_ref <= 0 and v_x <= p.standstill_speed:
            self._integral = 0.0
            return -min(p.standstill_torque, veh.max_brake_torque)
        error = v_ref - v_x
        a_des = a_ref + p.kp * error + self._integral
        raw = veh.wheel_radius * (veh.mass * a_des + self.resistance(v_x))
        torque = min(max(raw, -veh.max_brake_torque), veh.max_drive_torque)
        # Integrate only when it does not push a saturated output further (anti-windup).
        if torque == raw or (raw > torque) != (error > 0):
            self._integral += p.ki * error * dt
            self._integral = min(max(self._integral, -p.integral_limit), p.integral_limit)
        return torque
