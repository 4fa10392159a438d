"""The path-generation MPC: physics of its plans and its contract with the caller."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from pfr_mujoco.envelope import Envelope
from pfr_mujoco.planning.mpc import (
    ObstacleState,
    PathPlanner,
    Plan,
    PlannerParams,
    braking_plan,
    predict_obstacle,
    shifted,
)
from pfr_mujoco.planning.penalties import (
    GaussianPenalty,
    NoPenalty,
    ObstacleStage,
    StagePenalty,
    stability_states_sx,
)
from pfr_mujoco.vehicle import G, ParameterError, VehicleParams

MU = 0.85
VEH = VehicleParams()
AV = [0.0, 0.0, 20.0, 0.0]
ONCOMING = ObstacleState(X=35.0, Y=0.0, vx=-5.0, vy=0.0)
TOL_FRICTION = 1e-6  # [m^2/s^4]


def make(solver="fatrop", penalty=None, **kw) -> PathPlanner:
    return PathPlanner(PlannerParams(solver=solver, **kw), vehicle=VEH, mu=MU,
                       penalty=GaussianPenalty() if penalty is None else penalty)


@pytest.fixture(scope="module")
def planner() -> PathPlanner:
    return make()


def obstacle_track(ob: ObstacleState, plan: Plan) -> np.ndarray:
    return predict_obstacle(ob, plan.t)


def min_distance(ob: ObstacleState, plan: Plan) -> float:
    pred = obstacle_track(ob, plan)
    return float(np.min(np.hypot(plan.X - pred[:, 0], plan.Y - pred[:, 1])))


def assert_physical(plan: Plan, params: PlannerParams, *, road=(-1.75, 5.25)):
    """Friction circle, a_x bounds, course limit, road edges and the exact discretisation."""
    assert plan.is_finite()
    assert np.all(plan.a_x**2 + plan.a_y**2 <= (MU * G) ** 2 + TOL_FRICTION)
    assert np.all(plan.a_x >= params.a_x_min - 1e-6) and np.all(plan.a_x <= params.a_x_max + 1e-6)
    assert np.all(np.abs(plan.course[1:]) <= params.psi_max + 1e-6)
    half = VEH.width / 2
    assert np.all(plan.Y[1:] >= road[0] + half - 1e-6)
    assert np.all(plan.Y[1:] <= road[1] - half + 1e-6)
    T = params.dt
    np.testing.assert_allclose(plan.X[1:], plan.X[:-1] + T * plan.Xdot[:-1] + 0.5 * T * T * plan.a_x,
                               atol=1e-6)
    np.testing.assert_allclose(plan.Ydot[1:], plan.Ydot[:-1] + T * plan.a_y, atol=1e-6)


def test_no_obstacle_keeps_lane_and_reference_speed(planner):
    planner.reset()
    plan = planner.solve(AV, v_ref=20.0)
    assert plan.success and plan.status == "ok"
    assert np.max(np.abs(plan.Y)) < 1e-3
    np.testing.assert_allclose(plan.Xdot, 20.0, atol=1e-2)
    assert plan.solve_time_s >= 0 and plan.iterations > 0 and math.isfinite(plan.cost)


def test_lateral_offset_returns_towards_reference(planner):
    planner.reset()
    plan = planner.solve([0.0, 1.0, 20.0, 0.0], y_ref=0.0, v_ref=20.0)
    assert plan.success
    assert plan.Y[-1] < 0.5 and np.all(plan.Y <= 1.0 + 1e-6)
    assert_physical(plan, planner.params)


def test_static_obstacle_in_lane_makes_the_plan_swerve_and_keep_distance(planner):
    planner.reset()
    ob = ObstacleState(X=30.0, Y=0.0, vx=0.0, vy=0.0)
    plan = planner.solve(AV, [ob], v_ref=20.0)
    assert plan.success, plan.status
    R = planner.params.safe_distance
    assert np.max(np.abs(plan.Y)) > R / 2
    assert min_distance(ob, plan) >= R - 0.02
    assert np.max(plan.slack) < 0.02
    assert_physical(plan, planner.params)


def test_elliptical_keepout_is_respected_on_every_stage():
    p = make(keepout=(5.0, 2.5))
    ob = ObstacleState(X=30.0, Y=0.0, vx=-5.0, vy=0.0, yaw=math.pi)
    plan = p.solve(AV, [ob], v_ref=20.0)
    assert plan.success, plan.status
    pred = obstacle_track(ob, plan)
    ellipse = np.hypot((plan.X - pred[:, 0]) / 5.0, (plan.Y - pred[:, 1]) / 2.5)
    assert np.min(ellipse) >= 1.0 - 0.01
    assert np.max(plan.Y) > 2.5  # passes wider than the 2 m circle would
    assert_physical(plan, p.params)


def test_oncoming_closed_loop_keeps_safe_distance_and_constraints(planner):
    """Test-2 geometry: AV 20 m/s, obstacle oncoming at -5 m/s from 35 m; plan stepped 0.1 s."""
    planner.reset()
    state = np.array(AV)
    dists = []
    for step in range(40):
        ob = ObstacleState(X=35.0 - 5.0 * 0.1 * step, Y=0.0, vx=-5.0, vy=0.0)
        plan = planner.solve(state, [ob], v_ref=20.0)
        assert plan.success, (step, plan.status)
        assert_physical(plan, planner.params)
        state = np.array([plan.X[1], plan.Y[1], plan.Xdot[1], plan.Ydot[1]])
        dists.append(math.hypot(state[0] - (ob.X - 0.5), state[1] - ob.Y))
    assert min(dists) >= planner.params.safe_distance - 0.02
    assert abs(state[1]) < 0.5  # back towards its lane once past


def test_inactive_obstacle_gives_exactly_the_obstacle_free_plan():
    a, b = make(), make()
    free = a.solve(AV, [], v_ref=20.0)
    idle = b.solve(AV, [ObstacleState(X=12.0, Y=0.0, vx=-5.0, vy=0.0, active=False)], v_ref=20.0)
    assert free.success and idle.success
    for name in ("X", "Y", "Xdot", "Ydot", "a_x", "a_y"):
        np.testing.assert_array_equal(getattr(free, name), getattr(idle, name))
    assert free.cost == idle.cost


def test_warm_start_reduces_iterations(planner):
    planner.reset()
    first = planner.solve(AV, [ONCOMING], v_ref=20.0)
    state = [first.X[1], first.Y[1], first.Xdot[1], first.Ydot[1]]
    ob = ObstacleState(X=34.5, Y=0.0, vx=-5.0, vy=0.0)
    warm = planner.solve(state, [ob], v_ref=20.0)
    planner.reset()
    cold = planner.solve(state, [ob], v_ref=20.0, a_prev=(first.a_x[0], first.a_y[0]))
    assert first.success and warm.success and cold.success
    assert warm.iterations < cold.iterations
    assert warm.cost == pytest.approx(cold.cost, rel=1e-3)


def test_nan_state_fails_cleanly_and_fallbacks_are_finite(planner):
    planner.reset()
    good = planner.solve(AV, [ONCOMING], v_ref=20.0)
    bad = planner.solve([0.0, np.nan, 20.0, 0.0], [ONCOMING], v_ref=20.0)
    assert good.success
    assert not bad.success and "non-finite" in bad.status
    for fallback in (shifted(good, 0.1), shifted(good, 0.25), braking_plan(AV, MU, planner.params),
                     braking_plan([0.0, np.nan, 20.0, 0.0], MU, planner.params)):
        assert not fallback.success and fallback.source in ("shifted", "braking")
        assert fallback.is_finite()
        assert np.all(fallback.a_x**2 + fallback.a_y**2 <= (MU * G) ** 2 + TOL_FRICTION)


def test_impossible_situation_returns_failure_without_raising():
    hard = make(soft_bounds=False)
    plan = hard.solve([0.0, 10.0, 20.0, 0.0], [ONCOMING], v_ref=20.0)  # off the road
    assert not plan.success and plan.status != "ok"
    assert hard.solve(AV, v_ref=20.0).success  # and the planner recovers


def test_soft_bounds_plan_back_onto_the_road_from_outside(planner):
    """A car already off the road (or sliding beyond the course limit) still gets a plan, and it
    heads back inside: the soft rows cost, they do not make the problem infeasible."""
    planner.reset()
    y_hi = planner.params.road_y_max - VEH.width / 2
    plan = planner.solve([0.0, y_hi + 1.0, 20.0, 3.0], v_ref=20.0)
    assert plan.success, plan.status
    assert plan.Y[-1] < y_hi + 0.05
    assert plan.Y[-1] < plan.Y[1]
    planner.reset()


def test_shifted_by_one_step_is_the_tail_of_the_plan(planner):
    planner.reset()
    plan = planner.solve(AV, [ONCOMING], v_ref=20.0)
    s = shifted(plan, planner.params.dt)
    for name in ("X", "Y", "Xdot", "Ydot"):
        np.testing.assert_allclose(getattr(s, name)[:-1], getattr(plan, name)[1:], atol=1e-9)
    np.testing.assert_allclose(s.a_x[:-1], plan.a_x[1:])
    assert s.a_x[-1] == 0.0 and s.a_y[-1] == 0.0


def test_braking_plan_stops_along_the_velocity_without_reversing():
    params = PlannerParams(horizon=40)
    plan = braking_plan([0.0, 0.5, 12.0, 1.0], MU, params)
    speed = np.hypot(plan.Xdot, plan.Ydot)
    assert np.all(np.diff(speed) <= 1e-12) and speed[-1] < 1e-9
    np.testing.assert_allclose(plan.course[speed > 1e-6], math.atan2(1.0, 12.0))
    assert np.max(np.hypot(plan.a_x, plan.a_y)) == pytest.approx(MU * G)


def test_fatrop_and_ipopt_agree_on_the_optimum():
    ob = ObstacleState(X=30.0, Y=0.0, vx=-5.0, vy=0.0)
    fa = make("fatrop").solve(AV, [ob], v_ref=20.0)
    ip = make("ipopt").solve(AV, [ob], v_ref=20.0)
    assert fa.success and ip.success
    assert fa.cost == pytest.approx(ip.cost, rel=0.02)
    np.testing.assert_allclose(fa.Y, ip.Y, atol=0.05)


class _Broken:
    """A solver that raises as casadi does on an evaluation error."""

    def __call__(self, **kw):
        raise RuntimeError("injected failure")

    def stats(self):
        return {}


def test_ipopt_fallback_takes_over_when_fatrop_fails():
    p = make("fatrop", fallback_solver="ipopt")
    p._solver = _Broken()
    plan = p.solve(AV, [ONCOMING], v_ref=20.0)
    assert plan.success
    assert plan.status.startswith("ok (fallback ipopt") and "injected failure" in plan.status
    alone = make("fatrop", fallback_solver=None)
    alone._solver = _Broken()
    failed = alone.solve(AV, [ONCOMING], v_ref=20.0)
    assert not failed.success and "injected failure" in failed.status


@pytest.mark.parametrize("change, match", [
    ({"dt": 0.0}, "planner.dt"),
    ({"horizon": 1}, "planner.horizon"),
    ({"a_x_max": -1.0}, "planner.a_x_min"),
    ({"psi_max": 2.0}, "planner.psi_max"),
    ({"road_y_min": 6.0}, "planner.road_y_min"),
    ({"solver": "snopt"}, "planner.solver"),
    ({"w_y": -1.0}, "planner.w_y"),
    ({"safe_distance": float("nan")}, "planner.safe_distance"),
    ({"max_obstacles": -1}, "planner.max_obstacles"),
    ({"fallback_solver": "x"}, "planner.fallback_solver"),
    ({"keepout": (5.0, 0.0)}, "planner.keepout"),
])
def test_bad_parameters_are_named(change, match):
    with pytest.raises(ParameterError, match=match):
        PlannerParams(**change).validate()


def test_too_many_obstacles_is_a_caller_error(planner):
    with pytest.raises(ValueError, match="max_obstacles"):
        planner.solve(AV, [ONCOMING, ONCOMING])


def test_two_obstacle_slots_avoid_both():
    p = make(max_obstacles=2)
    obs = [ObstacleState(X=30.0, Y=0.0, vx=0.0, vy=0.0), ObstacleState(X=45.0, Y=3.5, vx=-5.0,
                                                                         vy=0.0)]
    plan = p.solve(AV, obs, v_ref=20.0)
    assert plan.success and plan.slack.shape == (20, 2)
    assert min(min_distance(ob, plan) for ob in obs) >= 2.0 - 0.02


def test_obstacle_prediction_constant_speed_and_yaw_rate():
    t = np.linspace(0.0, 2.0, 21)
    straight = predict_obstacle(ObstacleState(X=10.0, Y=1.0, vx=-5.0, vy=0.5), t)
    np.testing.assert_allclose(straight[:, 0], 10.0 - 5.0 * t)
    np.testing.assert_allclose(straight[:, 1], 1.0 + 0.5 * t)
    w, v = 0.4, 8.0
    turn = predict_obstacle(ObstacleState(X=0.0, Y=0.0, vx=v, vy=0.0, yaw=0.0, yaw_rate=w), t)
    radius = v / w  # circle centred at (0, v/w)
    np.testing.assert_allclose(np.hypot(turn[:, 0], turn[:, 1] - radius), radius, atol=1e-9)
    np.testing.assert_allclose(np.hypot(turn[:, 2], turn[:, 3]), v)
    np.testing.assert_allclose(turn[:, 4], w * t)


def _eval_penalty(pen, x, acc, ob_values, theta=()):
    xs, us = ca.SX.sym("x", 6), ca.SX.sym("u", 2)
    o = ca.SX.sym("o", 6)
    th = ca.SX.sym("th", len(theta))
    ob = ObstacleStage(p=o[0:2], v=o[2:4], yaw=o[4], active=o[5])
    f = ca.Function("f", [xs, us, o, th], [pen.build(xs, us, [ob], th)])
    return float(f(x, acc, ob_values, list(theta)))


def test_gaussian_penalty_peaks_at_the_obstacle_and_vanishes_when_inactive():
    pen = GaussianPenalty(amplitude=2.0)
    assert isinstance(pen, StagePenalty) and isinstance(NoPenalty(), StagePenalty)
    x = [5.0, 1.0, 20.0, 0.0, 0.0, 0.0]
    assert _eval_penalty(pen, x, [0, 0], [5.0, 1.0, -5.0, 0.0, 0.0, 1.0]) == pytest.approx(2.0)
    assert _eval_penalty(pen, x, [0, 0], [5.0, 1.0, -5.0, 0.0, 0.0, 0.0]) == 0.0
    far = _eval_penalty(pen, x, [0, 0], [5.0, 1.0 + 3 * pen.sigma_y, -5.0, 0.0, 0.0, 1.0])
    assert far < 1e-10


def test_stability_states_are_the_course_rate_and_steady_state_sideslip():
    xs, us = ca.SX.sym("x", 6), ca.SX.sym("u", 2)
    f = ca.Function("f", [xs, us], list(stability_states_sx(xs, us, VEH, v_guard=1e-9)))
    v, a_lat = 20.0, 3.0  # pure lateral acceleration on a straight course
    v_x, v_y, r = (float(z) for z in f([0, 0, v, 0, 0, 0], [0.0, a_lat]))
    assert r == pytest.approx(a_lat / v) and v_x == pytest.approx(v)
    L = VEH.wheelbase
    expected = (VEH.b - VEH.mass * VEH.a * v**2 / (L * VEH.cornering_stiffness_rear)) * r
    assert v_y == pytest.approx(expected)


def test_pfr_penalty_plans_a_safe_swerve_and_vanishes_before_detection():
    fields = pytest.importorskip("pfr_mujoco.planning.fields")
    from pfr_mujoco.planning.penalties import PFRPenalty

    env = Envelope.from_vehicle(VEH, mu=MU)
    pen = PFRPenalty(fields.FieldParams(), envelope=env, vehicle=VEH)
    p = make(penalty=pen)
    plan = p.solve(AV, [ONCOMING], v_ref=20.0, c0=0.5)
    assert plan.success, plan.status
    assert np.max(np.abs(plan.Y)) > 1.0
    assert min_distance(ONCOMING, plan) >= 2.0 - 0.02
    assert_physical(plan, p.params)
    # the field is nonzero on the collision course, zero when the obstacle is inactive
    x = [0.0, 0.0, 20.0, 0.0, 0.0, 0.0]
    assert _eval_penalty(pen, x, [0, 0], [35.0, 0.0, -5.0, 0.0, math.pi, 1.0], [0.5]) > 0
    assert _eval_penalty(pen, x, [0, 2.0], [35.0, 0.0, -5.0, 0.0, math.pi, 0.0], [0.5]) == 0.0
    idle = ObstacleState(X=35.0, Y=0.0, vx=-5.0, vy=0.0, active=False)
    free = make(penalty=NoPenalty()).solve(AV, v_ref=20.0)
    gated = make(penalty=pen).solve(AV, [idle], v_ref=20.0, c0=0.5)
    np.testing.assert_array_equal(free.Y, gated.Y)
    np.testing.assert_array_equal(free.a_x, gated.a_x)


def test_planning_is_deterministic():
    def run():
        p, state, out = make(), np.array(AV), []
        for step in range(5):
            ob = ObstacleState(X=35.0 - 0.5 * step, Y=0.0, vx=-5.0, vy=0.0)
            plan = p.solve(state, [ob], v_ref=20.0)
            out.append(np.r_[plan.X, plan.Y, plan.a_x, plan.a_y])
            state = np.array([plan.X[1], plan.Y[1], plan.Xdot[1], plan.Ydot[1]])
        return np.array(out)

    np.testing.assert_array_equal(run(), run())


@pytest.mark.slow
def test_compiled_solver_is_cached_and_gives_the_same_plan(tmp_path):
    import time

    params = {"jit": True, "jit_cache_dir": str(tmp_path)}
    first = make(**params)
    t0 = time.perf_counter()
    second = make(**params)  # loaded from the cache: no compiler run
    assert time.perf_counter() - t0 < 5.0
    assert len(list(tmp_path.glob("*.casadi"))) == 1
    ref = make().solve(AV, [ONCOMING], v_ref=20.0)
    for p in (first, second):
        plan = p.solve(AV, [ONCOMING], v_ref=20.0)
        assert plan.success
        np.testing.assert_allclose(plan.Y, ref.Y, atol=1e-6)
