"""Checks are pure functions of a trace: envelope metrics, distances, status priority."""

import math

import numpy as np
import pytest

from pfr_mujoco.checks import envelope_metrics, exit_code, verdict_from_trace
from pfr_mujoco.sim.trace import SAMPLE_COLUMNS, Trace


def synthetic_trace(n=101, dt=0.01, **cols):
    tr = Trace(meta={"scenario": "synthetic", "planner": "none", "seed": 0, "y_ref": 0.0})
    base = {c: np.zeros(n) for c in SAMPLE_COLUMNS}
    base["t"] = np.arange(n) * dt
    base["distance"] = np.full(n, 50.0)
    base["clearance"] = np.full(n, 45.0)
    base["ttc"] = np.full(n, np.inf)
    base.update(cols)
    tr.samples = base
    return tr


def test_envelope_metrics_time_outside_and_first_exit():
    t = np.arange(10) * 0.1
    rho = np.array([0.2, 0.5, 1.2, 1.5, 0.9, np.nan, 1.1, 0.3, 0.2, 0.1])
    m = envelope_metrics(t, rho)
    assert m["max_rho"] == 1.5
    assert m["first_exit_s"] == pytest.approx(0.2)
    assert m["time_outside_s"] == pytest.approx(0.3)  # samples 2, 3 and 6
    assert m["evaluated_fraction"] == pytest.approx(0.9)


def test_nan_rho_is_never_inside():
    m = envelope_metrics(np.arange(3) * 0.1, np.full(3, np.nan))
    assert m["max_rho"] is None and m["time_outside_s"] == 0.0


def test_pass_verdict():
    v = verdict_from_trace(synthetic_trace(rho=np.full(101, 0.5)), safe_distance=2.0)
    assert v["status"] == "PASS"
    assert v["envelope"]["max_rho"] == 0.5 and v["envelope"]["first_exit_s"] is None
    assert exit_code(v["status"]) == 0


def test_envelope_violation_verdict():
    rho = np.full(101, 0.5)
    rho[40:60] = 1.3
    v = verdict_from_trace(synthetic_trace(rho=rho), safe_distance=2.0)
    assert v["status"] == "ENVELOPE_VIOLATION"
    assert v["envelope"]["first_exit_s"] == pytest.approx(0.4)
    assert v["envelope"]["time_outside_s"] == pytest.approx(0.2)
    assert exit_code(v["status"]) == 1


def test_priority_collision_over_distance_over_envelope():
    rho = np.full(101, 1.5)
    dist = np.full(101, 50.0)
    dist[50] = 1.0
    v = verdict_from_trace(synthetic_trace(rho=rho, distance=dist), safe_distance=2.0)
    assert v["status"] == "UNSAFE_DISTANCE" and v["min_distance_m"] == 1.0
    clear = np.full(101, 45.0)
    clear[50] = 0.0
    v = verdict_from_trace(synthetic_trace(rho=rho, distance=dist, clearance=clear), safe_distance=2.0)
    assert v["status"] == "COLLISION" and v["collided"]


def test_fault_status_is_kept():
    v = verdict_from_trace(synthetic_trace(), safe_distance=2.0, status="SIM_DIVERGED")
    assert v["status"] == "SIM_DIVERGED" and exit_code("SIM_DIVERGED") == 3
    assert exit_code("INTERRUPTED") == 130 and exit_code("IO_ERROR") == 4
    assert exit_code("INVALID_SCENARIO") == 2


def test_avoidance_onset_after_detection():
    n = 101
    detected = np.zeros(n)
    detected[20:] = 1
    y = np.zeros(n)
    y[35:] = np.linspace(0.0, 3.0, n - 35)
    v = verdict_from_trace(synthetic_trace(detected=detected, y=y), safe_distance=2.0)
    assert v["detection_time_s"] == pytest.approx(0.2)
    first = 35 + int(np.argmax(y[35:] >= 0.25))
    assert v["avoidance_onset_s"] == pytest.approx(first * 0.01 - 0.2)


def test_verdict_is_json_clean():
    import json

    v = verdict_from_trace(synthetic_trace(), safe_distance=2.0)
    json.dumps(v, allow_nan=False)
    assert v["min_ttc_s"] is None  # never closing: no TTC, not inf
    assert math.isfinite(v["min_distance_m"])
