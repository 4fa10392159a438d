"""Scenarios: typed, frozen objects loaded strictly from TOML files.

A scenario file is data (see ``scenarios/*.toml`` and the README): a straight road, the ego car, one
obstacle vehicle with a scripted motion, perception, the simulation clock and the checks. Every key
has a documented default, except ``format_version`` and ``name`` which a file must state. The
generic loading rules (unknown keys, types, NaN/inf, every problem reported together) are in
:mod:`pfr_mujoco.config_schema`.

Frame and sign conventions (ISO 8855, global frame): X along the road in the ego's direction of
travel, Y to the left; the ego lane is centred on Y = 0 and lane ``i`` on ``Y = i * lane_width``.
An obstacle's velocity along X is ``obstacle.speed``: positive drives the same way as the ego,
negative is oncoming (it moves towards -X).

To add a section typed by another module's frozen dataclass (planner, tracker, field parameters),
add one field to :class:`Scenario`, e.g. ``planner: PlannerParams = param(PlannerParams())``; its
``validate()`` method, if any, is called and its errors are reported at ``planner.*``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pfr_mujoco.config_schema import (
    FieldError,
    ScenarioError,
    check_schema,
    from_dict,
    param,
    parse_toml,
    to_plain,
    to_toml,
)
from pfr_mujoco.config_schema import apply_overrides as _apply_overrides
from pfr_mujoco.vehicle import G, VehicleParams

__all__ = [
    "FORMAT_VERSION", "FieldError", "ScenarioError", "RoadParams", "EgoParams", "LaneChange",
    "SpeedChange", "ObstacleParams", "PerceptionParams", "SimParams", "CheckParams", "Scenario",
    "apply_overrides", "load_scenario", "loads_scenario", "dump_scenario", "scenario_to_dict",
    "feasibility", "LANE_MARGIN", "REACTION_TIME",
]

FORMAT_VERSION = 1
"""The scenario format this code reads."""

LANE_MARGIN = 0.2
"""A lane must be at least this much wider than the ego vehicle [m]."""

REACTION_TIME = 0.1
"""Reaction time in the feasibility stop distance: one planner period [s]."""

RATE_TOLERANCE = 1e-9
"""Relative tolerance of "is an integer multiple of" for the clock rates [-]."""


@dataclass(frozen=True)
class RoadParams:
    """A straight road of parallel lanes along X; the ego lane is lane 0, centred on Y = 0."""

    lane_width: float = param(3.5, gt=0)
    """Width of every lane [m]."""
    n_lanes: int = param(2, ge=1)
    """Number of lanes; lane i is centred on Y = i * lane_width (lane 1 is left of the ego) [-]."""
    length: float = param(400.0, gt=0)
    """Length of the road [m]."""
    x_start: float = -20.0
    """X of the road's start, behind the ego [m]."""
    edge_margin: float = param(0.2, ge=0)
    """Clearance the ego body keeps from the road edges (planner road constraint) [m]."""

    @property
    def y_right(self) -> float:
        """Y of the right road edge [m]."""
        return -0.5 * self.lane_width

    @property
    def y_left(self) -> float:
        """Y of the left road edge [m]."""
        return (self.n_lanes - 0.5) * self.lane_width

    @property
    def x_end(self) -> float:
        """X of the road's end [m]."""
        return self.x_start + self.length


@dataclass(frozen=True)
class EgoParams:
    """The ego (autonomous) vehicle's initial state and reference; its body is ``vehicle``."""

    speed: float = param(15.0, ge=0)
    """Initial speed, also the reference speed [m/s]."""
    x0: float = 0.0
    """Initial X of the CG [m]."""
    y0: float = 0.0
    """Initial Y of the CG (0 = ego lane centre, also the reference path Y_ref) [m]."""


@dataclass(frozen=True)
class LaneChange:
    """A scripted lateral move of the obstacle from ``obstacle.y0`` (a cosine blend of Y)."""

    start_time: float = param(ge=0)
    """Simulation time the move starts [s]."""
    duration: float = param(gt=0)
    """Duration of the move [s]."""
    target_y: float = param()
    """Y of the obstacle's centre at the end of the move [m]."""


@dataclass(frozen=True)
class SpeedChange:
    """A scripted change of the obstacle's X velocity (a linear ramp, signed like its speed)."""

    start_time: float = param(ge=0)
    """Simulation time the change starts [s]."""
    duration: float = param(gt=0)
    """Duration of the change [s]."""
    target_speed: float = param()
    """Velocity along X at the end of the change (negative = oncoming) [m/s]."""


@dataclass(frozen=True)
class ObstacleParams:
    """One obstacle vehicle: a box aligned with the road, moving along its scripted profile.

    The motion itself (``plant.obstacle.ObstacleProfile``) is the plant's; an oncoming obstacle
    heads towards -X (yaw pi).
    """

    kind: Literal["vehicle"] = "vehicle"
    """What the obstacle is; only "vehicle" for now [-]."""
    x0: float = 100.0
    """Initial X of the box centre [m]."""
    y0: float = 0.0
    """Initial Y of the box centre [m]."""
    speed: float = 5.0
    """Initial velocity along X: > 0 same direction as the ego, < 0 oncoming [m/s]."""
    length: float = param(4.8, gt=0)
    """Box length [m]."""
    width: float = param(1.85, gt=0)
    """Box width [m]."""
    lane_change: LaneChange | None = None
    """Optional scripted lane change; absent = none."""
    speed_change: SpeedChange | None = None
    """Optional scripted speed change; absent = none."""


@dataclass(frozen=True)
class PerceptionParams:
    """What the planner sees of the obstacle: nothing until it is within the trigger distance."""

    trigger_distance: float = param(50.0, gt=0)
    """d_t: the obstacle is perceived once its centre is this close to the ego CG [m]."""
    position_noise_std: float = param(0.0, ge=0)
    """Standard deviation of the measured obstacle position, per axis (0 = exact) [m]."""
    velocity_noise_std: float = param(0.0, ge=0)
    """Standard deviation of the measured obstacle velocity, per axis (0 = exact) [m/s]."""


def _is_multiple(a: float, b: float) -> bool:
    """True if ``a`` is n * ``b`` for an integer n >= 1, within :data:`RATE_TOLERANCE` of a."""
    ratio = a / b
    if not math.isfinite(ratio) or ratio < 0.5:
        return False
    n = round(ratio)
    return abs(a - n * b) <= RATE_TOLERANCE * a


@dataclass(frozen=True)
class SimParams:
    """The clock: the loop runs the physics, tracker and planner at these periods."""

    duration: float = param(15.0, gt=0)
    """Simulated time of the run [s]."""
    physics_dt: float = param(0.001, gt=0, le=0.005)
    """MuJoCo time step [s]."""
    tracker_dt: float = param(0.05, gt=0)
    """Tracking-controller period, an integer multiple of physics_dt [s]."""
    planner_dt: float = param(0.1, gt=0)
    """Planner period, an integer multiple of tracker_dt [s]."""

    @property
    def physics_steps_per_tracker(self) -> int:
        """Physics steps per tracker step [-]."""
        return round(self.tracker_dt / self.physics_dt)

    @property
    def tracker_steps_per_planner(self) -> int:
        """Tracker steps per planner step [-]."""
        return round(self.planner_dt / self.tracker_dt)

    def validate(self) -> None:
        """Raise :class:`ScenarioError` if the periods do not divide each other exactly."""
        errors = []
        pairs = (("tracker_dt", "physics_dt"), ("planner_dt", "tracker_dt"))
        for slow, fast in pairs:
            a, b = getattr(self, slow), getattr(self, fast)
            if a > 0 and b > 0 and not _is_multiple(a, b):
                errors.append(FieldError(
                    f"sim.{slow}", f"{a!r} is not a multiple of sim.{fast} {b!r}"))
        if errors:
            raise ScenarioError(errors)


@dataclass(frozen=True)
class CheckParams:
    """Pass/fail thresholds of the verdict."""

    safe_distance: float = param(2.0, gt=0)
    """R: minimum allowed centre distance between ego and obstacle [m]."""
    rho_limit: float = param(1.0, gt=0)
    """Envelope index above which the ego is outside the stable-handling envelope [-]."""


@dataclass(frozen=True)
class Scenario:
    """A whole test scenario, as read from a TOML file."""

    format_version: int = param(FORMAT_VERSION, choices=(FORMAT_VERSION,), required=True)
    """Version of the scenario format; must be 1 and must be present [-]."""
    name: str = param("unnamed", required=True)
    """Short name, used in verdicts and recordings; must be present [-]."""
    description: str = ""
    """Free text [-]."""
    reconstructed: bool = False
    """True if the values were reconstructed by us, not taken from the paper [-]."""
    seed: int = param(0, ge=0, lt=2**63)
    """Seed of every random draw in the run (perception noise) [-]."""
    mu: float = param(0.85, gt=0, le=2)
    """Tyre-road friction coefficient [-]."""
    road: RoadParams = param(RoadParams())
    ego: EgoParams = param(EgoParams())
    obstacle: ObstacleParams = param(ObstacleParams())
    perception: PerceptionParams = param(PerceptionParams())
    sim: SimParams = param(SimParams())
    checks: CheckParams = param(CheckParams())
    vehicle: VehicleParams = param(VehicleParams())

    def validate(self) -> None:
        """Raise :class:`ScenarioError` listing every cross-section problem (geometry, road)."""
        errors = []
        road, ego, obs, car = self.road, self.ego, self.obstacle, self.vehicle
        if road.lane_width < car.width + LANE_MARGIN:
            errors.append(FieldError("road.lane_width", (
                f"{road.lane_width!r} m is narrower than the vehicle width {car.width!r} m "
                f"+ {LANE_MARGIN} m")))
        ego_x = (ego.x0 - car.b - car.rear_overhang, ego.x0 + car.a + car.front_overhang)
        ego_y = (ego.y0 - car.width / 2, ego.y0 + car.width / 2)
        obs_x = (obs.x0 - obs.length / 2, obs.x0 + obs.length / 2)
        obs_y = (obs.y0 - obs.width / 2, obs.y0 + obs.width / 2)
        if ego_x[0] < obs_x[1] and obs_x[0] < ego_x[1] and ego_y[0] < obs_y[1] \
                and obs_y[0] < ego_y[1]:
            errors.append(FieldError("obstacle.x0", (
                f"obstacle starts inside the ego vehicle (obstacle X {obs_x[0]:g}..{obs_x[1]:g} m, "
                f"Y {obs_y[0]:g}..{obs_y[1]:g} m; ego X {ego_x[0]:g}..{ego_x[1]:g} m, "
                f"Y {ego_y[0]:g}..{ego_y[1]:g} m)")))
        if ego_y[0] < road.y_right or ego_y[1] > road.y_left:
            errors.append(FieldError("ego.y0", (
                f"the ego body (Y {ego_y[0]:g}..{ego_y[1]:g} m) starts off the road "
                f"(Y {road.y_right:g}..{road.y_left:g} m)")))
        if ego_x[0] < road.x_start:
            errors.append(FieldError("ego.x0", (
                f"the ego's rear ({ego_x[0]:g} m) starts behind the road start "
                f"road.x_start {road.x_start:g} m")))
        travel = ego.speed * self.sim.duration
        if ego_x[1] + travel > road.x_end:
            errors.append(FieldError("sim.duration", (
                f"at ego.speed {ego.speed:g} m/s the ego drives {travel:g} m in "
                f"{self.sim.duration:g} s, past the road end at X = {road.x_end:g} m "
                "(road.length)")))
        if errors:
            raise ScenarioError(errors)


check_schema(Scenario)  # an unsupported field type is a programming error: fail at import


# ---- loading and writing ----------------------------------------------------------------------

def apply_overrides(raw: dict[str, Any], overrides: Iterable[str]) -> dict[str, Any]:
    """A copy of the raw scenario dict with ``--set`` style overrides applied.

    Args:
        raw: The parsed TOML document (not modified).
        overrides: Flat dotted ``key=value`` strings (``"ego.speed=25"``, ``"mu=0.4"``); the value
            is parsed as a TOML value (``25`` int, ``0.4`` float, ``true``, ``"abc"``; an unquoted
            word that is not TOML is taken as a string).

    Returns:
        The new raw dict, to be loaded (and so validated) like a file.

    Raises:
        ScenarioError: An override is malformed or names a key the scenario format does not have.
    """
    return _apply_overrides(raw, overrides, Scenario)


def loads_scenario(text: str, overrides: Iterable[str] = (), *,
                   source: str = "<string>") -> Scenario:
    """Parse, override and validate scenario TOML text.

    Args:
        text: The TOML document.
        overrides: ``key=value`` overrides, applied before validation.
        source: Name of the input in syntax-error messages.

    Returns:
        The scenario.

    Raises:
        ScenarioError: Every problem found, each naming its field path.
    """
    raw = parse_toml(text, source=source)
    raw = apply_overrides(raw, overrides)
    return from_dict(Scenario, raw, source=source)


def load_scenario(path: str | Path, overrides: Iterable[str] = ()) -> Scenario:
    """Read, override and validate a scenario file.

    Args:
        path: The TOML file.
        overrides: ``key=value`` overrides, applied before validation.

    Returns:
        The scenario.

    Raises:
        ScenarioError: The file cannot be read or parsed (path = the file name), or every
            problem found in it.
    """
    source = str(path)
    try:
        text = Path(path).read_bytes().decode("utf-8")
    except OSError as exc:
        raise ScenarioError([FieldError(source, f"cannot read: {exc.strerror or exc}")],
                            source=source) from None
    except UnicodeDecodeError as exc:
        raise ScenarioError([FieldError(source, f"invalid TOML: not UTF-8 ({exc.reason} at byte "
                                                f"{exc.start})")], source=source) from None
    return loads_scenario(text, overrides, source=source)


def dump_scenario(scenario: Scenario, *, comments: bool = True) -> str:
    """TOML text of a scenario, every key written; ``loads_scenario`` reads it back equal."""
    return to_toml(scenario, comments=comments)


def scenario_to_dict(scenario: Scenario) -> dict[str, Any]:
    """JSON-ready nested dict of a scenario, for verdicts and recordings."""
    return to_plain(scenario)


# ---- feasibility ------------------------------------------------------------------------------

def _closing_speed(s: Scenario) -> float:
    """Worst-case speed at which the ego closes on the obstacle ahead [m/s] (<= 0: it does not)."""
    speeds = [s.obstacle.speed]
    if s.obstacle.speed_change is not None:
        speeds.append(s.obstacle.speed_change.target_speed)
    return s.ego.speed - min(speeds)


def feasibility(scenario: Scenario, vehicle: VehicleParams | None = None) -> list[str]:
    """Warnings for a scenario no planner could survive, so it is not blamed on the planner.

    With ``v_c`` the worst-case closing speed, ``a = mu g`` and ``dy`` the lateral offset still
    needed to clear the obstacle's box (obstacle width / 2 + ego width / 2 - the initial offset),
    a collision is unavoidable if the distance available at detection (the trigger distance, or the initial
    gap if shorter) is below both the stop distance ``v_c^2 / (2 a) + v_c * REACTION_TIME`` and
    the swerve distance ``v_c * sqrt(2 dy / a)``.

    Args:
        scenario: A validated scenario.
        vehicle: The ego's parameters (default: ``scenario.vehicle``).

    Returns:
        Messages "path: problem"; empty if the scenario is feasible by this test.
    """
    car = scenario.vehicle if vehicle is None else vehicle
    ego, obs = scenario.ego, scenario.obstacle
    v_c = _closing_speed(scenario)
    gap = obs.x0 - ego.x0
    if gap <= 0 or v_c <= 0:
        return []
    a = scenario.mu * G
    stop = v_c * v_c / (2 * a) + v_c * REACTION_TIME
    # Only physical unavoidability is flagged (the boxes cannot pass); keeping the safe centre
    # distance R on top of that is what the planner is judged on.
    dy = obs.width / 2 + car.width / 2 - abs(obs.y0 - ego.y0)
    swerve = v_c * math.sqrt(2 * dy / a) if dy > 0 else 0.0
    d_t = scenario.perception.trigger_distance
    available, what = (d_t, "perception.trigger_distance") if d_t <= gap else \
        (gap, "obstacle.x0: the initial gap")
    if available < swerve and available < stop:
        return [f"{what}: {available:g} m is shorter than the friction-limited swerve distance "
                f"{swerve:.1f} m and stop distance {stop:.1f} m: "
                "no planner can avoid this obstacle"]
    return []
