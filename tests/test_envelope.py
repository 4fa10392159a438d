"""The stability envelope: closed forms of method.md section 1."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from pfr_mujoco.envelope import Envelope
from pfr_mujoco.vehicle import G, ParameterError, VehicleParams


@pytest.fixture
def env():
    return Envelope.from_vehicle(VehicleParams(), mu=0.85)


def test_r_max_is_mu_g_over_vx_with_static_loads(env):
    for vx in (5.0, 15.0, 30.0):
        assert env.r_max(vx) == pytest.approx(0.85 * G / vx, rel=1e-12)


def test_alpha_sat_is_fiala_saturation(env):
    v = VehicleParams()
    fzf, fzr = v.static_axle_loads
    assert env.alpha_sat_rear == pytest.approx(math.atan(3 * 0.85 * fzr / v.cornering_stiffness_rear))
    assert env.alpha_sat_front == pytest.approx(math.atan(3 * 0.85 * fzf / v.cornering_stiffness_front))


def test_rho_zero_at_centre_and_one_on_polygon(env):
    assert env.rho(20.0, 0.0, 0.0) == 0.0
    poly = env.polygon(20.0)
    rho = env.rho(20.0, poly[:, 1], poly[:, 0])
    np.testing.assert_allclose(rho, 1.0, rtol=1e-12)
    # edge midpoints are on the boundary too, and scaled points scale rho
    mid = 0.5 * (poly[:-1] + poly[1:])
    np.testing.assert_allclose(env.rho(20.0, mid[:, 1], mid[:, 0]), 1.0, rtol=1e-12)
    np.testing.assert_allclose(env.rho(20.0, 1.3 * mid[:, 1], 1.3 * mid[:, 0]), 1.3, rtol=1e-12)


def test_rho_nan_below_v_min(env):
    out = env.rho(np.array([0.0, 0.5, 0.99, 1.0, 10.0]), 0.0, 0.1)
    assert np.isnan(out[:3]).all()
    assert np.isfinite(out[3:]).all()


@given(st.floats(1.0, 60.0), st.floats(-5, 5), st.floats(-2, 2), st.floats(0.01, 10))
def test_rho_is_a_gauge(vx, vy, r, k):
    """rho is positively homogeneous in (v_y, r) at fixed v_x: rho(k x) = k rho(x)."""
    env = Envelope.from_vehicle(VehicleParams(), mu=0.85)
    assert env.rho(vx, k * vy, k * r) == pytest.approx(k * env.rho(vx, vy, r), rel=1e-9, abs=1e-12)


def test_lower_friction_shrinks_the_envelope():
    v = VehicleParams()
    dry, wet = Envelope.from_vehicle(v, mu=0.85), Envelope.from_vehicle(v, mu=0.4)
    assert wet.rho(20.0, 0.2, 0.2) > dry.rho(20.0, 0.2, 0.2)


@pytest.mark.parametrize("mu", [0.0, -0.1, float("nan"), 2.5])
def test_bad_mu_refused(mu):
    with pytest.raises(ParameterError, match="mu"):
        Envelope.from_vehicle(VehicleParams(), mu=mu)


@given(st.floats(-5, 60), st.floats(-5, 5), st.floats(-2, 2))
def test_scalar_fast_path_equals_the_vectorised_forms(vx, vy, r):
    env = Envelope.from_vehicle(VehicleParams(), mu=0.85)
    rho, r_max, beta_max = env.scalar(vx, vy, r)
    if vx < env.v_min:
        assert math.isnan(rho) and math.isnan(r_max) and math.isnan(beta_max)
        return
    assert rho == pytest.approx(env.rho(vx, vy, r), rel=1e-12, abs=1e-15)
    assert r_max == pytest.approx(float(env.r_max(vx)), rel=1e-12)
    assert beta_max == pytest.approx(float(env.beta_max(vx)), rel=1e-12)
