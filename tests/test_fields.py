"""Velocity field, stability field, time to collision and fused field (method.md sections 2-4)."""

import functools
import math

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pfr_mujoco.envelope import Envelope
from pfr_mujoco.planning.fields import (
    FieldParams,
    fused_field,
    fused_field_sx,
    rho_sx,
    road_field_grid,
    stability_field,
    stability_field_grid,
    stability_field_sx,
    time_to_collision,
    velocity_field,
    velocity_field_grid_relvel,
    velocity_field_sum,
    velocity_field_sx,
    velocity_obstacle_geometry,
)
from pfr_mujoco.vehicle import VehicleParams

P = FieldParams()
RATIO = FieldParams(velocity_form="ratio")
ENV = Envelope.from_vehicle(VehicleParams(), mu=0.85)
finite = functools.partial(st.floats, allow_nan=False, allow_infinity=False)


def rel_velocity(theta, s, e):
    """Relative velocity with axis coordinate s and signed centre-line offset e [m/s]."""
    return np.array([s * math.cos(theta) + e * math.sin(theta),
                     s * math.sin(theta) - e * math.cos(theta)])


# ---- parameters ---------------------------------------------------------------------------
@pytest.mark.parametrize("change, match", [
    ({"c2": 0.0}, "fields.c2 must be > 0"),
    ({"c1": -1.0}, "fields.c1 must be > 0"),
    ({"safe_distance": float("nan")}, "fields.safe_distance must be > 0"),
    ({"phi_max": 2.0}, "fields.phi_max"),
    ({"delta": 0.3}, "fields.delta must be < fields.eps"),
    ({"velocity_form": "gauss"}, "fields.velocity_form"),
    ({"stability_form": "log"}, "fields.stability_form"),
    ({"fusion_form": "mean"}, "fields.fusion_form"),
    ({"tc_max": 0.0}, "fields.tc_max"),
])
def test_validate_names_the_field(change, match):
    with pytest.raises(ValueError, match=match):
        FieldParams(**change).validate()
    FieldParams().validate()


# ---- velocity field ---------------------------------------------------------------------------
@settings(max_examples=200, deadline=None)
@given(theta=finite(min_value=-3.1, max_value=3.1), dist=finite(min_value=2.5, max_value=80),
       s=finite(min_value=-40, max_value=40), e=finite(min_value=-15, max_value=15),
       v_o=st.tuples(finite(min_value=-20, max_value=20), finite(min_value=-5, max_value=5)))
def test_velocity_field_positive_exactly_inside_vr0(theta, dist, s, e, v_o):
    p = np.array([3.0, -1.0])
    p_o = p + dist * np.array([math.cos(theta), math.sin(theta)])
    v = np.array(v_o) + rel_velocity(theta, s, e)
    g = velocity_obstacle_geometry(p, v, p_o, v_o, P)
    u = velocity_field(p, v, p_o, v_o, P)
    inside = g["s"] > 0 and g["d_v"] < g["h"]
    assert math.isfinite(u) and u >= 0
    if abs(g["d_v"] - g["h"]) > 1e-9 and abs(g["s"]) > 1e-9:
        assert (u > 0) == inside
    if g["s"] <= 0:
        assert velocity_field(p, v, p_o, v_o, RATIO) == 0.0


def test_velocity_field_grows_towards_centre_line():
    p, p_o, v_o = np.zeros(2), np.array([30.0, 10.0]), np.array([-5.0, 0.0])
    theta = math.atan2(10, 30)
    h = 20.0 * math.tan(math.asin(2.0 / math.hypot(30, 10)))
    offsets = np.linspace(0.999 * h, 0.0, 50)
    for form in (P, RATIO):
        u = [velocity_field(p, v_o + rel_velocity(theta, 20.0, e), p_o, v_o, form)
             for e in offsets]
        assert np.all(np.diff(u) > 0), form.velocity_form


def test_velocity_field_zero_for_obstacle_moving_away():
    # obstacle 30 m ahead at 25 m/s, AV at 20 m/s: relative velocity points away (s = -5 m/s)
    for form in (P, RATIO):
        assert velocity_field([0, 0], [20, 0], [30, 0], [25, 0], form) == 0.0
    # the same obstacle oncoming: inside VR0
    assert velocity_field([0, 0], [20, 0], [30, 0], [-25, 0], P) > 0


def test_velocity_field_golden():
    # head-on, D = 20 m, closing 20 m/s: phi = asin(2/20) = 0.1001674 rad,
    # tan(phi) = 0.1/sqrt(0.99) = 0.1005038, s = 20, d_v = 0, h = 2.010076 m/s
    # khatib: 0.5*0.02*(1/0.05 - 1/2.060076)^2 = 0.01*19.514581^2 = 3.808189
    assert velocity_field([0, 0], [20, 0], [20, 0], [0, 0], P) == pytest.approx(3.808189, rel=1e-6)
    # same with 1 m/s lateral: d_v = 1:
    # 0.01*(1/1.05 - 1/2.060076)^2 = 0.01*0.4669620^2 = 0.002180535
    assert velocity_field([0, 0], [20, 1], [20, 0], [0, 0], P) == pytest.approx(0.002180535,
                                                                                   rel=1e-5)
    # ratio: 0.02 * 2 * 2.010076 / 0.05 = 1.608061
    assert velocity_field([0, 0], [20, 0], [20, 0], [0, 0], RATIO) == pytest.approx(1.608061,
                                                                                       rel=1e-6)
    # inside the safe distance (D = 1 m < R): phi = phi_max = 80 deg, tan = 5.671282, s = 10,
    # h = 56.71282: 0.01*(20 - 1/56.76282)^2 = 0.01*(20 - 0.01761716)^2 = 3.992956
    assert velocity_field([0, 0], [10, 0], [1, 0], [0, 0], P) == pytest.approx(3.992956, rel=1e-6)


def test_velocity_field_broadcasts_and_sums():
    p = np.zeros((4, 3, 2))
    u = velocity_field(p, [20, 0], [20, 0], [0, 0], P)
    assert u.shape == (4, 3) and np.allclose(u, 3.808189)
    total = velocity_field_sum(p, [20, 0], [[20, 0], [20, 0.5]], [[0, 0], [0, 0]], P)
    assert np.allclose(total, u + velocity_field(p, [20, 0], [20, 0.5], [0, 0], P))
    assert velocity_field_sum([0, 0], [20, 0], [], [], P) == 0.0


# ---- stability field ------------------------------------------------------------------------
FORMS = [FieldParams(stability_form=f) for f in ("khatib", "exp", "quadratic")]


@pytest.mark.parametrize("params", FORMS, ids=lambda p: p.stability_form)
def test_stability_field_zero_at_centre_and_nan(params):
    assert stability_field(0.0, params) == 0.0
    assert stability_field(np.nan, params) == 0.0
    assert stability_field(-0.3, params) == 0.0


@pytest.mark.parametrize("params", FORMS, ids=lambda p: p.stability_form)
@settings(max_examples=200, deadline=None)
@given(rho=finite(min_value=0, max_value=1e6), gap=finite(min_value=1e-6, max_value=1e3))
def test_stability_field_strictly_increasing_and_finite(params, rho, gap):
    u1, u2 = stability_field(rho, params), stability_field(rho + gap, params)
    assert math.isfinite(u2) and u2 > u1 >= 0


@settings(max_examples=200, deadline=None)
@given(v_x=finite(min_value=-50, max_value=60), v_y=finite(min_value=-30, max_value=30),
       r=finite(min_value=-5, max_value=5))
def test_stability_field_finite_for_every_state(v_x, v_y, r):
    u = stability_field(ENV.rho(v_x, v_y, r), P)
    assert math.isfinite(u) and u >= 0
    if v_x < ENV.v_min:
        assert u == 0.0


def test_stability_field_is_c1_at_rho_star():
    for params in FORMS[:2]:
        rs, h = params.rho_star, 1e-7
        left = (stability_field(rs, params) - stability_field(rs - h, params)) / h
        right = (stability_field(rs + h, params) - stability_field(rs, params)) / h
        assert left == pytest.approx(right, rel=1e-4)


def test_stability_field_golden():
    # khatib, c3 = 0.5, eps = 0.2: 0.25*(1/(1.2 - rho) - 1/1.2)^2
    # rho = 0.5: 0.25*(1.4285714 - 0.8333333)^2 = 0.25*0.3543084 = 0.0885771
    # rho = 1:   0.25*(5 - 0.8333333)^2 = 0.25*17.361111 = 4.3402778
    # rho* = 1.15: 0.25*(20 - 0.8333333)^2 = 91.840278; slope 0.5*19.166667*400 = 3833.3333
    # rho = 2 (linear): 91.840278 + 3833.3333*0.85 = 3350.1736
    assert stability_field([0.5, 1.0, 1.15, 2.0], P) == pytest.approx(
        [0.0885771, 4.3402778, 91.840278, 3350.1736], rel=1e-6)
    # exp at rho = 1: 0.5*(1 - exp(-5)) = 0.5*(1 - 0.006737947) = 0.4966310
    assert stability_field(1.0, FORMS[1]) == pytest.approx(0.4966310, rel=1e-6)
    # quadratic at rho = 2: 0.5*4 = 2
    assert stability_field(2.0, FORMS[2]) == pytest.approx(2.0)


# ---- time to collision and fusion ---------------------------------------------------------------
def test_time_to_collision_golden():
    # 50 m apart, closing 20 + 5 = 25 m/s: 2 s
    assert time_to_collision([0, 0], [20, 0], [50, 0], [-5, 0]) == pytest.approx(2.0)
    # oblique: d = (30, 40), D = 50, v_o - v = (-3, -4): v_c = 250/50 = 5 m/s, t_c = 10 s
    assert time_to_collision([0, 0], [0, 0], [30, 40], [-3, -4], tc_max=20) == pytest.approx(10)
    assert time_to_collision([0, 0], [0, 0], [30, 40], [-3, -4]) == 5.0  # capped at tc_max
    assert time_to_collision([0, 0], [20, 0], [50, 0], [25, 0]) == 5.0  # separating
    assert time_to_collision([0, 0], [20, 0], [0, 0], [0, 0]) == 0.0  # coincident
    t = time_to_collision(np.zeros((3, 2)), [20, 0], [[50, 0], [100, 0], [-10, 0]], [0, 0])
    assert t == pytest.approx([2.5, 5.0, 5.0])


@pytest.mark.parametrize("u_v, u_s, c0", [(3.0, 1.0, 0.25), (0.0, 4.0, 1.0), (2.0, 0.0, 0.0)])
def test_fused_field_definition(u_v, u_s, c0):
    assert fused_field(u_v, u_s, c0, "convex") == pytest.approx(c0 * u_s + (1 - c0) * u_v)
    assert fused_field(u_v, u_s, c0, "additive") == pytest.approx(u_v + c0 * u_s)
    x = ca.SX.sym("x", 3)
    for form in ("convex", "additive"):
        f = ca.Function("f", [x], [fused_field_sx(x[0], x[1], x[2], FieldParams(fusion_form=form))])
        assert float(f([u_v, u_s, c0])) == pytest.approx(fused_field(u_v, u_s, c0, form))
    with pytest.raises(ValueError, match="fusion_form"):
        fused_field(u_v, u_s, c0, "mean")


# ---- CasADi forms -----------------------------------------------------------------------------
@functools.cache
def casadi_fns(params: FieldParams, sym=ca.SX):
    x = sym.sym("x", 8)
    u = velocity_field_sx(x[0:2], x[2:4], x[4:6], x[6:8], params)
    y = sym.sym("y", 3)
    rho = rho_sx(y[0], y[1], y[2], ENV, params)
    u_s = stability_field_sx(rho, params)
    z = sym.sym("z")
    return (ca.Function("uv", [x], [u, ca.jacobian(u, x)]),
            ca.Function("us", [y], [rho, u_s, ca.jacobian(u_s, y)]),
            ca.Function("s", [z], [stability_field_sx(z, params),
                                   ca.jacobian(stability_field_sx(z, params), z)]))


def test_velocity_field_sx_agrees_away_from_smoothing_bands():
    rng = np.random.default_rng(7)
    checked = {"khatib": 0, "ratio": 0}
    for params in (P, RATIO):
        f_uv = casadi_fns(params)[0]
        for _ in range(400):
            p = rng.uniform(-20, 20, 2)
            theta, dist = rng.uniform(-math.pi, math.pi), rng.uniform(3, 80)
            p_o = p + dist * np.array([math.cos(theta), math.sin(theta)])
            v_o = rng.uniform(-15, 15, 2)
            v = v_o + rel_velocity(theta, rng.uniform(-35, 35), rng.uniform(-8, 8))
            g = velocity_obstacle_geometry(p, v, p_o, v_o, params)
            # the bands: cone edge, apex, centre line, and h near 0 (smooth max(h, 0))
            if min(abs(g["h"] - g["d_v"]), abs(g["s"]), abs(g["h"])) < 1.0 or g["d_v"] < 0.5:
                continue
            got = float(f_uv(np.r_[p, v, p_o, v_o])[0])
            assert got == pytest.approx(velocity_field(p, v, p_o, v_o, params), rel=1e-3, abs=1e-7)
            checked[params.velocity_form] += 1
    assert min(checked.values()) > 100


def test_rho_and_stability_sx_agree_away_from_smoothing_bands():
    f_us = casadi_fns(P)[1]
    rng = np.random.default_rng(3)
    n = 0
    for _ in range(400):
        v_x, v_y, r = rng.uniform(2, 40), rng.uniform(-3, 3), rng.uniform(-1, 1)
        g_r = abs(r) / ENV.r_max(v_x)
        g_v = abs(v_y - ENV.b * r) / ENV.vy_half_width(v_x)
        if abs(g_r - g_v) < 0.2 or min(g_r, g_v) < 0.2:
            continue
        rho, u_s, _ = f_us([v_x, v_y, r])
        assert float(rho) == pytest.approx(ENV.rho(v_x, v_y, r), rel=1e-3)
        assert float(u_s) == pytest.approx(stability_field(float(rho), P), rel=1e-9)
        n += 1
    assert n > 100
    for params in FORMS:
        f_s = casadi_fns(params)[2]
        for rho in (0.0, 0.3, 0.99, 1.1, 1.15, 1.3, 7.0, 1e4):
            assert float(f_s(rho)[0]) == pytest.approx(stability_field(rho, params), rel=1e-12)


@pytest.mark.parametrize("sym", [ca.SX, ca.MX], ids=["SX", "MX"])
def test_casadi_gradients_finite_everywhere(sym):
    theta = 0.4
    dist = 15.0
    p_o = dist * np.array([math.cos(theta), math.sin(theta)])
    s = 12.0
    h = s * math.tan(math.asin(2.0 / dist))
    v_o = np.array([-4.0, 1.0])
    cases = [
        np.r_[0, 0, v_o + rel_velocity(theta, s, 0.3 * h), p_o, v_o],  # inside
        np.r_[0, 0, v_o + rel_velocity(theta, s, 3.0 * h), p_o, v_o],  # outside
        np.r_[0, 0, v_o + rel_velocity(theta, s, h), p_o, v_o],  # on the cone edge
        np.r_[0, 0, v_o + rel_velocity(theta, s, 0.0), p_o, v_o],  # on the centre line
        np.r_[0, 0, v_o, p_o, v_o],  # zero relative velocity (apex)
        np.r_[0, 0, 20, 0, 0, 0, 0, 0],  # coincident centres
        np.r_[0, 0, 20, 0, 2, 0, 0, 0],  # D = R exactly
        np.r_[0, 0, -20, 0, 30, 0, 0, 0],  # moving away
    ]
    rng = np.random.default_rng(11)
    cases += [rng.uniform(-30, 30, 8) for _ in range(30)]
    for params in (P, RATIO):
        f_uv, f_us, f_s = casadi_fns(params, sym)
        for x in cases:
            u, jac = f_uv(x)
            assert np.isfinite(float(u)) and np.all(np.isfinite(np.array(jac))), x
    states = [(20, 0, 0), (20, 30, 0), (20, 0, 3), (0.5, 0.2, 0.1), (-5, 1, 1), (1.0, 0, 0),
              (25, 0.2, 0.2 / ENV.b)]
    states += [tuple(rng.uniform([-10, -20, -5], [60, 20, 5])) for _ in range(30)]
    for params in FORMS:
        f_uv, f_us, f_s = casadi_fns(params, sym)
        for y in states:
            rho, u_s, jac = f_us(y)
            assert all(np.isfinite(float(a)) for a in (rho, u_s)), y
            assert np.all(np.isfinite(np.array(jac))), y
        for rho in (0.0, params.rho_star, 1.0 + params.eps, 50.0):
            assert np.isfinite(float(f_s(rho)[1]))


# ---- grids ----------------------------------------------------------------------------------
def test_relvel_grid():
    p, v, p_o, v_o = np.zeros(2), np.array([20.0, 0.0]), np.array([40.0, 3.0]), np.array([-5, 0.0])
    g = velocity_field_grid_relvel(p, v, p_o, v_o, P, n=41)
    assert g["U_v"].shape == (41, 41) and g["cone_edges"].shape == (2, 2, 2)
    i, j = 13, 30
    w = np.array([g["w_x"][j], g["w_y"][i]])
    assert g["U_v"][i, j] == velocity_field(p, w + v_o, p_o, v_o, P)
    for edge, sign in zip(g["cone_edges"], (1, -1), strict=True):
        angle = math.atan2(edge[1, 1], edge[1, 0])
        assert angle == pytest.approx(math.atan2(3, 40) + sign * math.asin(2 / math.hypot(40, 3)))
    assert np.all(g["U_v"] >= 0) and g["U_v"].max() > 0


def test_road_grid_matches_pointwise_fusion():
    p, v, p_o, v_o = np.zeros(2), np.array([20.0, 0.0]), np.array([40.0, 0.0]), np.array([-5, 0.0])
    g = road_field_grid(p, v, p_o, v_o, 0.3, 0.8, P, x_range=(-10, 50), y_range=(-5, 5), n=(61, 11))
    assert g["U"].shape == (11, 61)
    i, j = 5, 20  # (x, y) = (10, 0): on the obstacle's line, inside VR0
    u_v = velocity_field([g["x"][j], g["y"][i]], v, p_o, v_o, P)
    assert u_v > 0
    assert g["U"][i, j] == pytest.approx(0.3 * stability_field(0.8, P) + 0.7 * u_v)
    g2 = road_field_grid(p, v, p_o, v_o, 0.3, lambda x, y: 0 * x + 0.8, P, n=(61, 11))
    assert g2["U_s"] == pytest.approx(np.full((11, 61), stability_field(0.8, P)))


def test_stability_grid():
    g = stability_field_grid(ENV, 20.0, P, n=41)
    assert g["U_s"].shape == (41, 41)
    assert g["U_s"][20, 20] == pytest.approx(0.0, abs=1e-12)  # envelope centre r = v_y = 0
    assert np.array_equal(g["polygon"], ENV.polygon(20.0))
    inside = g["rho"] < 1
    assert inside.any() and (~inside).any()
    assert g["U_s"][inside].max() <= stability_field(1.0, P) <= g["U_s"][~inside].min()
