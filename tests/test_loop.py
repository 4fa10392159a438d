"""The closed loop: rate bookkeeping, perception, the fallback ladder, determinism."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pfr_mujoco.config import load_scenario
from pfr_mujoco.plant.obstacle import ObstacleState as TrueObstacle
from pfr_mujoco.sim.loop import ClosedLoop, Perception, RateError, step_counts

SHORT = ["sim.duration=2.0"]


def test_step_counts_divide_exactly():
    assert step_counts(0.001, 0.05, 0.1) == (50, 2, 10)
    assert step_counts(0.0005, 0.05, 0.1, 0.01) == (100, 2, 20)
    with pytest.raises(RateError, match="sim.planner_dt"):
        step_counts(0.001, 0.03, 0.1)
    with pytest.raises(RateError, match="sim.tracker_dt"):
        step_counts(0.0015, 0.05, 0.1)


class _Ego:
    def __init__(self, x, y):
        self.x, self.y = x, y


def test_perception_triggers_once_and_latches():
    p = Perception(30.0)
    far = TrueObstacle(x=50.0, y=0.0, yaw=math.pi, vx=-5.0, vy=0.0, yaw_rate=0.0)
    assert p.measure(0.0, _Ego(0.0, 0.0), far) is None and not p.detected
    near = TrueObstacle(x=29.0, y=0.0, yaw=math.pi, vx=-5.0, vy=0.0, yaw_rate=0.0)
    m = p.measure(1.0, _Ego(0.0, 0.0), near)
    assert p.detected and p.detection_time == 1.0 and m.X == 29.0 and m.vx == -5.0
    # once detected it stays measured, even when the distance grows again
    assert p.measure(2.0, _Ego(0.0, 0.0), far) is not None


def test_perception_noise_is_seeded():
    near = TrueObstacle(x=10.0, y=0.0, yaw=0.0, vx=1.0, vy=0.0, yaw_rate=0.0)
    a = [Perception(30.0, pos_std=0.5, seed=7).measure(0.0, _Ego(0, 0), near) for _ in range(2)]
    b = Perception(30.0, pos_std=0.5, seed=8).measure(0.0, _Ego(0, 0), near)
    assert a[0] == a[1] and a[0] != b


class FailingPlanner:
    """Wraps a planner and fails on chosen planning steps: 'nan', 'infeasible' or 'raise'."""

    name = "failing"

    def __init__(self, inner, failures):
        self.inner, self.failures, self.k = inner, failures, -1
        self.mpc = inner.mpc

    def reset(self):
        self.inner.reset()
        self.k = -1

    def plan(self, ego, obstacle, **kw):
        import dataclasses

        self.k += 1
        plan, info = self.inner.plan(ego, obstacle, **kw)
        mode = self.failures.get(self.k)
        if mode == "raise":
            raise RuntimeError("injected solver exception")
        if mode == "nan":
            return dataclasses.replace(plan, X=plan.X * np.nan), info
        if mode == "infeasible":
            return dataclasses.replace(plan, success=False, status="infeasible (injected)"), info
        return plan, info


def _loop(overrides=SHORT, planner="pfr"):
    sc = load_scenario("scenarios/paper_test2.toml", overrides)
    return ClosedLoop(sc, planner=planner)


def test_fallback_ladder_keeps_commands_finite_and_brakes():
    loop = _loop(["sim.duration=2.0"])
    modes = ("nan", "infeasible", "raise")
    fails = {k: modes[k % 3] for k in range(3, 12)}  # 9 consecutive failures from step 3
    loop.planner = FailingPlanner(loop.planner, fails)
    out = loop.run()
    tr = out.trace
    assert out.fault is None
    src = tr.plan_source
    assert src[3:6] == ["shifted"] * 3 and src[6:12] == ["braking"] * 6
    assert all(s == "mpc" for s in src[12:]), src
    fb = [e for e in tr.events if e[1] == "fallback"]
    assert len(fb) == 9
    s = tr.samples
    v = loop.scenario.vehicle
    assert np.isfinite(s["steer_cmd"]).all() and np.isfinite(s["wheel_torque"]).all()
    assert np.max(np.abs(s["steer_cmd"])) <= v.max_steer + 1e-12
    assert np.max(s["wheel_torque"]) <= v.max_drive_torque
    assert np.min(s["wheel_torque"]) >= -v.max_brake_torque
    # the braking plan really brakes: the car slows while it is in force
    t_brake = tr.planner["t"][6]
    t_back = tr.planner["t"][12]
    sel = (s["t"] > t_brake + 0.1) & (s["t"] < t_back)
    assert np.min(s["wheel_torque"][sel]) < 0.0
    assert s["speed"][sel][-1] < s["speed"][sel][0] - 0.5


def test_two_runs_give_identical_traces():
    a = _loop().run().trace
    b = _loop().run().trace
    assert a.equals(b)


def test_short_scenario_through_the_real_loop_passes():
    from pfr_mujoco.checks import verdict_from_trace

    sc = load_scenario("scenarios/paper_test1.toml", ["sim.duration=8.0", "obstacle.x0=60"])
    out = ClosedLoop(sc).run()
    v = verdict_from_trace(out.trace, safe_distance=sc.checks.safe_distance)
    assert out.fault is None
    assert v["detection_time_s"] is not None
    assert v["fallback_steps"] == 0
    assert v["status"] == "PASS", v
    assert v["min_distance_m"] > 2.0


def test_a_collision_ends_the_run_shortly_after_and_is_the_verdict():
    from pfr_mujoco.checks import verdict_from_trace

    # The planner never sees the oncoming car (1 m trigger distance): a head-on crash.
    sc = load_scenario("scenarios/paper_test2.toml", ["perception.trigger_distance=1.0"])
    out = ClosedLoop(sc).run()
    tr = out.trace
    assert out.fault is None
    t_hit = next(e[0] for e in tr.events if e[1] == "collision")
    assert tr.samples["t"][-1] <= t_hit + 0.25 + 0.06
    v = verdict_from_trace(tr, safe_distance=sc.checks.safe_distance)
    assert v["status"] == "COLLISION" and v["collided"] and v["min_clearance_m"] == 0.0


@settings(max_examples=4, deadline=None)
@given(st.dictionaries(st.integers(0, 14), st.sampled_from(["nan", "infeasible", "raise"]),
                       max_size=8))
def test_random_solver_faults_keep_commands_finite_and_bounded(failures):
    loop = _loop(["sim.duration=1.5"])
    loop.planner = FailingPlanner(loop.planner, failures)
    out = loop.run()
    s = out.trace.samples
    v = loop.scenario.vehicle
    assert out.fault is None
    assert np.isfinite(s["steer_cmd"]).all() and np.isfinite(s["wheel_torque"]).all()
    assert np.max(np.abs(s["steer_cmd"])) <= v.max_steer + 1e-12
    assert -v.max_brake_torque <= np.min(s["wheel_torque"])
    assert np.max(s["wheel_torque"]) <= v.max_drive_torque
    # every injected failure is a fallback step, and 4+ in a row reach the braking plan
    src = out.trace.plan_source
    for k in failures:
        assert src[k] in ("shifted", "braking")
    run = 0
    for k, source in enumerate(src):
        run = run + 1 if k in failures else 0
        if run > 3:
            assert source == "braking"


def test_a_reused_loop_repeats_its_run_bit_for_bit():
    """Reset really resets: plant, tracker (a fresh OSQP workspace), planner, speed loop."""
    loop = _loop(["sim.duration=1.5"])
    a = loop.run().trace
    b = loop.run().trace
    assert a.equals(b)
