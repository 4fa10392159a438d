"""Checks: pure functions Trace -> verdict (the same on a live run and on a recording read back).

Status priority: a collision beats an unsafe distance, which beats an envelope violation; faults
(``SIM_DIVERGED``, ``SOLVER_FAILED``, ``INTERRUPTED``, ``IO_ERROR``, ``INVALID_SCENARIO``) are set by
the runner and kept.
"""

from __future__ import annotations

import math

import numpy as np

SCHEMA = 1
STATUSES = ("PASS", "ENVELOPE_VIOLATION", "UNSAFE_DISTANCE", "COLLISION", "INVALID_SCENARIO",
            "SIM_DIVERGED", "SOLVER_FAILED", "INTERRUPTED", "IO_ERROR")
VERDICT_FAILURES = ("ENVELOPE_VIOLATION", "UNSAFE_DISTANCE", "COLLISION")
FAULTS = ("SIM_DIVERGED", "SOLVER_FAILED")
AVOIDANCE_THRESHOLD = 0.25
"""Lateral deviation from the lane centre that marks the start of an avoidance [m]."""


def _stats_ms(values) -> dict:
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"median": None, "p95": None, "max": None}
    return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)), "max": float(v.max())}


def _num(x) -> float | None:
    """JSON-friendly float: None for NaN, inf kept out."""
    x = float(x)
    return x if math.isfinite(x) else None


def envelope_metrics(t: np.ndarray, rho: np.ndarray, *, rho_limit: float = 1.0) -> dict:
    """Max rho, time with rho > limit and the first exit time; NaN samples are not evaluated.

    Each sample stands for the interval to the next one (the last for the median interval).
    """
    t = np.asarray(t, dtype=float)
    rho = np.asarray(rho, dtype=float)
    if t.size == 0:
        return {"max_rho": None, "time_outside_s": 0.0, "first_exit_s": None, "evaluated_fraction": 0.0}
    dt = np.diff(t, append=t[-1] + (np.median(np.diff(t)) if t.size > 1 else 0.0))
    finite = np.isfinite(rho)
    outside = finite & (rho > rho_limit)
    first = float(t[np.argmax(outside)]) if outside.any() else None
    return {
        "max_rho": float(np.max(rho[finite])) if finite.any() else None,
        "time_outside_s": float(np.sum(dt[outside])),
        "first_exit_s": first,
        "evaluated_fraction": float(finite.mean()),
    }


def verdict_from_trace(trace, *, safe_distance: float, rho_limit: float = 1.0,
                       status: str | None = None) -> dict:
    """The verdict of a run (``verdict.json`` schema 1) computed from its trace alone."""
    trace.freeze()
    s, tr, pl = trace.samples, trace.tracker, trace.planner
    meta = trace.meta
    t = s["t"]
    env = envelope_metrics(t, s["rho"], rho_limit=rho_limit)
    collided = bool(np.any(s["collided"] > 0)) if t.size else False
    clear = s["clearance"]
    min_clear = float(np.min(clear)) if t.size else math.inf
    if min_clear <= 0.0:
        collided = True
    dist = s["distance"]
    min_dist = float(np.min(dist)) if t.size else math.inf
    detected = s["detected"] > 0 if t.size else np.zeros(0, bool)
    t_detect = float(t[np.argmax(detected)]) if detected.any() else None
    onset = None
    if t_detect is not None:
        lane_y = meta.get("y_ref", 0.0)
        dev = (np.abs(s["y"] - lane_y) >= AVOIDANCE_THRESHOLD) & (t >= t_detect)
        if dev.any():
            onset = float(t[np.argmax(dev)] - t_detect)
    if status is None:
        if collided:
            status = "COLLISION"
        elif min_dist < safe_distance:
            status = "UNSAFE_DISTANCE"
        elif env["max_rho"] is not None and env["max_rho"] > rho_limit:
            status = "ENVELOPE_VIOLATION"
        else:
            status = "PASS"
    fallback = pl["fallback"]
    return {
        "schema": SCHEMA,
        "scenario": meta.get("scenario"),
        "planner": meta.get("planner"),
        "seed": meta.get("seed"),
        "status": status,
        "min_distance_m": _num(min_dist),
        "min_clearance_m": _num(min_clear),
        "collided": collided,
        "min_ttc_s": _num(np.min(s["ttc"])) if t.size else None,
        "envelope": {k: env[k] for k in ("max_rho", "time_outside_s", "first_exit_s")},
        "max_abs_yaw_rate_radps": _num(np.max(np.abs(s["yaw_rate"]))) if t.size else None,
        "max_abs_sideslip_rad": _num(np.max(np.abs(s["sideslip"]))) if t.size else None,
        "detection_time_s": t_detect,
        "avoidance_onset_s": onset,
        "peak_u_v": _num(np.max(pl["u_v"])) if pl["u_v"].size else None,
        "peak_u_s": _num(np.max(pl["u_s"])) if pl["u_s"].size else None,
        "planner_ms": _stats_ms(pl["solve_ms"]),
        "tracker_ms": _stats_ms(tr["solve_ms"]),
        "fallback_steps": int(np.sum(fallback > 0)) if fallback.size else 0,
        "sim_time_s": float(t[-1]) if t.size else 0.0,
        "wall_time_s": meta.get("wall_time_s"),
    }


def exit_code(status: str) -> int:
    """The command-line exit code of a verdict status."""
    if status == "PASS":
        return 0
    if status in VERDICT_FAILURES:
        return 1
    if status == "INVALID_SCENARIO":
        return 2
    if status in FAULTS:
        return 3
    if status == "IO_ERROR":
        return 4
    if status == "INTERRUPTED":
        return 130
    raise ValueError(f"unknown status {status!r}")
