"""Build the MuJoCo testbed model from :class:`VehicleParams` and the assets/testbed.xml template.

The chassis body frame sits on the ground below the vehicle's CG, x forward. Masses are laid out
so that the total CG (sprung + four unsprung corners) is at (0, 0, cg_height) and the total yaw
inertia about it equals ``yaw_inertia``; suspension preloads put the static equilibrium at the
design ride height; the spring rates realise the roll stiffness and its front/rear split.
"""

from __future__ import annotations

import math
import string
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import mujoco

from ..vehicle import G, ParameterError, VehicleParams
from . import names

KNUCKLE_MASS = 1.0
"""Mass of a steering knuckle [kg] (part of the front unsprung mass)."""
WHEEL_SHARE = 0.6
"""Share of the unsprung corner mass carried by the wheel body [-]; the rest is the upright."""
BODY_BOTTOM = 0.25
"""Height of the body box's underside above ground [m]."""
BODY_TOP = 1.45
"""Height of the body box's roof [m]."""
SUSPENSION_TRAVEL = 0.12
"""Bump/rebound travel of each corner to its stop [m]."""
STEER_ARMATURE = 0.5
"""Reflected steering inertia [kg m^2]."""


@dataclass(frozen=True)
class RoadGeometry:
    """Straight road along +X; the ego lane is centred on Y = 0, further lanes to the left."""

    length: float = 600.0
    """Road length [m] (from x_start)."""
    x_start: float = -50.0
    """X of the road's start [m]."""
    lane_width: float = 3.5
    """Lane width [m]."""
    n_lanes: int = 2
    """Number of lanes (ego lane first, then to the left) [-]."""

    @property
    def y_right(self) -> float:
        """Y of the right road edge [m]."""
        return -self.lane_width / 2

    @property
    def y_left(self) -> float:
        """Y of the left road edge [m]."""
        return -self.lane_width / 2 + self.n_lanes * self.lane_width


@dataclass(frozen=True)
class ObstacleGeometry:
    """Box of the obstacle vehicle."""

    length: float = 4.8
    """Length [m]."""
    width: float = 1.85
    """Width [m]."""
    height: float = 1.45
    """Height [m]."""


def template_path() -> Path:
    """Location of the MJCF template (assets/testbed.xml in the source tree or installed data)."""
    here = Path(__file__).resolve().parents[2] / "assets" / "testbed.xml"
    if here.exists():
        return here
    return Path(str(resources.files("pfr_mujoco") / "assets" / "testbed.xml"))  # pragma: no cover


def mass_layout(v: VehicleParams) -> dict:
    """Sprung-mass position and inertia so that the totals match ``v`` (parallel-axis theorem)."""
    mu = v.wheel_mass
    ms = v.mass - 4 * mu
    xs = 2 * mu * (v.b - v.a) / ms
    zs = (v.mass * v.cg_height - 4 * mu * v.wheel_radius) / ms
    corners = [(v.a, v.track / 2), (v.a, -v.track / 2), (-v.b, v.track / 2), (-v.b, -v.track / 2)]
    iz_unsprung = sum(mu * (x * x + y * y) for x, y in corners)
    izz = v.yaw_inertia - ms * xs * xs - iz_unsprung
    if izz <= 0:
        raise ParameterError(
            f"vehicle.yaw_inertia = {v.yaw_inertia} kg m^2 is below what the unsprung masses alone give"
        )
    return {"ms": ms, "xs": xs, "zs": zs, "izz": izz}


def suspension_rates(v: VehicleParams) -> dict:
    """Corner spring rates [N/m], damping [N s/m] and static spring forces [N], front and rear."""
    k_front = 2 * v.roll_stiffness * v.roll_stiffness_front_share / v.track**2
    k_rear = 2 * v.roll_stiffness * (1 - v.roll_stiffness_front_share) / v.track**2
    fzf, fzr = v.static_axle_loads
    out = {}
    for axle, k, fz in (("front", k_front, fzf), ("rear", k_rear, fzr)):
        sprung = fz / 2 / G - v.wheel_mass
        if sprung <= 0:
            raise ParameterError(f"vehicle.wheel_mass leaves no sprung mass on the {axle} axle")
        out[axle] = {
            "k": k,
            "c": 2 * v.damping_ratio * math.sqrt(k * sprung),
            "preload": sprung * G,
        }
    return out


def _fmt(x: float) -> str:
    return repr(float(x))


def _corner_xml(v: VehicleParams, corner: str, front: bool, left: bool, susp: dict) -> str:
    x = v.a if front else -v.b
    y = v.track / 2 if left else -v.track / 2
    s = susp["front" if front else "rear"]
    mw = v.wheel_mass * WHEEL_SHARE
    mu_up = v.wheel_mass - mw - (KNUCKLE_MASS if front else 0.0)
    r = v.wheel_radius
    i_plane = mw * (3 * r * r + 0.2**2) / 12  # a disc-like wheel about a diameter
    wheel = f"""
          <body name="{names.wheel_body(corner)}">
            <joint name="{names.spin_joint(corner)}" type="hinge" axis="0 1 0"/>
            <inertial pos="0 0 0" mass="{_fmt(mw)}"
                      diaginertia="{_fmt(i_plane)} {_fmt(v.wheel_spin_inertia)} {_fmt(i_plane)}"/>
            <geom name="{names.wheel_geom(corner)}" type="sphere" size="{_fmt(r)}" condim="1"
                  friction="0 0 0" contype="2" conaffinity="1" material="tyre"
                  solref="0.01 1"/>
            <site name="hub_{corner}" type="sphere" size="{_fmt(r + 0.05)}" rgba="0 0 0 0"/>
          </body>"""
    if front:
        wheel = f"""
        <body name="knuckle_{corner}">
          <joint name="{names.steer_joint(corner)}" type="hinge" axis="0 0 1"
                 range="{_fmt(-v.max_steer)} {_fmt(v.max_steer)}" armature="{STEER_ARMATURE}"/>
          <inertial pos="0 0 0" mass="{KNUCKLE_MASS}" diaginertia="0.05 0.05 0.05"/>{wheel}
        </body>"""
    return f"""
      <body name="upright_{corner}" pos="{_fmt(x)} {_fmt(y)} {_fmt(r)}">
        <joint name="{names.susp_joint(corner)}" type="slide" axis="0 0 1"
               stiffness="{_fmt(s['k'])}" damping="{_fmt(s['c'])}"
               springref="{_fmt(-s['preload'] / s['k'])}"
               range="{-SUSPENSION_TRAVEL} {SUSPENSION_TRAVEL}"/>
        <inertial pos="0 0 0" mass="{_fmt(mu_up)}" diaginertia="0.3 0.3 0.3"/>{wheel}
      </body>"""


def _markings_xml(road: RoadGeometry) -> str:
    """Lane and edge markings: visual-only thin boxes (no collisions)."""
    cx = road.x_start + road.length / 2
    parts = []
    for i in range(road.n_lanes + 1):
        y = road.y_right + i * road.lane_width
        if i in (0, road.n_lanes):
            parts.append(
                f'    <geom name="edge_{i}" type="box" pos="{_fmt(cx)} {_fmt(y)} 0.002" '
                f'size="{_fmt(road.length / 2)} 0.075 0.001" material="paint" contype="0" '
                f'conaffinity="0"/>'
            )
        else:
            n_dash = int(road.length // 12)
            for k in range(n_dash):
                x = road.x_start + 12 * k + 1.5
                parts.append(
                    f'    <geom type="box" pos="{_fmt(x)} {_fmt(y)} 0.002" size="1.5 0.06 0.001" '
                    f'material="paint" contype="0" conaffinity="0"/>'
                )
    return "\n".join(parts)


def _sensors_xml() -> str:
    rows = []
    for c in names.CORNERS:
        rows.append(f'    <touch name="{names.load_sensor(c)}" site="hub_{c}"/>')
    for kind in ("framepos", "frameyaxis", "framelinvel", "frameangvel"):
        for c in names.CORNERS:
            rows.append(f'    <{kind} name="{kind}_{c}" objtype="body" objname="{names.wheel_body(c)}"/>')
    for kind in ("framepos", "framexaxis", "framelinvel", "frameangvel"):
        rows.append(f'    <{kind} name="cg_{kind}" objtype="site" objname="cg"/>')
    return "\n".join(rows)


def _custom_xml(v: VehicleParams) -> str:
    flat = {k: val for k, val in v.to_dict().items() if k != "tyre"}
    flat.update({f"tyre_{k}": val for k, val in v.to_dict()["tyre"].items()})
    rows = []
    for k, val in flat.items():
        if isinstance(val, str):
            rows.append(f'    <text name="{k}" data="{val}"/>')
        else:
            rows.append(f'    <numeric name="{k}" data="{_fmt(val)}"/>')
    return "\n".join(rows)


def build_xml(
    v: VehicleParams,
    *,
    timestep: float = 0.001,
    road: RoadGeometry | None = None,
    obstacle: ObstacleGeometry | None = None,
    ego_pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
    obstacle_pose: tuple[float, float, float] = (1000.0, 0.0, 0.0),
) -> str:
    """MJCF text of the testbed for vehicle ``v``."""
    v.validate()
    if not (math.isfinite(timestep) and timestep > 0):
        raise ParameterError(f"sim.physics_dt must be a finite number > 0, got {timestep!r}")
    road = road or RoadGeometry()
    obstacle = obstacle or ObstacleGeometry()
    lay = mass_layout(v)
    susp = suspension_rates(v)
    corners = "".join(
        _corner_xml(v, c, f, lft, susp)
        for c, f, lft in zip(names.CORNERS, names.FRONT, names.LEFT, strict=True)
    )
    body_len = v.length
    body_cx = (v.a + v.front_overhang - (v.b + v.rear_overhang)) / 2
    steer_i = STEER_ARMATURE + 0.05 + v.wheel_mass * WHEEL_SHARE * 0.1
    fields = {
        "timestep": _fmt(timestep),
        "custom": _custom_xml(v),
        "road_half_length": _fmt(road.length / 2),
        "road_half_width": _fmt(road.n_lanes * road.lane_width / 2 + 3.0),
        "road_center_x": _fmt(road.x_start + road.length / 2),
        "road_center_y": _fmt((road.y_left + road.y_right) / 2),
        "markings": _markings_xml(road),
        "x0": _fmt(ego_pose[0]),
        "y0": _fmt(ego_pose[1]),
        "yaw0": _fmt(ego_pose[2]),
        "chassis_com_x": _fmt(lay["xs"]),
        "chassis_com_z": _fmt(lay["zs"]),
        "chassis_mass": _fmt(lay["ms"]),
        "chassis_ixx": _fmt(v.roll_inertia),
        "chassis_iyy": _fmt(v.pitch_inertia),
        "chassis_izz": _fmt(lay["izz"]),
        "body_center_x": _fmt(body_cx),
        "body_center_z": _fmt((BODY_BOTTOM + BODY_TOP) / 2),
        "body_half_length": _fmt(body_len / 2),
        "body_half_width": _fmt(v.width / 2),
        "body_half_height": _fmt((BODY_TOP - BODY_BOTTOM) / 2),
        "cg_height": _fmt(v.cg_height),
        "corners": corners,
        "obs_x0": _fmt(obstacle_pose[0]),
        "obs_y0": _fmt(obstacle_pose[1]),
        "obs_yaw0": _fmt(obstacle_pose[2]),
        "obs_center_z": _fmt(obstacle.height / 2 + 0.15),
        "obs_half_length": _fmt(obstacle.length / 2),
        "obs_half_width": _fmt(obstacle.width / 2),
        "obs_half_height": _fmt(obstacle.height / 2),
        "steer_kp": _fmt(v.steer_servo_kp),
        "steer_kv": _fmt(2 * math.sqrt(v.steer_servo_kp * steer_i)),
        "max_steer": _fmt(v.max_steer),
        "max_wheel_torque": _fmt(max(v.max_drive_torque, v.max_brake_torque)),
        "sensors": _sensors_xml(),
    }
    return string.Template(template_path().read_text()).substitute(fields)


def build_model(v: VehicleParams, **kwargs) -> mujoco.MjModel:
    """Compiled testbed model (see :func:`build_xml` for the keyword arguments)."""
    model = mujoco.MjModel.from_xml_string(build_xml(v, **kwargs))
    # Divergence must be reported, never silently reset (design.md).
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)
    return model
