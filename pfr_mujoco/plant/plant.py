"""The MuJoCo plant: ego car with tyre forces from a tyre law, and the scripted obstacle vehicle.

The only module (with model.py) that touches MjData. Each physics step:

1. ``mj_step1`` (kinematics, contacts, velocities, wheel sensors);
2. tyre slips from the hub and contact-point velocities, tyre forces from the tyre law with the
   normal loads of the previous step (touch sensors), applied at the contact points through
   ``xfrc_applied``; wheel spin is treated implicitly (spin-joint damping ``R^2 dFx/dkappa / V``
   with its explicit part cancelled by a feed-forward), aerodynamic drag on the chassis;
3. ``mj_step2`` (constraint forces, integration).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from ..geometry import box_clearance, box_corners, rect_clearance
from ..vehicle import ParameterError, VehicleParams, validate_mu
from . import fast_fiala, mjwarnings, names
from .model import ObstacleGeometry, RoadGeometry, build_model
from .obstacle import ObstacleProfile, ObstacleState
from .tyres import make_tyre_law


class SimulationDiverged(RuntimeError):
    """The physics produced a non-finite state (MuJoCo's automatic reset is disabled)."""

    def __init__(self, time: float, cause: str):
        super().__init__(f"simulation diverged at t = {time:.3f} s: {cause}")
        self.time = time
        self.cause = cause


@dataclass
class VehicleState:
    """Read-out of the ego vehicle (global frame for poses, body frame for velocities)."""

    t: float
    x: float
    y: float
    yaw: float
    vx: float
    vy: float
    yaw_rate: float
    sideslip: float
    speed: float
    ax: float
    ay: float
    steer: float
    roll: float
    pitch: float
    wheel_loads: np.ndarray = field(repr=False)
    slip_angles: np.ndarray = field(repr=False)
    slip_ratios: np.ndarray = field(repr=False)
    tyre_forces: np.ndarray = field(repr=False)
    wheel_speeds: np.ndarray = field(repr=False)


class Plant:
    """Ego car + obstacle in MuJoCo.

    Args:
        vehicle: vehicle and tyre parameters.
        mu: road friction coefficient [-].
        timestep: physics step [s].
        road: road geometry (for the markings and the model's extent).
        obstacle: obstacle box; ``obstacle_profile`` its scripted motion (None: parked far away).
        ego_pose: initial (X, Y, yaw) of the ego CG [m, m, rad].
        ego_speed: initial forward speed [m/s].
        compiled: use the compiled Fiala kernel when it applies (False: the numpy path).
    """

    def __init__(
        self,
        vehicle: VehicleParams,
        *,
        mu: float,
        timestep: float = 0.001,
        road: RoadGeometry | None = None,
        obstacle: ObstacleGeometry | None = None,
        obstacle_profile: ObstacleProfile | None = None,
        ego_pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
        ego_speed: float = 0.0,
        compiled: bool = True,
    ):
        vehicle.validate()
        self.mu = validate_mu(mu)
        if not (math.isfinite(timestep) and timestep > 0):
            raise ParameterError(f"sim.physics_dt must be a finite number > 0, got {timestep!r}")
        if not (math.isfinite(ego_speed) and ego_speed >= 0):
            raise ParameterError(f"ego.speed must be a finite number >= 0, got {ego_speed!r}")
        mjwarnings.install()
        self._use_kernel = compiled
        self.vehicle = vehicle
        self.timestep = timestep
        self.road = road or RoadGeometry()
        self.obstacle_geometry = obstacle or ObstacleGeometry()
        self.obstacle_profile = obstacle_profile
        self.ego_pose = ego_pose
        self.ego_speed = ego_speed
        self.model = build_model(vehicle, timestep=timestep, road=self.road,
                                 obstacle=self.obstacle_geometry)
        self.data = mujoco.MjData(self.model)
        self._bind()
        if obstacle_profile is not None:
            self._check_obstacle_start(obstacle_profile.state(0.0))
        self._settled_qpos = self._settle()
        self.reset()

    # ---- set-up -------------------------------------------------------------------------
    def _bind(self) -> None:
        m, d, v = self.model, self.data, self.vehicle
        ident = mujoco.mj_name2id
        ob = mujoco.mjtObj
        self._wheel_body = np.array([ident(m, ob.mjOBJ_BODY, names.wheel_body(c)) for c in names.CORNERS])
        self._chassis_body = ident(m, ob.mjOBJ_BODY, names.CHASSIS_BODY)
        self._spin_dof = np.array(
            [m.jnt_dofadr[ident(m, ob.mjOBJ_JOINT, names.spin_joint(c))] for c in names.CORNERS]
        )
        self._steer_qpos = np.array(
            [m.jnt_qposadr[ident(m, ob.mjOBJ_JOINT, names.steer_joint(c))] for c in ("fl", "fr")]
        )
        act = ob.mjOBJ_ACTUATOR
        self._steer_act = np.array([ident(m, act, names.steer_actuator(c)) for c in ("fl", "fr")])
        self._torque_act = np.array([ident(m, act, names.torque_actuator(c)) for c in names.CORNERS])
        self._mocap = m.body_mocapid[ident(m, ob.mjOBJ_BODY, names.OBSTACLE_BODY)]
        self._obstacle_geom = ident(m, ob.mjOBJ_GEOM, names.OBSTACLE_GEOM)
        self._ground_geom = ident(m, ob.mjOBJ_GEOM, names.GROUND_GEOM)
        adr = m.sensor_adr[ident(m, ob.mjOBJ_SENSOR, names.load_sensor("fl"))]
        sd = d.sensordata
        # Sensor block laid out by model._sensors_xml: loads, then 4x3 pos, axle, linvel, angvel.
        self._sd_load = sd[adr:adr + 4]
        blocks = sd[adr + 4:adr + 52].reshape(4, 4, 3)
        self._sd_pos, self._sd_axle, self._sd_lin, self._sd_ang = blocks
        cg = m.sensor_adr[ident(m, ob.mjOBJ_SENSOR, "cg_framepos")]
        self._sd_cg = sd[cg:cg + 12].reshape(4, 3)  # pos, x-axis, linvel, angvel
        # Static loads and stiffnesses per wheel (front, front, rear, rear).
        fzf, fzr = v.static_axle_loads
        self._fz0 = np.array([fzf, fzf, fzr, fzr]) / 2
        self._c_alpha0 = np.array([v.cornering_stiffness_front] * 2 + [v.cornering_stiffness_rear] * 2) / 2
        self._c_kappa0 = np.full(4, v.tyre.longitudinal_stiffness)
        self._law = make_tyre_law(v.tyre.law, pacejka_c=v.tyre.pacejka_c, pacejka_e=v.tyre.pacejka_e)
        self._radius = v.wheel_radius
        self._drag = 0.5 * v.air_density * v.drag_area
        drive_f, brake_f = v.drive_front_share, v.brake_front_share
        self._drive_split = np.array([drive_f, drive_f, 1 - drive_f, 1 - drive_f]) / 2
        self._brake_split = np.array([brake_f, brake_f, 1 - brake_f, 1 - brake_f]) / 2
        self._xfrc = np.zeros((4, 6))
        self._inv_fz0 = 1.0 / self._fz0
        self._k_kappa = self._c_kappa0 * self._inv_fz0
        self._k_alpha = self._c_alpha0 * self._inv_fz0
        self._xfrc_all = d.xfrc_applied
        self._qpos = d.qpos
        self._empty = np.zeros(0)
        # The compiled kernel serves the default (Fiala, load-proportional stiffness).
        use_kernel = (fast_fiala.apply is not None and v.tyre.law == "fiala"
                      and v.tyre.load_exponent == 1.0 and self._use_kernel)
        self._kernel = fast_fiala.apply if use_kernel else None
        self._kbuf = np.zeros((5, 4))  # force re/im, slip re/im, spin speeds of the last step
        self._damping = np.zeros(4)
        self._load_exponent = v.tyre.load_exponent
        self._v_low = float(v.tyre.v_low)
        self._v_low4 = np.full(4, v.tyre.v_low)
        self._r2 = v.wheel_radius**2
        self._max_dq = v.max_steer_rate * self.timestep
        # Views bound once (MjData arrays never move): complex x + iy views of the wheel blocks.
        def cview(block):
            return np.ndarray((4,), dtype=np.complex128, buffer=sd,
                              offset=block.__array_interface__["data"][0] - sd.__array_interface__["data"][0],
                              strides=(24,))
        self._c_axle = cview(self._sd_axle)
        self._c_lin = cview(self._sd_lin)
        self._c_ang = cview(self._sd_ang)
        self._hub_z = self._sd_pos[:, 2]
        self._cg_vel = self._sd_cg[2]
        self._qvel = d.qvel
        self._qfrc_applied = d.qfrc_applied
        self._dof_damping = m.dof_damping
        self._xfrc_chassis = d.xfrc_applied[self._chassis_body]
        self._mocap_pos = d.mocap_pos[self._mocap]
        self._mocap_quat = d.mocap_quat[self._mocap]
        self._obstacle_yaw = math.nan
        lo_t, lo_s = int(self._torque_act.min()), int(self._steer_act.min())
        assert list(self._torque_act) == list(range(lo_t, lo_t + 4))
        assert list(self._steer_act) == [lo_s, lo_s + 1]
        self._ctrl_torque = d.ctrl[lo_t:lo_t + 4]
        self._ctrl_steer = d.ctrl[lo_s:lo_s + 2]

    def _settle(self) -> np.ndarray:
        """Static equilibrium on the suspension and tyres (at rest, with tyre forces on)."""
        d = self.data
        mujoco.mj_resetData(self.model, d)
        profile, self.obstacle_profile = self.obstacle_profile, None  # parked away while settling
        self._move_obstacle(0.0)
        self.collided = False
        self._fz = self._fz0.copy()
        self._damping = np.zeros(4)
        self._steer_target = 0.0
        self._steer_ctrl = 0.0
        self._wheel_torque = np.zeros(4)
        self._braking = False
        self._torque_dirty = True
        for _ in range(int(round(0.5 / self.timestep))):
            self._step_once()
        self.obstacle_profile = profile
        return d.qpos.copy()

    def _check_obstacle_start(self, obs: ObstacleState) -> None:
        v = self.vehicle
        ego = self.ego_box(self.ego_pose[0], self.ego_pose[1], self.ego_pose[2])
        g = self.obstacle_geometry
        other = box_corners(obs.x, obs.y, obs.yaw, g.length, g.width)
        if box_clearance(ego, other) <= 0.0:
            raise ParameterError(
                f"obstacle.x0: the obstacle starts inside the ego vehicle (obstacle at "
                f"({obs.x:.2f}, {obs.y:.2f}) m, ego {v.length} m x {v.width} m at "
                f"({self.ego_pose[0]:.2f}, {self.ego_pose[1]:.2f}) m)"
            )

    def ego_rect(self, x: float, y: float, yaw: float) -> tuple[float, float, float, float, float]:
        """The ego body box (cx, cy, yaw, length, width) for CG position (x, y) and heading yaw."""
        v = self.vehicle
        off = (v.a + v.front_overhang - (v.b + v.rear_overhang)) / 2  # body centre ahead of the CG
        return (x + off * math.cos(yaw), y + off * math.sin(yaw), yaw, v.length, v.width)

    def ego_box(self, x: float, y: float, yaw: float) -> np.ndarray:
        """Corners of the ego body box for CG position (x, y) and heading yaw."""
        return box_corners(*self.ego_rect(x, y, yaw))

    def reset(self) -> None:
        """Back to the initial state: settled car at ego_pose rolling at ego_speed."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[:] = self._settled_qpos
        x0, y0, yaw0 = self.ego_pose
        d.qpos[0] += x0
        d.qpos[1] += y0
        q = np.empty(4)
        mujoco.mju_mulQuat(q, np.array([math.cos(yaw0 / 2), 0, 0, math.sin(yaw0 / 2)]), d.qpos[3:7].copy())
        d.qpos[3:7] = q
        d.qvel[0] = self.ego_speed * math.cos(yaw0)
        d.qvel[1] = self.ego_speed * math.sin(yaw0)
        d.qvel[self._spin_dof] = self.ego_speed / self._radius
        self._fz = self._fz0.copy()
        self._fz_used = self._fz0.copy()
        self._damping = np.zeros(4)
        m.dof_damping[self._spin_dof] = 0.0
        self._steer_target = 0.0
        self._steer_ctrl = 0.0
        self._wheel_torque = np.zeros(4)
        self._braking = False
        self._torque_dirty = True
        self._force_np = np.zeros(4, dtype=complex)
        self._slip_np = np.zeros(4, dtype=complex)
        self._kbuf[:] = 0.0
        self.collided = False
        self.collision_time: float | None = None
        self.warnings: list[str] = []
        self._obstacle_yaw = math.nan
        self._move_obstacle(0.0)
        mujoco.mj_forward(m, d)
        mjwarnings.drain()

    # ---- commands -----------------------------------------------------------------------
    def set_commands(self, *, steer: float, wheel_torque: float) -> None:
        """Road-wheel steer target [rad] and total wheel torque [N m] (> 0 drive, < 0 brake).

        The steer target is saturated to max_steer and slewed at max_steer_rate per physics step
        (the steering actuator's limits); the torque is saturated to the drive/brake limits.
        """
        v = self.vehicle
        if not (math.isfinite(steer) and math.isfinite(wheel_torque)):
            raise SimulationDiverged(self.data.time,
                                     f"non-finite command steer={steer}, torque={wheel_torque}")
        self._steer_target = min(max(steer, -v.max_steer), v.max_steer)
        if wheel_torque >= 0:
            self._wheel_torque = min(wheel_torque, v.max_drive_torque) * self._drive_split
            self._braking = False
        else:
            self._wheel_torque = max(wheel_torque, -v.max_brake_torque) * self._brake_split
            self._braking = True
        self._torque_dirty = True

    # ---- the physics step ---------------------------------------------------------------
    def _move_obstacle(self, t: float) -> None:
        pos, quat = self._mocap_pos, self._mocap_quat
        if self.obstacle_profile is None:
            pos[0], pos[1] = 1.0e4, 0.0
            return
        x, y, yaw = self.obstacle_profile.pose(t)
        pos[0], pos[1] = x, y
        if yaw != self._obstacle_yaw:
            quat[0], quat[3] = math.cos(yaw / 2), math.sin(yaw / 2)
            self._obstacle_yaw = yaw

    def _step_once(self) -> None:
        m, d = self.model, self.data
        if self.obstacle_profile is not None:
            self._move_obstacle(d.time)
        mujoco.mj_step1(m, d)
        if self._kernel is not None:
            self._step_kernel()
        else:
            self._step_numpy()

        # Steering actuator: saturated, rate-limited servo target.
        dq = self._steer_target - self._steer_ctrl
        if dq != 0.0:
            self._steer_ctrl += dq if -self._max_dq <= dq <= self._max_dq else math.copysign(self._max_dq, dq)
            self._ctrl_steer[:] = self._steer_ctrl

        # Aerodynamic drag on the chassis (horizontal, opposing the CG velocity).
        vx, vy = self._cg_vel[0], self._cg_vel[1]
        k = -self._drag * math.hypot(vx, vy)
        self._xfrc_chassis[0] = k * vx
        self._xfrc_chassis[1] = k * vy

        mujoco.mj_step2(m, d)
        self._fz = self._sd_load.copy()
        if d.ncon > 4 and not self.collided:
            self._scan_contacts()

    def _step_kernel(self) -> None:
        """Tyre forces by the compiled Fiala kernel (same formulas as :meth:`_step_numpy`)."""
        fz = self._fz
        self._fz_used = fz
        b = self._kbuf
        self._kernel(self._sd_axle, self._sd_pos, self._sd_lin, self._sd_ang, fz, self._k_kappa,
                     self._k_alpha, self.mu, self._v_low, self._r2, self._wheel_body,
                     self._spin_dof, self._xfrc_all, self._qvel, self._qfrc_applied,
                     self._dof_damping, self._damping, b[0], b[1], b[2], b[3], b[4])
        if self._braking:
            self._ctrl_torque[:] = self._wheel_torque * np.tanh(b[4] * 2.0)  # opposes spin
        elif self._torque_dirty:
            self._ctrl_torque[:] = self._wheel_torque
            self._torque_dirty = False

    @property
    def _force(self) -> np.ndarray:
        """Tyre forces Fx + i Fy of the last step (tyre frame) [N]."""
        if self._kernel is not None:
            return self._kbuf[0] + 1j * self._kbuf[1]
        return self._force_np

    @property
    def _slip(self) -> np.ndarray:
        """Slips -kappa + i tan(alpha) of the last step [-]."""
        if self._kernel is not None:
            return self._kbuf[2] + 1j * self._kbuf[3]
        return self._slip_np

    def _step_numpy(self) -> None:
        """Tyre forces by vectorised numpy operations (any tyre law; the reference path)."""

        # Planar vectors as complex numbers x + iy (views into sensordata, see _bind).
        # Tyre heading e = axle x z = -i * axle (horizontal road, z up).
        axle = self._c_axle
        e = axle * (-1j / np.abs(axle))
        ec = e.conjugate()
        hz = self._hub_z  # lever arm from the hub to the contact on the road plane
        v_hub = self._c_lin
        v_contact = v_hub + self._c_ang * (1j * hz)  # v_hub + w x (-hz e_z)
        v_den = np.maximum(np.abs((v_hub * ec).real), self._v_low4)
        slip = (v_contact * ec) / v_den  # = -kappa + i tan(alpha)

        fz = self._fz
        if self._load_exponent == 1.0:  # stiffness proportional to load
            c_kappa = self._k_kappa * fz
            c_alpha = self._k_alpha * fz
        else:
            scale = np.maximum(fz * self._inv_fz0, 0.0) ** self._load_exponent
            c_kappa = self._c_kappa0 * scale
            c_alpha = self._c_alpha0 * scale
        demand = -(c_kappa * slip.real + 1j * (c_alpha * slip.imag))
        force, k_tan = self._law.combined(fz, demand, self.mu, c_alpha)
        fw = force * e  # world-frame horizontal force Fx + i Fy
        xf = self._xfrc
        xf[:, 0:2] = fw.view(np.float64).reshape(4, 2)
        # Moment about the hub of the force at the contact (0, 0, -hz): (hz Fy, -hz Fx) = -i hz F.
        xf[:, 3:5] = (fw * (-1j * hz)).view(np.float64).reshape(4, 2)
        self._xfrc_all[self._wheel_body] = xf

        # Implicit wheel spin: damping R^2 dFx/dkappa / V integrated implicitly by implicitfast;
        # qfrc_passive was computed in mj_step1 with the previous damping: cancel that part.
        omega = self._qvel[self._spin_dof]
        new_damping = self._r2 * c_kappa * k_tan / v_den
        self._qfrc_applied[self._spin_dof] = self._damping * omega
        self._dof_damping[self._spin_dof] = new_damping
        self._damping = new_damping
        if self._braking:
            self._ctrl_torque[:] = self._wheel_torque * np.tanh(omega * 2.0)  # opposes spin
        elif self._torque_dirty:
            self._ctrl_torque[:] = self._wheel_torque
            self._torque_dirty = False
        self._fz_used = fz
        self._force_np, self._slip_np = force, slip

    def _scan_contacts(self) -> None:
        """Latch a collision when any ego geom touches the obstacle geom."""
        d = self.data
        geoms = d.contact.geom[: d.ncon]
        hit = np.any(geoms == self._obstacle_geom, axis=1)
        if hit.any():
            self.collided = True
            self.collision_time = float(d.time)

    def step(self, n: int = 1) -> None:
        """Advance n physics steps with the current commands; raise on divergence."""
        for _ in range(n):
            self._step_once()
        d = self.data
        if not (np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()):
            raise SimulationDiverged(float(d.time), "non-finite qpos/qvel")
        msgs = mjwarnings.drain()
        if msgs:
            self.warnings.extend(msgs)
            bad = [w for w in msgs if "unstable" in w.lower() or "nan" in w.lower() or "inf" in w.lower()]
            if bad:
                raise SimulationDiverged(float(d.time), bad[0])

    # ---- read-out -----------------------------------------------------------------------
    @property
    def time(self) -> float:
        return float(self.data.time)

    def state(self, *, wheels: bool = True) -> VehicleState:
        """The ego vehicle's state now.

        Args:
            wheels: also copy the per-wheel arrays (loads, slips, forces, speeds); the closed
                loop reads only the scalars and passes False (the arrays are then empty).
        """
        d = self.data
        (px, py, _), (xx, xy, _), (gvx, gvy, _), (_, _, wz) = self._sd_cg.tolist()
        # Acceleration of the total CG = horizontal external forces / m (flat road, frictionless
        # normal contacts): tyre forces of the last step plus drag.
        fx, fy = self._xfrc_all[self._wheel_body, 0:2].sum(axis=0).tolist()
        m = self.vehicle.mass
        acc = ((fx + self._xfrc_chassis[0]) / m, (fy + self._xfrc_chassis[1]) / m)
        yaw = math.atan2(xy, xx)
        c, s = math.cos(yaw), math.sin(yaw)
        vx = c * gvx + s * gvy
        vy = -s * gvx + c * gvy
        r20, r21, r22 = d.xmat[self._chassis_body][6:9].tolist()
        roll = math.atan2(r21, r22)
        pitch = -math.asin(max(-1.0, min(1.0, r20)))
        q = self._qpos
        steer = 0.5 * (q[self._steer_qpos[0]] + q[self._steer_qpos[1]])
        if wheels:
            force, slip = self._force, self._slip
            per_wheel = {"wheel_loads": self._fz.copy(), "slip_angles": np.arctan(slip.imag),
                         "slip_ratios": -slip.real,
                         "tyre_forces": np.stack([force.real, force.imag], axis=1),
                         "wheel_speeds": d.qvel[self._spin_dof].copy()}
        else:
            per_wheel = dict.fromkeys(("wheel_loads", "slip_angles", "slip_ratios", "tyre_forces",
                                       "wheel_speeds"), self._empty)
        return VehicleState(
            t=d.time, x=px, y=py, yaw=yaw, vx=vx, vy=vy, yaw_rate=wz,
            # sideslip is undefined at standstill: 0 below 0.5 m/s
            sideslip=math.atan2(vy, vx) if math.hypot(vx, vy) > 0.5 else 0.0,
            speed=math.hypot(gvx, gvy), ax=c * acc[0] + s * acc[1], ay=-s * acc[0] + c * acc[1],
            steer=steer, roll=roll, pitch=pitch, **per_wheel)

    def obstacle_state(self) -> ObstacleState | None:
        """The obstacle's state now (None when there is no obstacle)."""
        if self.obstacle_profile is None:
            return None
        return self.obstacle_profile.state(float(self.data.time))

    def clearance(self, state: VehicleState | None = None,
                  obstacle: ObstacleState | None = None) -> tuple[float, float]:
        """(centre distance, box-to-box clearance) to the obstacle [m]; inf without one.

        ``state`` and ``obstacle`` default to the current ones (pass them when already at hand).
        """
        obs = obstacle if obstacle is not None else self.obstacle_state()
        if obs is None:
            return math.inf, math.inf
        st = state or self.state()
        g = self.obstacle_geometry
        clear = rect_clearance(self.ego_rect(st.x, st.y, st.yaw),
                               (obs.x, obs.y, obs.yaw, g.length, g.width))
        return math.hypot(obs.x - st.x, obs.y - st.y), clear

    def energy(self) -> float:
        """Mechanical energy (kinetic + gravity + springs) [J]."""
        mujoco.mj_energyPos(self.model, self.data)
        mujoco.mj_energyVel(self.model, self.data)
        return float(self.data.energy[0] + self.data.energy[1])
