"""Physics of the MuJoCo plant: linear range, tyre invariants, load transfer, energy, spin."""

import math
import os

import numpy as np
import pytest

from pfr_mujoco.maneuvers import fiala_single_track_excess, run_maneuver
from pfr_mujoco.plant.model import build_model
from pfr_mujoco.plant.obstacle import ObstacleProfile
from pfr_mujoco.plant.plant import Plant, SimulationDiverged
from pfr_mujoco.plant.tyres import FialaTyre, LinearTyre, PacejkaTyre
from pfr_mujoco.vehicle import G, ParameterError, VehicleParams

V = VehicleParams()


def test_static_loads_match_the_mass_layout():
    p = Plant(V, mu=0.85)
    p.set_commands(steer=0.0, wheel_torque=0.0)
    p.step(200)
    loads = p.state().wheel_loads
    fzf, fzr = V.static_axle_loads
    np.testing.assert_allclose(loads, [fzf / 2, fzf / 2, fzr / 2, fzr / 2], rtol=2e-3)


def test_linear_range_yaw_gain_matches_single_track():
    """Below 0.2 g the steady-state yaw gain is within 5 % of the linear single-track model."""
    res = run_maneuver("step_steer", speed=20.0, amplitude=math.radians(1.0))
    s = res.summary
    assert s["steady_state_ay_g"] < 0.2
    assert abs(s["yaw_gain_error_pct"]) < 5.0


def test_understeer_gradient_matches_analytic():
    res = run_maneuver("steady_state_ramp", speed=20.0, amplitude=math.radians(3.0))
    s = res.summary
    k_meas = s["understeer_gradient_degpg"]
    # The analytic single-track model with the same (Fiala) axle tyres over the same 0.04-0.15 g
    # fit band, and the purely linear value: the plant must agree with both within 10 %.
    assert k_meas == pytest.approx(s["fiala_single_track_understeer_gradient_degpg"], rel=0.10)
    assert k_meas == pytest.approx(s["linear_model_understeer_gradient_degpg"], rel=0.15)
    assert math.degrees(V.understeer_gradient * G) == pytest.approx(2.0939, rel=1e-3)


def test_fiala_single_track_reduces_to_linear_at_small_ay():
    ay = np.array([0.001, 0.002])
    slope = np.diff(fiala_single_track_excess(V, ay, 0.85))[0] / 0.001
    assert slope == pytest.approx(V.understeer_gradient, rel=1e-3)


def test_friction_circle_and_dissipation_in_a_violent_manoeuvre():
    """|F| <= mu Fz at every wheel and step; the tyre force never does positive work on the slip."""
    worst = {"ratio": 0.0, "power": -np.inf, "n": 0}

    def check(plant):
        f = plant._force
        fz = np.maximum(plant._fz_used, 0.0)
        ratio = np.abs(f) / np.maximum(plant.mu * fz, 1e-9)
        worst["ratio"] = max(worst["ratio"], float(np.max(np.where(fz > 0, ratio, 0.0))))
        power = (f * np.conj(plant._slip)).real  # F . slip velocity / V_den
        worst["power"] = max(worst["power"], float(power.max()))
        worst["n"] += 1

    res = run_maneuver("sine_with_dwell", speed=120 / 3.6, amplitude=math.radians(16.9), on_step=check)
    assert res.summary["spun"]
    assert worst["n"] > 5000
    assert worst["ratio"] <= 1.0 + 1e-9
    assert worst["power"] <= 1e-9


@pytest.mark.parametrize("law", [FialaTyre(), PacejkaTyre(), LinearTyre()])
def test_tyre_laws_share_the_linear_range(law):
    fz = np.full(3, 4000.0)
    fx, fy, dfx = law.forces(fz, np.array([1e-5, 0, 1e-5]), np.array([0, 1e-5, 1e-5]), 1.5e5, 5e4, 0.85)
    np.testing.assert_allclose(fx, [1.5, 0, 1.5], rtol=1e-3, atol=1e-9)
    np.testing.assert_allclose(fy, [0, -0.5, -0.5], rtol=1e-3, atol=1e-9)
    np.testing.assert_allclose(dfx, 1.5e5, rtol=1e-3)


def test_fiala_saturates_at_mu_fz_and_slope_is_consistent():
    law = FialaTyre()
    fz = np.full(200, 4000.0)
    kappa = np.linspace(-0.5, 0.5, 200)
    fx, fy, dfx = law.forces(fz, kappa, np.full(200, 0.02), 1.5e5, 5e4, 0.85)
    assert np.all(np.hypot(fx, fy) <= 0.85 * 4000 * (1 + 1e-12))
    num = np.gradient(fx, kappa)
    np.testing.assert_allclose(dfx[5:-5], num[5:-5], rtol=0.05, atol=200)


def test_lateral_load_transfer_matches_hand_theory():
    p = Plant(V, mu=0.85, ego_speed=20.0)
    p.set_commands(steer=math.radians(2.0), wheel_torque=0.0)
    p.step(4000)
    loads = []
    acc = []
    for _ in range(100):
        p.step(10)
        st = p.state()
        loads.append(st.wheel_loads)
        acc.append(st.vx * st.yaw_rate)
    fl, fr, rl, rr = np.mean(loads, axis=0)
    ay = float(np.mean(acc))
    assert 0.25 * G < ay < 0.6 * G
    # Total: m ay h / t (statics); per axle: roll-stiffness share of the sprung moment (roll centre
    # on the ground for vertical slide suspension) plus the unsprung masses at hub height.
    total = V.mass * ay * V.cg_height / V.track
    ms = V.mass - 4 * V.wheel_mass
    hs = (V.mass * V.cg_height - 4 * V.wheel_mass * V.wheel_radius) / ms
    unsprung = 2 * V.wheel_mass * ay * V.wheel_radius / V.track
    front = V.roll_stiffness_front_share * ms * ay * hs / V.track + unsprung
    rear = (1 - V.roll_stiffness_front_share) * ms * ay * hs / V.track + unsprung
    assert (fr - fl) / 2 + (rr - rl) / 2 == pytest.approx(total, rel=0.10)
    assert (fr - fl) / 2 == pytest.approx(front, rel=0.10)
    assert (rr - rl) / 2 == pytest.approx(rear, rel=0.10)


def test_coasting_with_steering_never_gains_energy():
    p = Plant(V, mu=0.85, ego_speed=25.0)
    energies = [p.energy()]
    for k in range(60):
        p.set_commands(steer=math.radians(4.0) * math.sin(0.5 * k), wheel_torque=0.0)
        p.step(50)
        energies.append(p.energy())
    e = np.array(energies)
    assert np.all(np.diff(e) <= 1e-6 * e[0])
    assert e[-1] < e[0]


def test_violent_sine_with_dwell_leaves_the_envelope_and_spins():
    res = run_maneuver("sine_with_dwell", speed=120 / 3.6, amplitude=math.radians(16.9))
    s = res.summary
    assert s["max_rho"] > 1.0
    assert s["spun"] and s["max_abs_sideslip_deg"] > 45.0


def test_mild_sine_with_dwell_stays_inside():
    res = run_maneuver("sine_with_dwell", speed=120 / 3.6, amplitude=math.radians(1.0))
    s = res.summary
    assert s["max_rho"] < 1.0
    assert not s["spun"]


def test_fmvss126_metrics_at_moderate_amplitude():
    res = run_maneuver("sine_with_dwell", speed=80 / 3.6, amplitude=math.radians(6.0))
    s = res.summary
    assert s["yaw_rate_ratio_1p00s"] <= 0.35
    assert s["yaw_rate_ratio_1p75s"] <= 0.20
    assert s["lateral_displacement_1p07s_m"] >= 1.83


def test_same_manoeuvre_twice_is_bitwise_identical():
    a = run_maneuver("sine_with_dwell", speed=25.0, amplitude=math.radians(5.0))
    b = run_maneuver("sine_with_dwell", speed=25.0, amplitude=math.radians(5.0))
    for key in a.trace:
        assert np.array_equal(a.trace[key], b.trace[key]), key


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"mu": 0.0}, "mu"),
        ({"mu": -1.0}, "mu"),
        ({"mu": 0.85, "timestep": 0.0}, "physics_dt"),
        ({"mu": 0.85, "timestep": -1e-3}, "physics_dt"),
        ({"mu": 0.85, "ego_speed": -1.0}, "ego.speed"),
    ],
)
def test_bad_parameters_refused(kwargs, match):
    with pytest.raises(ParameterError, match=match):
        Plant(V, **kwargs)


@pytest.mark.parametrize("field, value", [("mass", 0.0), ("mass", -5.0), ("yaw_inertia", 0.0),
                                          ("track", float("nan"))])
def test_bad_vehicle_refused(field, value):
    with pytest.raises(ParameterError, match=f"vehicle.{field}"):
        Plant(V.__class__(**{field: value}), mu=0.85)


def test_obstacle_inside_ego_refused():
    with pytest.raises(ParameterError, match="obstacle.x0"):
        Plant(V, mu=0.85, obstacle_profile=ObstacleProfile(x0=2.0, y0=0.5))


def test_autoreset_disabled_and_divergence_reported(tmp_path, monkeypatch):
    import mujoco

    monkeypatch.chdir(tmp_path)
    p = Plant(V, mu=0.85, ego_speed=10.0)
    assert p.model.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)
    p.data.qvel[0] = np.nan
    with pytest.raises(SimulationDiverged) as info:
        p.step(5)
    assert info.value.time > 0
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
    assert not np.isfinite(p.data.qvel).all()  # not silently reset


def test_mujoco_warnings_are_captured_not_logged(tmp_path, monkeypatch):
    from pfr_mujoco.plant import mjwarnings

    monkeypatch.chdir(tmp_path)
    mjwarnings.install()
    import mujoco

    m = build_model(V)
    d = mujoco.MjData(m)
    d.qacc_warmstart[:] = np.nan
    d.qvel[:] = 1e30
    mujoco.mj_step(m, d)
    msgs = mjwarnings.drain()
    assert msgs, "expected MuJoCo to warn about the bad state"
    assert not os.path.exists(tmp_path / "MUJOCO_LOG.TXT")


def test_model_describes_itself():
    import mujoco

    m = build_model(V)
    mass_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_NUMERIC, "mass")
    adr = m.numeric_adr[mass_id]
    assert m.numeric_data[adr] == V.mass
    cf = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_NUMERIC, "cornering_stiffness_front")
    assert m.numeric_data[m.numeric_adr[cf]] == V.cornering_stiffness_front
    chassis = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "chassis")
    assert m.body_subtreemass[chassis] == pytest.approx(V.mass)


def test_collision_with_obstacle_is_a_real_contact():
    prof = ObstacleProfile(x0=30.0, y0=0.0, speed=0.0)
    p = Plant(V, mu=0.85, ego_speed=15.0, obstacle_profile=prof)
    p.set_commands(steer=0.0, wheel_torque=0.0)
    for _ in range(40):
        p.step(50)
        if p.collided:
            break
    assert p.collided
    dist, clearance = p.clearance()
    assert clearance < 0.05
    # gap: 30 m - 2.4 m (half obstacle) - 2.1 m (a + front overhang) = 25.5 m at 15 m/s
    assert 1.65 < p.collision_time < 1.75


def test_compiled_kernel_equals_the_numpy_path_at_every_step():
    """The compiled Fiala applier and the numpy reference give the same forces and damping on the
    same MuJoCo state, through a manoeuvre that spins the car."""
    import mujoco

    p = Plant(V, mu=0.85, ego_speed=120 / 3.6)
    assert p._kernel is not None, "numba kernel expected for the default tyre"
    m, d = p.model, p.data
    worst = 0.0
    max_beta = 0.0
    for k in range(3000):
        steer = math.radians(16.9) * math.sin(2 * math.pi * 0.7 * k * 1e-3)
        p.set_commands(steer=steer, wheel_torque=-2000.0 if k > 2000 else 0.0)
        if k % 7 == 0:
            mujoco.mj_step1(m, d)
            saved = (d.xfrc_applied.copy(), d.qfrc_applied.copy(), m.dof_damping.copy(),
                     p._damping.copy(), d.ctrl.copy())
            p._step_kernel()
            out_k = (d.xfrc_applied.copy(), d.qfrc_applied.copy(), m.dof_damping.copy(), p._force)
            d.xfrc_applied[:], d.qfrc_applied[:], m.dof_damping[:] = saved[0], saved[1], saved[2]
            p._damping, d.ctrl[:] = saved[3], saved[4]
            p._step_numpy()
            out_n = (d.xfrc_applied.copy(), d.qfrc_applied.copy(), m.dof_damping.copy(), p._force_np)
            for a, b in zip(out_k, out_n, strict=True):
                scale = max(1.0, float(np.max(np.abs(b))))
                worst = max(worst, float(np.max(np.abs(a - b))) / scale)
            mujoco.mj_step2(m, d)
            p._fz = p._sd_load.copy()
        else:
            p.step(1)
        max_beta = max(max_beta, abs(p.state(wheels=False).sideslip))
    assert worst < 1e-12
    assert max_beta > math.radians(10)  # deep in the nonlinear range: saturation was covered


def test_numpy_path_gives_the_same_manoeuvre():
    a = run_maneuver("step_steer", speed=20.0, amplitude=math.radians(1.0))
    vehicle = V.replace(tyre=V.tyre.__class__(load_exponent=1.0 - 1e-15))  # forces the numpy path
    b = run_maneuver("step_steer", speed=20.0, amplitude=math.radians(1.0), vehicle=vehicle)
    np.testing.assert_allclose(a.trace["yaw_rate"], b.trace["yaw_rate"], rtol=1e-6, atol=1e-9)
