"""Vehicle and tyre parameters: the one source for the plant, the envelope, planner and tracker.

Every physical quantity is SI (m, kg, s, N, rad). The MuJoCo model built from these parameters
mirrors them into its ``<custom>`` numeric fields so a compiled model describes itself.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

G = 9.81
"""Gravitational acceleration [m/s^2]."""

TYRE_LAWS = ("fiala", "linear", "pacejka")

SURFACES = {"dry": 0.85, "wet": 0.5, "snow": 0.25, "ice": 0.1}
"""Named road-friction presets (tyre-road mu) accepted wherever a command takes ``--mu``."""


def parse_mu(text: str) -> float:
    """A friction coefficient from a number or a preset name (dry, wet, snow, ice)."""
    key = str(text).strip().lower()
    if key in SURFACES:
        return SURFACES[key]
    try:
        value = float(key)
    except ValueError:
        raise ParameterError(
            f"mu must be a number in (0, 2] or one of {', '.join(SURFACES)}, got {text!r}"
        ) from None
    return validate_mu(value)


class ParameterError(ValueError):
    """A physical parameter is out of its valid range. The message names the parameter."""


@dataclass(frozen=True)
class TyreParams:
    """Tyre law parameters (per tyre).

    The cornering stiffness of each tyre is ``C_i = C_axle / 2 * (Fz / Fz0)**load_exponent`` with
    ``Fz0`` the static load of that tyre; with ``load_exponent = 1`` the saturation slip angle of a
    Fiala tyre does not depend on load, so the envelope's ``alpha_sat`` holds at every wheel.
    """

    law: str = "fiala"
    """Tyre law: "fiala" (brush, combined slip, friction circle), "linear" or "pacejka"."""
    longitudinal_stiffness: float = 150_000.0
    """Longitudinal slip stiffness per tyre at static load [N per unit slip]."""
    load_exponent: float = 1.0
    """Exponent of the load dependence of the slip stiffnesses [-]."""
    pacejka_b: float = 10.0
    """Pacejka stiffness factor B (overridden to match C_alpha when 0) [-]."""
    pacejka_c: float = 1.9
    """Pacejka shape factor C [-]."""
    pacejka_e: float = 0.97
    """Pacejka curvature factor E [-]."""
    v_low: float = 0.5
    """Velocity floor of the slip definitions [m/s]."""


@dataclass(frozen=True)
class VehicleParams:
    """A D-class sedan by default (ISO 8855 axes: x forward, y left, z up)."""

    mass: float = 1700.0
    """Total mass including unsprung masses [kg]."""
    yaw_inertia: float = 2800.0
    """Total yaw moment of inertia about the CG [kg m^2]."""
    roll_inertia: float = 600.0
    """Sprung-mass roll inertia about its CG [kg m^2]."""
    pitch_inertia: float = 2600.0
    """Sprung-mass pitch inertia about its CG [kg m^2]."""
    a: float = 1.15
    """CG to front axle [m]."""
    b: float = 1.55
    """CG to rear axle [m]."""
    track: float = 1.6
    """Track width, front and rear [m]."""
    cg_height: float = 0.5
    """Height of the total CG above ground at static equilibrium [m]."""
    wheel_radius: float = 0.33
    """Loaded tyre radius [m]."""
    wheel_mass: float = 40.0
    """Unsprung mass per corner (wheel, tyre, upright) [kg]."""
    wheel_spin_inertia: float = 1.2
    """Spin inertia of one wheel [kg m^2]."""
    cornering_stiffness_front: float = 100_000.0
    """Front axle cornering stiffness (both tyres) [N/rad]."""
    cornering_stiffness_rear: float = 120_000.0
    """Rear axle cornering stiffness (both tyres) [N/rad]."""
    roll_stiffness: float = 95_000.0
    """Total roll stiffness of the suspension [N m/rad]."""
    roll_stiffness_front_share: float = 0.55
    """Front share of the roll stiffness [-]."""
    damping_ratio: float = 0.35
    """Suspension damping ratio of each corner [-]."""
    length: float = 4.8
    """Body length [m]."""
    width: float = 1.85
    """Body width [m]."""
    front_overhang: float = 0.95
    """Front bumper ahead of the front axle [m]."""
    steer_ratio: float = 16.0
    """Steering-wheel angle per road-wheel angle [-]."""
    max_steer: float = math.radians(30.0)
    """Road-wheel steer limit [rad]."""
    max_steer_rate: float = math.radians(60.0)
    """Road-wheel steer-rate limit [rad/s]."""
    steer_servo_kp: float = 2.0e5
    """Steering position-servo stiffness [N m/rad]."""
    max_drive_torque: float = 4000.0
    """Total drive torque limit at the wheels [N m]."""
    max_brake_torque: float = 12_000.0
    """Total brake torque limit at the wheels [N m]."""
    drive_front_share: float = 0.0
    """Front share of the drive torque (0 = rear-wheel drive) [-]."""
    brake_front_share: float = 0.65
    """Front share of the brake torque [-]."""
    drag_area: float = 0.65
    """Aerodynamic drag coefficient times frontal area [m^2]."""
    air_density: float = 1.2
    """Air density [kg/m^3]."""
    tyre: TyreParams = field(default_factory=TyreParams)

    # ---- derived quantities -------------------------------------------------------------
    @property
    def wheelbase(self) -> float:
        """Wheelbase L = a + b [m]."""
        return self.a + self.b

    @property
    def rear_overhang(self) -> float:
        """Rear bumper behind the rear axle [m]."""
        return self.length - self.front_overhang - self.wheelbase

    @property
    def static_axle_loads(self) -> tuple[float, float]:
        """Static front and rear axle loads (F_zf, F_zr) [N]."""
        w = self.mass * G
        return w * self.b / self.wheelbase, w * self.a / self.wheelbase

    @property
    def understeer_gradient(self) -> float:
        """Linear single-track understeer gradient K [rad/(m/s^2)]."""
        return (self.mass / self.wheelbase) * (
            self.b / self.cornering_stiffness_front - self.a / self.cornering_stiffness_rear
        )

    def yaw_rate_gain(self, v_x: float) -> float:
        """Steady-state yaw-rate gain r/delta of the linear single-track model [1/s]."""
        return v_x / (self.wheelbase + self.understeer_gradient * v_x**2)

    def replace(self, **changes) -> VehicleParams:
        """A copy with some fields changed (validated)."""
        out = dataclasses.replace(self, **changes)
        out.validate()
        return out

    def validate(self) -> None:
        """Raise :class:`ParameterError` naming the first bad parameter."""
        positive = (
            "mass", "yaw_inertia", "roll_inertia", "pitch_inertia", "a", "b", "track",
            "cg_height", "wheel_radius", "wheel_mass", "wheel_spin_inertia",
            "cornering_stiffness_front", "cornering_stiffness_rear", "roll_stiffness",
            "damping_ratio", "length", "width", "steer_ratio", "max_steer", "max_steer_rate",
            "steer_servo_kp",
        )
        for name in positive:
            value = getattr(self, name)
            if not math.isfinite(value) or value <= 0:
                raise ParameterError(f"vehicle.{name} must be a finite number > 0, got {value!r}")
        for name in ("roll_stiffness_front_share", "drive_front_share", "brake_front_share"):
            value = getattr(self, name)
            if not (0.0 <= value <= 1.0):
                raise ParameterError(f"vehicle.{name} must be in [0, 1], got {value!r}")
        if 4 * self.wheel_mass >= self.mass:
            raise ParameterError(
                f"vehicle.wheel_mass: four unsprung masses ({4 * self.wheel_mass} kg) must be "
                f"lighter than vehicle.mass ({self.mass} kg)"
            )
        if self.cg_height <= self.wheel_radius * 0.5:
            raise ParameterError("vehicle.cg_height must exceed half the wheel radius")
        if self.rear_overhang <= 0:
            raise ParameterError("vehicle.length is too short for the wheelbase and front overhang")
        if self.tyre.law not in TYRE_LAWS:
            raise ParameterError(f"vehicle.tyre.law must be one of {TYRE_LAWS}, got {self.tyre.law!r}")
        for name in ("longitudinal_stiffness", "v_low"):
            value = getattr(self.tyre, name)
            if not math.isfinite(value) or value <= 0:
                raise ParameterError(f"vehicle.tyre.{name} must be a finite number > 0, got {value!r}")

    def to_dict(self) -> dict:
        """Plain dict of every parameter (nested tyre dict)."""
        return dataclasses.asdict(self)

    def summary_json(self, mu: float) -> dict:
        """The parameter set in SI as printed by ``pfr-mujoco vehicle --json``."""
        fzf, fzr = self.static_axle_loads
        return {
            "mass_kg": self.mass,
            "yaw_inertia_kgm2": self.yaw_inertia,
            "a_m": self.a,
            "b_m": self.b,
            "wheelbase_m": self.wheelbase,
            "track_m": self.track,
            "cg_height_m": self.cg_height,
            "wheel_radius_m": self.wheel_radius,
            "cornering_stiffness_front_npr": self.cornering_stiffness_front,
            "cornering_stiffness_rear_npr": self.cornering_stiffness_rear,
            "static_load_front_n": fzf,
            "static_load_rear_n": fzr,
            "understeer_gradient_radpmps2": self.understeer_gradient,
            "understeer_gradient_degpg": math.degrees(self.understeer_gradient * G),
            "steer_ratio": self.steer_ratio,
            "max_steer_rad": self.max_steer,
            "length_m": self.length,
            "width_m": self.width,
            "tyre_law": self.tyre.law,
            "mu": mu,
        }


def validate_mu(mu: float, *, name: str = "mu") -> float:
    """Check a friction coefficient: finite, > 0 and <= 2."""
    if not isinstance(mu, (int, float)) or not math.isfinite(mu) or mu <= 0 or mu > 2:
        raise ParameterError(f"{name} must be a finite number in (0, 2], got {mu!r}")
    return float(mu)
