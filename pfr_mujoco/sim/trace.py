"""The Trace: columnar arrays of every signal of a closed-loop run.

Three clocks: ``samples`` (vehicle state, every ``record_dt``), ``tracker`` (every tracker step),
``planner`` (every planning step, with the planned path). Events are (time, kind, message).
Columns are appended as Python lists during the run and frozen to numpy arrays by :meth:`freeze`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

SAMPLE_COLUMNS = (
    "t", "x", "y", "yaw", "vx", "vy", "yaw_rate", "sideslip", "speed", "ax", "ay", "steer",
    "steer_cmd", "wheel_torque", "rho", "r_max", "beta_max", "obs_x", "obs_y", "obs_yaw",
    "obs_vx", "obs_vy", "distance", "clearance", "ttc", "detected", "collided",
)
TRACKER_COLUMNS = ("t", "solve_ms", "status_ok", "e_y", "e_psi", "v_ref", "a_x_cmd", "steer_cmd")
PLANNER_COLUMNS = (
    "t", "solve_ms", "success", "iterations", "fallback", "u_v", "u_s", "c0", "t_c", "rho",
    "cost",
)
PLAN_SOURCES = ("mpc", "shifted", "braking", "none")


@dataclass
class Trace:
    """Every signal of one run. Units: SI, radians; ``*_ms`` columns in milliseconds."""

    meta: dict = field(default_factory=dict)
    samples: dict[str, list | np.ndarray] = field(
        default_factory=lambda: {c: [] for c in SAMPLE_COLUMNS})
    tracker: dict[str, list | np.ndarray] = field(
        default_factory=lambda: {c: [] for c in TRACKER_COLUMNS})
    planner: dict[str, list | np.ndarray] = field(
        default_factory=lambda: {c: [] for c in PLANNER_COLUMNS})
    plan_source: list[str] = field(default_factory=list)
    plan_status: list[str] = field(default_factory=list)
    plan_xy: list[np.ndarray] = field(default_factory=list)
    """Planned path (p + 1, 2) of every planning step, in the global frame [m]."""
    events: list[tuple[float, str, str]] = field(default_factory=list)

    def add(self, table: str, **values) -> None:
        """Append one row to ``samples``, ``tracker`` or ``planner`` (every column required)."""
        cols = getattr(self, table)
        missing = set(cols) - set(values)
        if missing:
            raise KeyError(f"trace.{table}: missing columns {sorted(missing)}")
        for k, v in values.items():
            cols[k].append(v)

    def event(self, t: float, kind: str, message: str) -> None:
        self.events.append((float(t), kind, message))

    def freeze(self) -> Trace:
        """Convert every column to a float numpy array (idempotent); returns self."""
        for table in (self.samples, self.tracker, self.planner):
            for k, v in table.items():
                table[k] = np.asarray(v, dtype=float)
        return self

    def equals(self, other: Trace) -> bool:
        """Exact equality of every column, plan and event (wall-clock timings excluded)."""
        a, b = self.freeze(), other.freeze()
        for name in ("samples", "tracker", "planner"):
            ta, tb = getattr(a, name), getattr(b, name)
            for k in ta:
                if k.endswith("_ms"):
                    continue
                if not np.array_equal(ta[k], tb[k], equal_nan=True):
                    return False
        if a.plan_source != b.plan_source or a.plan_status != b.plan_status:
            return False
        if len(a.plan_xy) != len(b.plan_xy):
            return False
        if any(not np.array_equal(p, q, equal_nan=True) for p, q in zip(a.plan_xy, b.plan_xy, strict=True)):
            return False
        return a.events == b.events
