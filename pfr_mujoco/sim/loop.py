"""The closed loop: the one module that owns the clock.

Physics every ``physics_dt`` (1 ms), the tracker every ``tracker_dt`` (50 ms), the planner every
``planner_dt`` (100 ms), the trace sampled every ``record_dt`` (10 ms). The integer counts are
computed once and checked. Planner failures go down a fallback ladder (shifted previous plan for
up to ``max_shifted`` steps, then friction-limited braking); each fallback is an event.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..config import Scenario
from ..control.speed import SpeedController
from ..control.tracker import PathTracker, ReferencePath, TrackerParams
from ..envelope import Envelope
from ..planning.mpc import ObstacleState, Plan, PlannerParams, braking_plan, shifted
from ..planning.pfr import EgoGlobal, make_planner
from ..plant.model import ObstacleGeometry, RoadGeometry
from ..plant.obstacle import ObstacleProfile
from ..plant.plant import Plant, SimulationDiverged, VehicleState
from .trace import Trace

MAX_SHIFTED = 3
"""Planning steps served by the shifted previous plan before the loop brakes [-]."""
RECORD_DT = 0.01
"""Trace sampling interval of the vehicle state [s]."""
POST_COLLISION_TIME = 0.25
"""A run ends this long after the bodies first touch [s]: the obstacle is kinematic (infinite
mass), so what follows a crash is not physical and can make the solver diverge."""


class RateError(ValueError):
    """The loop rates do not divide exactly."""


def step_counts(physics_dt: float, tracker_dt: float, planner_dt: float,
                record_dt: float = RECORD_DT) -> tuple[int, int, int]:
    """(physics steps per tracker step, tracker steps per planner step, physics steps per sample)."""
    def ratio(a: float, b: float, name: str) -> int:
        n = round(a / b)
        if n < 1 or abs(n * b - a) > 1e-9 * a:
            raise RateError(f"{name}: {a} is not an integer multiple of {b}")
        return int(n)

    n_track = ratio(tracker_dt, physics_dt, "sim.tracker_dt")
    n_plan = ratio(planner_dt, tracker_dt, "sim.planner_dt")
    n_sample = ratio(record_dt, physics_dt, "record_dt")
    if n_track % n_sample:
        n_sample = math.gcd(n_track, n_sample)
    return n_track, n_plan, n_sample


@dataclass
class RunOutcome:
    """A finished run: its trace, and a fault status when it did not run to the end."""

    trace: Trace
    fault: str | None = None
    message: str = ""


class _TrackerState:
    """Adapter: plant read-out -> the tracker's VehicleStateLike."""

    __slots__ = ("X", "Y", "yaw", "v_x", "v_y", "r", "steer")

    def __init__(self, st: VehicleState):
        self.X, self.Y, self.yaw = st.x, st.y, st.yaw
        self.v_x, self.v_y, self.r, self.steer = st.vx, st.vy, st.yaw_rate, st.steer


class Perception:
    """The obstacle is unknown until its centre is within the trigger distance of the ego CG;
    then it is measured every planning step (position, velocity, yaw, yaw rate; optional noise)."""

    def __init__(self, trigger_distance: float, *, pos_std: float = 0.0, vel_std: float = 0.0,
                 seed: int = 0):
        self.trigger_distance = trigger_distance
        self.pos_std, self.vel_std = pos_std, vel_std
        self.rng = np.random.default_rng(np.random.SeedSequence(seed))
        self.detected = False
        self.detection_time: float | None = None

    def measure(self, t: float, ego: VehicleState, obs) -> ObstacleState | None:
        if obs is None:
            return None
        if not self.detected and math.hypot(obs.x - ego.x, obs.y - ego.y) <= self.trigger_distance:
            self.detected = True
            self.detection_time = t
        if not self.detected:
            return None
        n = self.rng.standard_normal(4) if (self.pos_std > 0 or self.vel_std > 0) else np.zeros(4)
        return ObstacleState(X=obs.x + self.pos_std * n[0], Y=obs.y + self.pos_std * n[1],
                             vx=obs.vx + self.vel_std * n[2], vy=obs.vy + self.vel_std * n[3],
                             yaw=obs.yaw, yaw_rate=obs.yaw_rate, active=True)


def build_plant(sc: Scenario) -> Plant:
    """The MuJoCo plant of a scenario."""
    ob = sc.obstacle
    kw = {}
    if ob.speed_change is not None:
        kw.update(speed_change_start=ob.speed_change.start_time,
                  speed_change_duration=ob.speed_change.duration,
                  target_speed=ob.speed_change.target_speed)
    if ob.lane_change is not None:
        kw.update(lane_change_start=ob.lane_change.start_time,
                  lane_change_duration=ob.lane_change.duration, target_y=ob.lane_change.target_y)
    profile = ObstacleProfile(x0=ob.x0, y0=ob.y0, speed=ob.speed, **kw)
    road = RoadGeometry(length=sc.road.length, x_start=sc.road.x_start,
                        lane_width=sc.road.lane_width, n_lanes=sc.road.n_lanes)
    return Plant(sc.vehicle, mu=sc.mu, timestep=sc.sim.physics_dt, road=road,
                 obstacle=ObstacleGeometry(length=ob.length, width=ob.width),
                 obstacle_profile=profile, ego_pose=(sc.ego.x0, sc.ego.y0, 0.0),
                 ego_speed=sc.ego.speed)


class ClosedLoop:
    """Plant + perception + planner + tracker + speed loop for one scenario.

    Args:
        scenario: a validated scenario.
        planner: a planner name (see :func:`~pfr_mujoco.planning.pfr.make_planner`) or a planning
            module object with ``plan(ego, obstacle, v_ref=, y_ref=, road=)``.
        tracker_params: tracker tuning (defaults when None).
        record_dt: trace sampling interval [s].
    """

    def __init__(self, scenario: Scenario, *, planner="pfr",
                 tracker_params: TrackerParams | None = None, record_dt: float = RECORD_DT):
        sc = self.scenario = scenario
        self.n_track, self.n_plan, self.n_sample = step_counts(
            sc.sim.physics_dt, sc.sim.tracker_dt, sc.sim.planner_dt, record_dt)
        self.plant = build_plant(sc)
        self.envelope = Envelope.from_vehicle(sc.vehicle, mu=sc.mu)
        self.planner = planner if not isinstance(planner, str) else make_planner(
            planner, vehicle=sc.vehicle, mu=sc.mu, envelope=self.envelope,
            obstacle_size=(sc.obstacle.length, sc.obstacle.width))
        self.planner_name = getattr(self.planner, "name", str(planner))
        mpc = getattr(self.planner, "mpc", None)
        self.planner_params = mpc.params if mpc is not None else PlannerParams()
        self.tracker = PathTracker(sc.vehicle, tracker_params)
        self.speed = SpeedController(sc.vehicle)
        # Road edges less the margin; the planner insets them by half the car width itself.
        m = sc.road.edge_margin
        self.road_bounds = (sc.road.y_right + m, sc.road.y_left - m)

    # ---- one planning step with the fallback ladder ---------------------------------------
    def _plan(self, t: float, st: VehicleState, meas: ObstacleState | None, trace: Trace) -> None:
        c, s = math.cos(st.yaw), math.sin(st.yaw)
        ego = EgoGlobal(X=st.x, Y=st.y, Xdot=c * st.vx - s * st.vy, Ydot=s * st.vx + c * st.vy,
                        vx=st.vx, vy=st.vy, r=st.yaw_rate)
        t0 = time.process_time()
        info = None
        try:
            plan, info = self.planner.plan(ego, meas, v_ref=self.scenario.ego.speed, y_ref=0.0,
                                           road=self.road_bounds)
            ok = bool(plan.success) and plan.is_finite()
            reason = "" if ok else f"status {plan.status!r}"
        except Exception as exc:  # a solver may raise anything: it is a failed step, not a crash
            plan, ok, reason = None, False, f"{type(exc).__name__}: {exc}"
        solve_ms = (time.process_time() - t0) * 1e3
        fallback = 0
        if ok:
            self._plan_obj, self._plan_t0, self._fails = plan, t, 0
            source = "mpc"
        else:
            self._fails += 1
            prev = self._plan_obj
            if prev is not None and self._fails <= MAX_SHIFTED and prev.is_finite():
                self._plan_obj = shifted(prev, t - self._plan_t0)
                source, fallback = "shifted", 1
            else:
                state = [ego.X, ego.Y, ego.Xdot, ego.Ydot]
                self._plan_obj = braking_plan(state, self.scenario.mu, self.planner_params)
                source, fallback = "braking", 2
            self._plan_t0 = t
            trace.event(t, "fallback", f"planner failed ({reason}); using the {source} plan")
        p = self._plan_obj
        trace.add("planner", t=t, solve_ms=solve_ms, success=float(ok),
                  iterations=float(getattr(plan, "iterations", 0) if plan is not None else 0),
                  fallback=float(fallback),
                  u_v=info.u_v if info else math.nan, u_s=info.u_s if info else math.nan,
                  c0=info.c0 if info else math.nan, t_c=info.t_c if info else math.nan,
                  rho=info.rho if info else math.nan,
                  cost=float(getattr(plan, "cost", math.nan)) if plan is not None else math.nan)
        trace.plan_source.append(source)
        trace.plan_status.append(plan.status if plan is not None else reason)
        trace.plan_xy.append(np.stack([p.X, p.Y], axis=1))

    def _sample(self, trace: Trace, perception: Perception) -> None:
        st = self.plant.state(wheels=False)
        obs = self.plant.obstacle_state()
        dist, clear = self.plant.clearance(st, obs)
        ttc = math.inf
        if obs is not None:
            c, s = math.cos(st.yaw), math.sin(st.yaw)
            vxg, vyg = c * st.vx - s * st.vy, s * st.vx + c * st.vy
            dx, dy = obs.x - st.x, obs.y - st.y
            closing = (dx * (vxg - obs.vx) + dy * (vyg - obs.vy)) / max(dist, 1e-9)
            if closing > 1e-6:
                ttc = dist / closing
        vx = st.vx
        rho, r_max, beta_max = self.envelope.scalar(vx, st.vy, st.yaw_rate)
        trace.add("samples", t=st.t, x=st.x, y=st.y, yaw=st.yaw, vx=vx, vy=st.vy,
                  yaw_rate=st.yaw_rate, sideslip=st.sideslip, speed=st.speed, ax=st.ax, ay=st.ay,
                  steer=st.steer, steer_cmd=self._steer_cmd, wheel_torque=self._torque,
                  rho=rho, r_max=r_max, beta_max=beta_max,
                  obs_x=obs.x if obs else math.nan, obs_y=obs.y if obs else math.nan,
                  obs_yaw=obs.yaw if obs else math.nan, obs_vx=obs.vx if obs else math.nan,
                  obs_vy=obs.vy if obs else math.nan, distance=dist, clearance=clear, ttc=ttc,
                  detected=float(perception.detected), collided=float(self.plant.collided))

    # ---- the run ----------------------------------------------------------------------------
    def run(self, *, progress: Callable[[float, float], None] | None = None,
            sink=None, seed: int | None = None,
            should_stop: Callable[[], bool] | None = None) -> RunOutcome:
        """Run the scenario to its end (or to a fault / interruption) and return the trace.

        Args:
            progress: called as ``progress(t, duration)`` every planning step.
            sink: a recorder; ``sink.on_plan(trace, i, loop)`` is called after planning step i
                (its row, plan and events are in ``trace``; ``loop`` gives the planner, envelope,
                plant and scenario). Finishing the sink is the caller's job.
            seed: overrides the scenario's seed.
            should_stop: polled every tracker step; True ends the run as INTERRUPTED (the
                runner's Ctrl-C / SIGTERM flag). A KeyboardInterrupt does the same.
        """
        sc = self.scenario
        seed = sc.seed if seed is None else seed
        trace = Trace(meta={"scenario": sc.name, "planner": self.planner_name, "seed": seed,
                            "y_ref": 0.0, "physics_dt": sc.sim.physics_dt,
                            "tracker_dt": sc.sim.tracker_dt, "planner_dt": sc.sim.planner_dt,
                            "safe_distance": sc.checks.safe_distance,
                            "rho_limit": sc.checks.rho_limit})
        perception = Perception(sc.perception.trigger_distance,
                                pos_std=sc.perception.position_noise_std,
                                vel_std=sc.perception.velocity_noise_std, seed=seed)
        self.plant.reset()
        self.tracker.reset()
        self.speed.reset()
        if hasattr(self.planner, "reset"):
            self.planner.reset()
        self._plan_obj: Plan | None = None
        self._plan_t0 = 0.0
        self._fails = 0
        self._steer_cmd, self._torque = 0.0, 0.0
        dt_track = sc.sim.tracker_dt
        n_steps = int(round(sc.sim.duration / dt_track))
        wall0 = time.perf_counter()
        outcome = RunOutcome(trace)
        self._sample(trace, perception)
        try:
            for k in range(n_steps):
                if should_stop is not None and should_stop():
                    raise KeyboardInterrupt
                st = self.plant.state(wheels=False)
                t = st.t
                if k % self.n_plan == 0:
                    meas = perception.measure(t, st, self.plant.obstacle_state())
                    if meas is not None and perception.detection_time == t:
                        trace.event(t, "detection", f"obstacle detected at {st.x:.1f} m")
                    self._plan(t, st, meas, trace)
                    if sink is not None:
                        sink.on_plan(trace, len(trace.plan_xy) - 1, self)
                    if progress is not None:
                        progress(t, sc.sim.duration)
                p = self._plan_obj
                ref = ReferencePath(t=p.t - (t - self._plan_t0), X=p.X, Y=p.Y, course=p.course,
                                    speed=np.hypot(p.Xdot, p.Ydot))
                t0 = time.process_time()
                out = self.tracker.step(_TrackerState(st), ref)
                torque = self.speed.step(st.vx, out.v_ref, out.a_ref, dt_track)
                track_ms = (time.process_time() - t0) * 1e3
                if not (math.isfinite(out.steer_cmd) and math.isfinite(torque)):
                    outcome.fault, outcome.message = "SOLVER_FAILED", (
                        f"non-finite command at t = {t:.3f} s (steer {out.steer_cmd}, torque {torque})")
                    trace.event(t, "fault", outcome.message)
                    break
                self._steer_cmd, self._torque = out.steer_cmd, torque
                trace.add("tracker", t=t, solve_ms=track_ms, status_ok=float(out.ok), e_y=out.e_y,
                          e_psi=out.e_psi, v_ref=out.v_ref, a_x_cmd=out.a_x_cmd,
                          steer_cmd=out.steer_cmd)
                self.plant.set_commands(steer=out.steer_cmd, wheel_torque=torque)
                for _ in range(self.n_track // self.n_sample):
                    self.plant.step(self.n_sample)
                    self._sample(trace, perception)
                if self.plant.collided:
                    if not any(e[1] == "collision" for e in trace.events):
                        trace.event(self.plant.collision_time, "collision", "ego touched the obstacle")
                    if self.plant.time >= self.plant.collision_time + POST_COLLISION_TIME:
                        trace.event(self.plant.time, "end", "run ended after the collision")
                        break
        except SimulationDiverged as exc:
            if any(trace.samples["collided"]):  # after a (finite, sampled) crash into the kinematic
                # obstacle: the end of the run, not a plant fault
                trace.event(exc.time, "end", f"run ended after the collision: {exc}")
            else:
                outcome.fault, outcome.message = "SIM_DIVERGED", str(exc)
                trace.event(exc.time, "fault", str(exc))
        except KeyboardInterrupt:
            outcome.fault, outcome.message = "INTERRUPTED", f"interrupted at t = {self.plant.time:.3f} s"
            trace.event(self.plant.time, "interrupted", outcome.message)
        for w in self.plant.warnings:
            trace.event(self.plant.time, "mujoco_warning", w)
        trace.meta["wall_time_s"] = time.perf_counter() - wall0
        trace.meta["detection_time_s"] = perception.detection_time
        trace.freeze()
        return outcome
