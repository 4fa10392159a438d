"""The PF-MP and MB-MP baselines: closed-loop avoidance, the Cantelli chance constraint, the
diagnostic readout and the parameters' contract."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pfr_mujoco.envelope import Envelope
from pfr_mujoco.planning import fields
from pfr_mujoco.planning.baselines import (
    MB_MP_RISK_LEVEL,
    MBMPPlanner,
    PFMPParams,
    PFMPPlanner,
    mb_mp_params,
)
from pfr_mujoco.planning.mpc import ObstacleState, PathPlanner, PlannerParams, predict_obstacle
from pfr_mujoco.planning.penalties import (
    LaneLinePenalty,
    ObstacleStage,
    cantelli_clearance,
    cantelli_kappa,
    distance_moments,
)
from pfr_mujoco.planning.pfr import PLANNERS, EgoGlobal, footprint_keepout, make_planner
from pfr_mujoco.sim.runner import run_scenario
from pfr_mujoco.vehicle import ParameterError, VehicleParams

MU = 0.85
VEH = VehicleParams()
ENV = Envelope.from_vehicle(VEH, mu=MU)
KEEPOUT = footprint_keepout(VEH, (4.8, 1.85))
SLOW_OBSTACLE = ("sim.duration=8", "obstacle.x0=60")
"""paper_test1 shortened: the 5 m/s obstacle is detected at t = 1 s and passed by t = 7 s."""


@pytest.mark.parametrize("name", ["pf_mp", "mb_mp"])
def test_baseline_avoids_a_slow_obstacle_in_closed_loop(name):
    res = run_scenario("scenarios/paper_test1.toml", planner=name, overrides=SLOW_OBSTACLE,
                       record=False, progress=False)
    v = res.verdict
    assert v["status"] == "PASS", v
    assert v["planner"] == name and not v["collided"] and v["fallback_steps"] == 0
    assert v["min_distance_m"] > 2.0 and v["min_clearance_m"] > 0.2
    assert v["avoidance_onset_s"] is not None  # it swerves rather than following
    # the readout's diagnostic fields are in the trace, as for PFR-BPPS
    assert v["peak_u_v"] > 0.0 and math.isfinite(v["peak_u_s"])
    c0 = res.trace.planner["c0"]
    assert np.all(np.isnan(c0))  # no fusion in a baseline


def test_registry_knows_all_planners_and_refuses_others():
    assert PLANNERS == ("pfr", "pf_mp", "mb_mp")
    for name, cls in (("pf_mp", PFMPPlanner), ("mb_mp", MBMPPlanner)):
        p = make_planner(name, vehicle=VEH, mu=MU, envelope=ENV, obstacle_size=(4.8, 1.85))
        assert isinstance(p, cls) and p.name == name and p.mpc.params.keepout == KEEPOUT
    with pytest.raises(ValueError, match="pfr, pf_mp, mb_mp"):
        make_planner("apf", vehicle=VEH, mu=MU, envelope=ENV)


def test_baselines_share_the_mpc_defaults_but_the_obstacle_model():
    pf = PFMPPlanner(vehicle=VEH, mu=MU, envelope=ENV)
    mb = MBMPPlanner(vehicle=VEH, mu=MU, envelope=ENV)
    shared = PlannerParams(keepout=KEEPOUT)
    assert pf.mpc.params == shared
    import dataclasses

    differ = {f.name for f in dataclasses.fields(shared)
              if getattr(mb.mpc.params, f.name) != getattr(shared, f.name)}
    assert differ == {"distance_model"}  # the MB-MP covariance values are PlannerParams' own
    assert mb.mpc.params.risk_level == MB_MP_RISK_LEVEL and mb.mpc.n_theta == 0
    with pytest.raises(ParameterError, match="distance_model"):
        MBMPPlanner(vehicle=VEH, mu=MU, envelope=ENV, planner_params=shared)


def test_readout_is_the_pfr_field_functions_evaluated_as_diagnostics():
    pf = PFMPPlanner(vehicle=VEH, mu=MU, envelope=ENV)
    ego = EgoGlobal(X=0.0, Y=0.0, Xdot=20.0, Ydot=0.0, vx=20.0, vy=0.1, r=0.2)
    ob = ObstacleState(X=30.0, Y=0.0, vx=-5.0, vy=0.0)
    info = pf.readout(ego, ob)
    fp = fields.FieldParams(safe_distance=KEEPOUT[1])
    u_v = fields.velocity_field([0, 0], [20, 0], [30, 0], [-5, 0], fp)
    assert info.u_v == pytest.approx(u_v) and info.u_v > 1.0  # head-on: inside the cone
    assert info.u_s == pytest.approx(fields.stability_field(ENV.rho(20.0, 0.1, 0.2), fp))
    assert info.t_c == pytest.approx(30.0 / 25.0) and math.isnan(info.c0)
    none = pf.readout(ego, None)
    assert none.u_v == 0.0 and none.u_s == info.u_s


def _penalty_value(pen, x, ob_values) -> float:
    xs, o = ca.SX.sym("x", 6), ca.SX.sym("o", 6)
    ob = ObstacleStage(p=o[0:2], v=o[2:4], yaw=o[4], active=o[5])
    f = ca.Function("f", [xs, o], [pen.build(xs, xs[4:6], [ob], ca.SX.zeros(0))])
    return float(f(x, ob_values))


def test_pf_mp_potential_peaks_at_the_obstacle_box_and_has_lane_ridges():
    params = PFMPParams()
    pen = params.penalty(KEEPOUT)
    ob = [30.0, 0.0, -5.0, 0.0, math.pi, 1.0]
    lane = params.lane_amplitude * math.exp(-0.5 * (1.75 / params.lane_sigma) ** 2)
    assert _penalty_value(pen, [30, 0, 20, 0, 0, 0], ob) == pytest.approx(params.amplitude + lane)
    # e^-1 of the peak on the keep-out's lateral axis, a plateau inside
    at_edge = _penalty_value(pen, [30, KEEPOUT[1], 20, 0, 0, 0], ob)
    ridge = params.lane_amplitude * math.exp(-0.5 * ((KEEPOUT[1] - 1.75) / params.lane_sigma) ** 2)
    assert at_edge == pytest.approx(params.amplitude / math.e + ridge, rel=1e-6)
    assert _penalty_value(pen, [30, 0.5, 20, 0, 0, 0], ob) > 0.99 * params.amplitude
    # inactive obstacle: only the lane ridge remains
    off = _penalty_value(pen, [30, 1.75, 20, 0, 0, 0], ob[:5] + [0.0])
    assert off == pytest.approx(params.lane_amplitude)
    assert _penalty_value(LaneLinePenalty(), [0, 0, 20, 0, 0, 0], ob) < 1e-2


@pytest.mark.parametrize("change, match", [
    ({"amplitude": 0.0}, "amplitude"), ({"beta": 0}, "beta"), ({"lane_sigma": -1.0}, "lane_sigma"),
])
def test_bad_pf_mp_parameters_are_named(change, match):
    with pytest.raises(ParameterError, match=match):
        PFMPPlanner(vehicle=VEH, mu=MU, envelope=ENV, potential=PFMPParams(**change))


@pytest.mark.parametrize("change, match", [
    ({"distance_model": "robust"}, "distance_model"), ({"risk_level": 0.0}, "risk_level"),
    ({"risk_level": 1.0}, "risk_level"), ({"obstacle_sigma0": (-0.1, 0.1)}, "obstacle_sigma0"),
    ({"obstacle_sigma_rate": (0.5,)}, "obstacle_sigma_rate"),
])
def test_bad_chance_parameters_are_named(change, match):
    with pytest.raises(ParameterError, match=match):
        PlannerParams(**change).validate()


# ---- the Cantelli chance constraint ---------------------------------------------------------
offsets = st.floats(-20.0, 20.0, allow_nan=False)
sigmas = st.floats(0.0, 2.0, allow_nan=False)
risks = st.floats(1e-3, 0.999, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(dX=offsets, dY=offsets, yaw=st.floats(-math.pi, math.pi), s_long=sigmas, s_lat=sigmas,
       r1=risks, r2=risks, ellipse=st.booleans())
def test_chance_constraint_tightens_as_the_risk_level_decreases(dX, dY, yaw, s_long, s_lat, r1,
                                                                r2, ellipse):
    lo, hi = sorted((r1, r2))
    kw = {"keepout": KEEPOUT if ellipse else None, "safe_distance": 2.0, "xp": np}
    var = (s_long**2, s_lat**2)
    m_lo = cantelli_clearance(dX, dY, yaw, var, risk=lo, **kw)
    m_hi = cantelli_clearance(dX, dY, yaw, var, risk=hi, **kw)
    assert m_lo <= m_hi + 1e-12  # feasible at the smaller risk => feasible at the larger one
    assert cantelli_kappa(lo) >= cantelli_kappa(hi)  # the required E[g] / sqrt(Var[g]) grows


def test_chance_constraint_is_the_deterministic_keep_out_without_uncertainty():
    a, b = KEEPOUT
    mean, var_g = distance_moments(np.array([a, 0.0, 3.0]), np.array([0.0, b, 1.0]), 0.0,
                                   (0.0, 0.0), keepout=KEEPOUT, xp=np)
    np.testing.assert_allclose(mean[:2], 0.0, atol=1e-12)  # on the ellipse
    np.testing.assert_allclose(var_g, 0.0)
    assert mean[2] < 0  # inside


def test_cantelli_bound_holds_against_sampled_obstacle_positions():
    """Where the margin is >= 0 the sampled collision probability stays below Delta."""
    rng = np.random.default_rng(0)
    var = (1.0**2, 0.3**2)
    a, b = KEEPOUT
    for dX, dY in ((12.0, 0.0), (0.0, 3.6), (8.0, 2.5)):
        for risk in (0.05, 0.2):
            if cantelli_clearance(dX, dY, 0.0, var, risk=risk, keepout=KEEPOUT, xp=np) < 0:
                continue
            e = rng.standard_normal((200_000, 2)) * np.sqrt(var)
            g = ((dX - e[:, 0]) / a) ** 2 + ((dY - e[:, 1]) / b) ** 2 - 1.0
            assert np.mean(g <= 0.0) <= risk
    # the moments themselves agree with sampling
    e = rng.standard_normal((400_000, 2)) * np.sqrt(var)
    g = ((8.0 - e[:, 0]) / a) ** 2 + ((2.5 - e[:, 1]) / b) ** 2 - 1.0
    mean, var_g = distance_moments(8.0, 2.5, 0.0, var, keepout=KEEPOUT, xp=np)
    assert np.mean(g) == pytest.approx(mean, rel=1e-2)
    assert np.var(g) == pytest.approx(var_g, rel=2e-2)


def test_mb_mp_plan_keeps_a_wider_berth_than_the_deterministic_keep_out():
    ob = ObstacleState(X=30.0, Y=0.0, vx=-5.0, vy=0.0, yaw=math.pi)
    state = [0.0, 0.0, 20.0, 0.0]
    det = PathPlanner(PlannerParams(keepout=KEEPOUT), vehicle=VEH, mu=MU)
    chance = PathPlanner(mb_mp_params(KEEPOUT), vehicle=VEH, mu=MU)
    p_det, p_ch = det.solve(state, [ob], v_ref=20.0), chance.solve(state, [ob], v_ref=20.0)
    assert p_det.success and p_ch.success, (p_det.status, p_ch.status)

    def min_gauge(plan):
        pred = predict_obstacle(ob, plan.t)
        return float(np.min(np.hypot((plan.X - pred[:, 0]) / KEEPOUT[0],
                                     (plan.Y - pred[:, 1]) / KEEPOUT[1])))

    assert min_gauge(p_det) >= 1.0 - 0.01
    assert min_gauge(p_ch) > min_gauge(p_det) + 0.05
    assert np.max(p_ch.Y) > np.max(p_det.Y)
