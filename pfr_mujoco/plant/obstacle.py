"""Scripted motion of the obstacle vehicle: constant speed along X (either direction), optionally
a speed change (linear ramp) and a lane change (cosine blend of Y). Pure math, no MuJoCo."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class ObstacleState:
    """Obstacle pose and motion in the global frame."""

    x: float
    """X of the centre [m]."""
    y: float
    """Y of the centre [m]."""
    yaw: float
    """Heading [rad] (pi for an oncoming vehicle)."""
    vx: float
    """Global X velocity [m/s]."""
    vy: float
    """Global Y velocity [m/s]."""
    yaw_rate: float
    """Yaw rate [rad/s]."""


@dataclass(frozen=True)
class ObstacleProfile:
    """Obstacle motion: ``speed`` is the X velocity (negative = oncoming, moving towards -X)."""

    x0: float
    """Initial X of the centre [m]."""
    y0: float = 0.0
    """Initial Y of the centre [m]."""
    speed: float = 0.0
    """Initial X velocity [m/s] (< 0: oncoming)."""
    speed_change_start: float = math.inf
    """Time the speed ramp starts [s] (inf: never)."""
    speed_change_duration: float = 1.0
    """Duration of the speed ramp [s]."""
    target_speed: float = 0.0
    """X velocity after the ramp [m/s]."""
    lane_change_start: float = math.inf
    """Time the lane change starts [s] (inf: never)."""
    lane_change_duration: float = 3.0
    """Duration of the lane change [s]."""
    target_y: float = 0.0
    """Y after the lane change [m]."""

    def _x_and_vx(self, t: float) -> tuple[float, float]:
        t0, dur = self.speed_change_start, self.speed_change_duration
        v0, v1 = self.speed, self.target_speed
        if t <= t0:
            return self.x0 + v0 * t, v0
        x_t0 = self.x0 + v0 * t0
        if t <= t0 + dur:
            tau = t - t0
            acc = (v1 - v0) / dur
            return x_t0 + v0 * tau + 0.5 * acc * tau * tau, v0 + acc * tau
        return x_t0 + 0.5 * (v0 + v1) * dur + v1 * (t - t0 - dur), v1

    def pose(self, t: float) -> tuple[float, float, float]:
        """(x, y, yaw) at time t: the cheap path the plant calls every physics step."""
        if t <= self.speed_change_start and t <= self.lane_change_start:
            x = self.x0 + self.speed * t
            return x, self.y0, (0.0 if self.speed >= 0 else math.pi)
        s = self.state(t)
        return s.x, s.y, s.yaw

    def state(self, t: float) -> ObstacleState:
        """The obstacle's state at time t [s]."""
        x, vx = self._x_and_vx(t)
        t0, dur = self.lane_change_start, self.lane_change_duration
        if t <= t0:
            y, vy, ay = self.y0, 0.0, 0.0
        elif t >= t0 + dur:
            y, vy, ay = self.target_y, 0.0, 0.0
        else:
            w = math.pi / dur
            ph = w * (t - t0)
            dy = self.target_y - self.y0
            y = self.y0 + dy * 0.5 * (1 - math.cos(ph))
            vy = dy * 0.5 * w * math.sin(ph)
            ay = dy * 0.5 * w * w * math.cos(ph)
        direction = 1.0 if (self.speed >= 0 if vx == 0 else vx > 0) else -1.0
        yaw = math.atan2(vy, vx) if (vx != 0 or vy != 0) else (0.0 if direction > 0 else math.pi)
        v2 = vx * vx + vy * vy
        # course rate of the planar motion: (vx ay - vy ax) / |v|^2 (ax from the speed ramp)
        ax = 0.0
        if self.speed_change_start < t < self.speed_change_start + self.speed_change_duration:
            ax = (self.target_speed - self.speed) / self.speed_change_duration
        yaw_rate = (vx * ay - vy * ax) / v2 if v2 > 1e-9 else 0.0
        return ObstacleState(x=x, y=y, yaw=yaw, vx=vx, vy=vy, yaw_rate=yaw_rate)
