"""Path tracker (LTV MPC), speed loop and the single-track simulator they are tested on."""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import osqp
import pytest
import scipy.linalg

from pfr_mujoco.control.bicycle import (
    BicycleParams,
    BicycleSim,
    BicycleState,
    expm_batch,
    path_error_matrices,
    simulate_bicycle,
    steady_state_steer,
)
from pfr_mujoco.control.speed import SpeedController, SpeedParams
from pfr_mujoco.control.tracker import (
    PathTracker,
    ReferencePath,
    TrackerParams,
    TrackerStatus,
)
from pfr_mujoco.vehicle import VehicleParams

VEH = VehicleParams()
PLAN_DT = 0.1  # planner sample time [s]
PLAN_N = 21  # samples over the 2 s planning horizon
CTRL_DT = 0.05  # tracker period [s]


class Planner:
    """Stand-in for the planner: resamples a dense geometric path from the car's position.

    Args:
        x, y: Dense path points [m] (spacing well below the planner's 2 m steps).
        speed: Planned speed at plan time [m/s].
        accel: Planned constant acceleration, the speed floored at 0 [m/s^2].
    """

    def __init__(self, x, y, *, speed, accel=0.0):
        self.xy = np.stack([x, y], axis=1)
        seg = np.diff(self.xy, axis=0)
        self.s = np.concatenate([[0.0], np.cumsum(np.hypot(*seg.T))])
        self.heading = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
        self.heading = np.append(self.heading, self.heading[-1])
        self.speed, self.accel = speed, accel

    def plan(self, t_now: float, state: BicycleState) -> ReferencePath:
        i = int(np.argmin(np.hypot(self.xy[:, 0] - state.X, self.xy[:, 1] - state.Y)))
        tau = PLAN_DT * np.arange(PLAN_N)
        v0 = max(self.speed + self.accel * t_now, 0.0)
        v = np.maximum(v0 + self.accel * tau, 0.0)
        s = self.s[i] + np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * PLAN_DT)])
        return ReferencePath(
            t=t_now + tau, X=np.interp(s, self.s, self.xy[:, 0]),
            Y=np.interp(s, self.s, self.xy[:, 1]), course=np.interp(s, self.s, self.heading),
            speed=v,
        )


def straight(length=400.0):
    x = np.linspace(-50.0, length, 4501)
    return x, np.zeros_like(x)


def lane_change(shift=3.5, length=60.0, start=30.0):
    x = np.linspace(-50.0, 300.0, 7001)
    u = np.clip((x - start) / length, 0.0, 1.0)
    return x, shift * (10 * u**3 - 15 * u**4 + 6 * u**5)  # minimum-jerk shift, zero end slopes


def circle(radius):
    phi = np.linspace(-math.pi / 2, math.pi, 6001)
    return radius * np.cos(phi), radius + radius * np.sin(phi)  # counter-clockwise from (0, 0)


def closed_loop(planner, x0, *, t_end, tracker=None, speed_loop=True, sim_params=None):
    """Tracker + speed loop + bicycle, replanning every 0.1 s; returns a list of step records."""
    tracker = tracker or PathTracker(VEH, TrackerParams())
    speed = SpeedController(VEH)
    sim = BicycleSim(VEH, sim_params or BicycleParams())
    state, ref, log = x0, None, []
    for k in range(round(t_end / CTRL_DT)):
        t = k * CTRL_DT
        if k % round(PLAN_DT / CTRL_DT) == 0:
            ref = planner.plan(t, state)
        out = tracker.step(state, ref)
        torque = speed.step(state.v_x, out.v_ref, out.a_ref, CTRL_DT) if speed_loop else 0.0
        log.append(SimpleNamespace(t=t, state=state, out=out, torque=torque))
        state = sim.step(state, steer_cmd=out.steer_cmd, wheel_torque=torque, dt=CTRL_DT)
    return log


def assert_limits(log, tracker):
    for rec in log:
        out, meas = rec.out, rec.state.steer
        assert math.isfinite(out.steer_cmd) and math.isfinite(out.steer_rate)
        assert abs(out.steer_cmd) <= tracker.max_steer + 1e-12
        assert abs(out.steer_rate) <= tracker.max_rate + 1e-9
        base = min(max(meas, -tracker.max_steer), tracker.max_steer)
        assert abs(out.steer_cmd - base) <= tracker.max_rate * CTRL_DT + 1e-12


# ---- closed-loop physics --------------------------------------------------------------------
def test_straight_offset_converges_within_3_s():
    tracker = PathTracker(VEH, TrackerParams())
    log = closed_loop(Planner(*straight(), speed=20.0), BicycleState(Y=1.0, v_x=20.0),
                      t_end=5.0, tracker=tracker)
    assert log[0].out.e_y == pytest.approx(1.0)
    assert log[0].out.steer_cmd < 0  # left of the path: steer right (ISO 8855)
    late = [abs(r.out.e_y) for r in log if r.t >= 3.0]
    assert max(late) < 0.1
    assert all(r.out.status is TrackerStatus.SOLVED for r in log)
    assert_limits(log, tracker)


def test_lane_change_tracking_error_below_0p3_m():
    tracker = PathTracker(VEH, TrackerParams())
    log = closed_loop(Planner(*lane_change(), speed=20.0), BicycleState(v_x=20.0),
                      t_end=6.0, tracker=tracker)
    assert log[-1].state.Y == pytest.approx(3.5, abs=0.1)  # the shift was completed
    assert max(abs(r.out.e_y) for r in log) < 0.3
    assert_limits(log, tracker)


def test_circle_reaches_steady_state_steer_without_offset():
    radius, v = 80.0, 15.0  # a_y = 2.8 m/s^2: linear tyre range
    log = closed_loop(Planner(*circle(radius), speed=v), BicycleState(v_x=v), t_end=6.0)
    late = [r for r in log if r.t >= 4.0]
    assert max(abs(r.out.e_y) for r in late) < 0.05
    # Course feed-forward and the course-error cost: the car settles at its own sideslip.
    expected = float(steady_state_steer(VEH, v, v / radius))
    assert np.mean([r.out.steer_cmd for r in late]) == pytest.approx(expected, rel=0.05)


def test_braking_on_lane_change_follows_speed_profile():
    planner = Planner(*lane_change(length=40.0, start=10.0), speed=20.0, accel=-6.0)
    tracker = PathTracker(VEH, TrackerParams())
    log = closed_loop(planner, BicycleState(v_x=20.0), t_end=3.0, tracker=tracker)
    assert max(abs(r.out.e_y) for r in log) < 0.3
    assert log[-1].state.v_x == pytest.approx(2.0, abs=1.0)
    assert np.median([r.out.a_ref for r in log]) == pytest.approx(-6.0, abs=0.01)
    assert_limits(log, tracker)


def test_limits_hold_when_active():
    params = TrackerParams(max_steer=0.03, max_steer_rate=0.2)
    tracker = PathTracker(VEH, params)
    log = closed_loop(Planner(*straight(), speed=20.0), BicycleState(Y=4.0, v_x=20.0),
                      t_end=3.0, tracker=tracker)
    assert_limits(log, tracker)
    assert max(abs(r.out.steer_cmd) for r in log) == pytest.approx(0.03)  # steer limit active
    rate = max(abs(r.out.steer_rate) for r in log)
    assert rate == pytest.approx(0.2)  # rate limit active


# ---- failure handling -----------------------------------------------------------------------
def _warm_tracker(steps=6):
    tracker = PathTracker(VEH, TrackerParams())
    planner = Planner(*lane_change(), speed=20.0)
    log = closed_loop(planner, BicycleState(X=20.0, Y=0.3, v_x=20.0), t_end=steps * CTRL_DT,
                      tracker=tracker, speed_loop=False)
    return tracker, planner, log[-1]


def test_nan_solution_falls_back_to_shifted_plan(monkeypatch):
    tracker, planner, last = _warm_tracker()
    state, ref = last.state, planner.plan(last.t, last.state)
    good = tracker.step(state, ref)
    plan = tracker._plan_delta.copy()
    nan_result = SimpleNamespace(x=np.full(tracker._n, np.nan),
                                 info=SimpleNamespace(status_val=osqp.SolverStatus.OSQP_SOLVED,
                                                      iter=7))
    monkeypatch.setattr(tracker._solver, "solve", lambda **kw: nan_result)
    outs = [tracker.step(state, ref) for _ in range(3)]
    for k, out in enumerate(outs, start=1):
        assert out.status is TrackerStatus.FALLBACK and not out.ok
        assert np.isfinite([out.steer_cmd, out.steer_rate, out.a_x_cmd]).all()
        assert np.isfinite(out.e_y_pred).all()
        assert abs(out.steer_cmd) <= tracker.max_steer
        assert abs(out.steer_cmd - state.steer) <= tracker.max_rate * CTRL_DT + 1e-12
        target = plan[k + 1]  # control_dt == dt: the plan shifted by k stages
        step = tracker.max_rate * CTRL_DT
        assert out.steer_cmd == pytest.approx(np.clip(target, state.steer - step,
                                                      state.steer + step))
    assert outs[0].a_x_cmd == good.a_x_cmd
    monkeypatch.undo()
    assert tracker.step(state, ref).status is TrackerStatus.SOLVED  # recovers


def test_iteration_limit_is_a_failure():
    tracker = PathTracker(VEH, TrackerParams(max_iter=1, check_termination=1))
    out = tracker.step(BicycleState(Y=1.0, v_x=20.0), Planner(*straight(), speed=20.0).plan(
        0.0, BicycleState()))
    assert out.status is TrackerStatus.FALLBACK
    assert out.steer_cmd == 0.0 and out.steer_rate == 0.0  # no plan yet: hold the steer


@pytest.mark.parametrize("field", ["X", "course", "speed"])
def test_nan_reference_is_flagged_and_command_finite(field):
    tracker, planner, last = _warm_tracker()
    ref = planner.plan(last.t, last.state)
    bad = getattr(ref, field).copy()
    bad[3] = np.nan
    out = tracker.step(last.state, dataclasses.replace(ref, **{field: bad}))
    assert out.status is TrackerStatus.INVALID_INPUT
    assert math.isfinite(out.steer_cmd) and abs(out.steer_cmd) <= tracker.max_steer
    assert math.isfinite(out.a_x_cmd)


def test_nan_state_is_flagged_and_command_finite():
    tracker, planner, last = _warm_tracker()
    ref = planner.plan(last.t, last.state)
    out = tracker.step(dataclasses.replace(last.state, steer=np.nan, v_y=np.nan), ref)
    assert out.status is TrackerStatus.INVALID_INPUT
    assert math.isfinite(out.steer_cmd) and abs(out.steer_cmd) <= tracker.max_steer


def test_malformed_reference_raises():
    tracker = PathTracker(VEH, TrackerParams())
    ref = ReferencePath(t=np.arange(3.0), X=np.arange(3.0), Y=np.zeros(2), course=np.zeros(3),
                        speed=np.ones(3))
    with pytest.raises(ValueError, match="equal length"):
        tracker.step(BicycleState(v_x=10.0), ref)


# ---- QP contract ----------------------------------------------------------------------------
def test_qp_set_up_once_and_updated_each_step(monkeypatch):
    calls = {"setup": 0, "update": 0}
    for name in calls:
        original = getattr(osqp.OSQP, name)

        def spy(self, *args, _name=name, _original=original, **kwargs):
            calls[_name] += 1
            return _original(self, *args, **kwargs)

        monkeypatch.setattr(osqp.OSQP, name, spy)
    tracker = PathTracker(VEH, TrackerParams())
    assert calls == {"setup": 1, "update": 0}
    log = closed_loop(Planner(*lane_change(), speed=20.0), BicycleState(v_x=20.0), t_end=1.0,
                      tracker=tracker)
    assert calls == {"setup": 1, "update": len(log)}


def test_two_identical_runs_give_identical_commands():
    def run():
        log = closed_loop(Planner(*lane_change(), speed=20.0, accel=-3.0),
                          BicycleState(Y=0.5, v_x=20.0), t_end=2.0)
        return [(r.out.steer_cmd, r.out.a_x_cmd, r.torque, r.out.iterations) for r in log]

    assert run() == run()


def test_discretisation_matches_matrix_exponential():
    tracker = PathTracker(VEH, TrackerParams())
    v = np.random.default_rng(0).uniform(tracker.params.min_speed, 80.0, 400)  # incl. > table
    M = path_error_matrices(VEH, v, tracker.params.dt)
    exact = np.stack([scipy.linalg.expm(m) for m in M])
    assert np.abs(expm_batch(M) - exact).max() < 1e-10
    assert np.abs(tracker.model(v) - exact).max() < 1e-5
    assert np.array_equal(tracker.model.rows(v), tracker.model(v)[:, :5])


@pytest.mark.parametrize(
    ("change", "match"),
    [({"horizon": 1}, "horizon"), ({"dt": 0.0}, "dt"), ({"w_lateral": -1.0}, "w_lateral"),
     ({"max_steer": math.nan}, "max_steer"), ({"control_dt": 0.1}, "control_dt"),
     ({"max_iter": 0}, "max_iter"), ({"eps_abs": 0.0}, "eps_abs")],
)
def test_params_validate_names_the_field(change, match):
    with pytest.raises(ValueError, match=match):
        TrackerParams(**change).validate()
    with pytest.raises(ValueError, match=match):
        PathTracker(VEH, TrackerParams(**change))


# ---- speed loop -----------------------------------------------------------------------------
def test_speed_controller_saturates_and_does_not_wind_up():
    ctrl = SpeedController(VEH)
    assert ctrl.step(10.0, 30.0, 5.0, 0.05) == VEH.max_drive_torque
    for _ in range(400):  # 20 s of full braking demand
        torque = ctrl.step(20.0, 0.0, -12.0, 0.05)
    assert torque == -VEH.max_brake_torque
    assert abs(ctrl.integral) <= ctrl.params.integral_limit
    # Back at the reference the output leaves saturation at once.
    assert abs(ctrl.step(20.0, 20.0, 0.0, 0.05)) < 0.5 * VEH.max_drive_torque
    assert ctrl.step(0.0, 0.0, 0.0, 0.05) < 0  # standstill: held by the brakes
    assert ctrl.step(math.nan, 1.0, 0.0, 0.05) == 0.0
    with pytest.raises(ValueError, match="SpeedParams.ki"):
        SpeedController(VEH, SpeedParams(ki=-0.1))


def test_speed_controller_holds_speed_against_unmodelled_resistance():
    ctrl = SpeedController(VEH)
    sim_params = BicycleParams(rolling_coefficient=0.02)  # controller assumes 0.012
    t, states = simulate_bicycle(
        VEH, BicycleState(v_x=20.0),
        lambda t, s: (0.0, ctrl.step(s.v_x, 20.0, 0.0, 0.05)), t_end=20.0, dt=0.05,
        params=sim_params,
    )
    v = np.array([s.v_x for s in states])
    assert np.abs(v - 20.0).max() < 0.1
    assert abs(v[-1] - 20.0) < 0.01  # the integrator removes the model error
    assert ctrl.integral > 0  # it pushes against the extra resistance


# ---- simulator physics ----------------------------------------------------------------------
def test_bicycle_steady_yaw_rate_matches_linear_gain():
    delta, v = 0.01, 20.0
    _, states = simulate_bicycle(VEH, BicycleState(v_x=v, steer=delta),
                                 lambda t, s: (delta, 0.0), t_end=4.0, dt=0.05,
                                 params=BicycleParams(rolling_coefficient=0.0, drag=False))
    assert states[-1].r == pytest.approx(VEH.yaw_rate_gain(v) * delta, rel=0.01)
    assert 0.0 < v - states[-1].v_x < 0.1  # only the front tyre's induced drag slows it


def test_projection_extends_the_ends_of_the_path():
    tracker = PathTracker(VEH, TrackerParams())
    x = np.linspace(10.0, 50.0, PLAN_N)
    ref = ReferencePath(t=PLAN_DT * np.arange(PLAN_N), X=x, Y=np.zeros(PLAN_N),
                        course=np.zeros(PLAN_N), speed=np.linspace(20.0, 18.0, PLAN_N))
    behind = tracker.step(BicycleState(X=0.0, Y=0.5, yaw=0.1, v_x=19.0), ref)
    assert behind.status is TrackerStatus.SOLVED
    assert (behind.e_y, behind.e_psi, behind.v_ref) == pytest.approx((0.5, 0.1, 20.0))
    assert behind.a_ref == pytest.approx(-1.0)
    assert behind.a_x_cmd == pytest.approx(-1.0 + tracker.params.speed_gain * (20.0 - 19.0))
    beyond = tracker.step(BicycleState(X=60.0, Y=-0.2, v_x=18.0), ref)
    assert beyond.status is TrackerStatus.SOLVED
    assert (beyond.e_y, beyond.v_ref) == pytest.approx((-0.2, 18.0))
