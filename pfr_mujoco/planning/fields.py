"""Potential velocity and stability fields and their fusion (method.md sections 2-4).

Numpy forms (exact, vectorised) for simulation, checks and plots; CasADi forms (smoothed, for
``casadi.SX`` and ``casadi.MX`` scalars and 2-vectors) for the planner's NLP. The smoothed forms
agree with the exact ones to exponentially small error away from the smoothing bands (the cone edge
``h = d_v``, the cone apex ``s = 0``, the centre line ``d_v = 0``, the corners of the envelope and
``v_x = v_min``) and have finite derivatives everywhere.

Field grids for inspection (heatmaps) are plain dicts of numpy arrays with their axis vectors.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..envelope import Envelope

VELOCITY_FORMS = ("khatib", "ratio")
STABILITY_FORMS = ("khatib", "exp", "quadratic")
FUSION_FORMS = ("convex", "additive")
_D_EPS = 1e-6
"""Floor of the CasADi obstacle distance, sqrt(D^2 + eps^2), so D = 0 has a gradient [m]."""


@dataclass(frozen=True)
class FieldParams:
    """Parameters of the velocity field, the stability field and their fusion."""

    safe_distance: float = 2.0
    """Safe distance R that sets the collision-cone half-angle (eq 7) [m]."""
    phi_max: float = math.radians(80.0)
    """Largest half-angle of the velocity region VR0 (eq 7) [rad]."""
    c1: float = 0.05
    """Offset of the distances in the velocity field, keeps 1/(d_v + c1) finite [m/s]."""
    c2: float = 0.02
    """Velocity-field intensity [m^2/s^2 for "khatib", - for "ratio"]. The "khatib" peak on the
    centre line is about 0.5 c2 / c1^2 = 4.0, so a head-on approach at 10-35 m/s closing speed gives
    U_v of about 3-4 at 20-50 m (and "ratio" gives 0.3-2.8 there)."""
    velocity_form: str = "khatib"
    """"khatib": 0.5 c2 (1/(d_v+c1) - 1/(h+c1))^2 inside VR0, else 0; "ratio": c2 2h/(d_v+c1) for
    s > 0 (nonzero also outside the cone, decaying with d_v)."""
    c3: float = 0.5
    """Stability-field intensity [-]. With eps = 0.2 "khatib" gives U_s(rho = 1) = 8.68 c3 = 4.34,
    the size of the velocity field's head-on peak, so the convex fusion trades like with like."""
    eps: float = 0.2
    """Margin of the stability barrier beyond the envelope boundary rho = 1 [-]."""
    delta: float = 0.05
    """The barrier is continued C1-linearly past rho* = 1 + eps - delta [-]; 0 < delta < eps."""
    stability_form: str = "khatib"
    """"khatib": 0.5 c3 (1/(1+eps-rho) - 1/(1+eps))^2; "exp": c3 (exp((rho-1)/eps) - exp(-1/eps))
    (shifted so U_s(0) = 0); "quadratic": c3 rho^2. "khatib" and "exp" are linear past rho*."""
    smooth_k: float = 20.0
    """Sharpness of the CasADi smooth indicators, |.| and max over velocities [s/m]: a sigmoid
    sigma(k x) is within 1e-3 of the step for |x| > 0.35 m/s, small next to cone half-widths of
    0.4-7 m/s."""
    smooth_k_rho: float = 50.0
    """Sharpness of the CasADi smooth max/min/|.| of dimensionless quantities (rho's two gauges,
    R/D against sin(phi_max)) [-]: the smooth max overestimates by at most ln(2)/k = 0.014."""
    fusion_form: str = "convex"
    """"convex": U = c0 U_s + (1 - c0) U_v; "additive": U = U_v + c0 U_s (eq 20)."""
    tc_max: float = 5.0
    """Time to collision used when the obstacle is not closing, and the fusion's t_c range [s]."""

    def validate(self) -> None:
        """Raise ValueError naming the first bad field."""
        for name in ("safe_distance", "c1", "c2", "c3", "eps", "delta", "smooth_k",
                     "smooth_k_rho", "tc_max"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"fields.{name} must be > 0, got {value!r}")
        if not (0.0 < self.phi_max < math.pi / 2):
            raise ValueError(f"fields.phi_max must be in (0, pi/2), got {self.phi_max!r}")
        if not self.delta < self.eps:
            raise ValueError(f"fields.delta must be < fields.eps, got {self.delta!r}")
        for name, allowed in (("velocity_form", VELOCITY_FORMS),
                              ("stability_form", STABILITY_FORMS), ("fusion_form", FUSION_FORMS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"fields.{name} must be one of {allowed}, got "
                                 f"{getattr(self, name)!r}")

    @property
    def rho_star(self) -> float:
        """Start of the linear continuation of the barrier, 1 + eps - delta [-]."""
        return 1.0 + self.eps - self.delta


def _out(x: np.ndarray):
    return x if x.ndim else float(x)


# ---- numpy: velocity field (eqs 6-10) -------------------------------------------------------
def velocity_obstacle_geometry(p, v, p_o, v_o, params: FieldParams) -> dict:
    """Velocity-obstacle geometry of the AV against one obstacle (eqs 6-9).

    Args:
        p, v: AV global position [m] and velocity [m/s], arrays (..., 2).
        p_o, v_o: obstacle position [m] and velocity [m/s], (..., 2), broadcast against p, v.
        params: field parameters (safe_distance, phi_max).

    Returns:
        dict of arrays (broadcast leading shape): ``theta`` azimuth of the obstacle [rad], ``phi``
        cone half-angle [rad], ``s`` relative velocity along the axis [m/s], ``d_v`` its distance
        to the centre line [m/s], ``h`` cone half-width at s [m/s], ``D`` centre distance [m].
    """
    p, v, p_o, v_o = (np.asarray(a, dtype=float) for a in (p, v, p_o, v_o))
    d = p_o - p
    dist = np.hypot(d[..., 0], d[..., 1])
    theta = np.arctan2(d[..., 1], d[..., 0])
    with np.errstate(divide="ignore"):
        phi = np.arcsin(np.minimum(params.safe_distance / dist, math.sin(params.phi_max)))
    w = v - v_o
    c, sn = np.cos(theta), np.sin(theta)
    s = c * w[..., 0] + sn * w[..., 1]
    d_v = np.abs(sn * w[..., 0] - c * w[..., 1])
    return {"theta": theta, "phi": phi, "s": s, "d_v": d_v, "h": s * np.tan(phi), "D": dist}


def velocity_field(p, v, p_o, v_o, params: FieldParams):
    """Potential velocity field U_v of one obstacle (eq 10) [-]; shapes as in the geometry."""
    g = velocity_obstacle_geometry(p, v, p_o, v_o, params)
    s, d_v, h = g["s"], g["d_v"], g["h"]
    hp = np.maximum(h, 0.0)  # h only matters for s > 0; keeps 1/(h + c1) finite elsewhere
    if params.velocity_form == "khatib":
        inside = (s > 0) & (d_v < h)
        u = 0.5 * params.c2 * (1.0 / (d_v + params.c1) - 1.0 / (hp + params.c1)) ** 2
        return _out(np.where(inside, u, 0.0))
    if params.velocity_form == "ratio":
        return _out(np.where(s > 0, params.c2 * 2.0 * hp / (d_v + params.c1), 0.0))
    raise ValueError(f"fields.velocity_form must be one of {VELOCITY_FORMS}")


def velocity_field_sum(p, v, obstacles_p: Sequence, obstacles_v: Sequence, params: FieldParams):
    """Sum of :func:`velocity_field` over obstacles (lists of (..., 2) positions, velocities)."""
    total = np.zeros(np.broadcast_shapes(np.shape(p)[:-1], np.shape(v)[:-1]))
    for p_o, v_o in zip(obstacles_p, obstacles_v, strict=True):
        total = total + velocity_field(p, v, p_o, v_o, params)
    return _out(np.asarray(total))


# ---- numpy: stability field (eq 16), time to collision, fusion (eq 20) ---------------------
def _barrier(rho, params: FieldParams, exp=np.exp):
    """The barrier forms below rho* (valid for numpy arrays and CasADi expressions)."""
    if params.stability_form == "khatib":
        e1 = 1.0 + params.eps
        return 0.5 * params.c3 * (1.0 / (e1 - rho) - 1.0 / e1) ** 2
    if params.stability_form == "exp":
        return params.c3 * (exp((rho - 1.0) / params.eps) - math.exp(-1.0 / params.eps))
    if params.stability_form == "quadratic":
        return params.c3 * rho**2
    raise ValueError(f"fields.stability_form must be one of {STABILITY_FORMS}")


def _barrier_slope(rho: float, params: FieldParams) -> float:
    if params.stability_form == "khatib":
        e1 = 1.0 + params.eps
        return params.c3 * (1.0 / (e1 - rho) - 1.0 / e1) / (e1 - rho) ** 2
    if params.stability_form == "exp":
        return params.c3 / params.eps * math.exp((rho - 1.0) / params.eps)
    return 2.0 * params.c3 * rho


def stability_field(rho, params: FieldParams):
    """Potential stability field U_s(rho) (eq 16) [-], vectorised.

    Monotone in rho >= 0 and zero at the envelope centre. "khatib" and "exp" are continued
    C1-linearly past rho* = 1 + eps - delta, so U_s is finite for every finite rho. Negative rho
    (not a gauge value) is treated as 0; NaN rho (v_x < v_min, the envelope is not evaluated: the
    car is not in a handling regime) gives U_s = 0.
    """
    rho = np.asarray(rho, dtype=float)
    r = np.where(np.isnan(rho), 0.0, np.maximum(rho, 0.0))
    if params.stability_form == "quadratic":
        return _out(np.asarray(_barrier(r, params)))
    rs = params.rho_star
    below = _barrier(np.minimum(r, rs), params)
    u_star = float(_barrier(rs, params))
    above = u_star + _barrier_slope(rs, params) * (r - rs)
    return _out(np.where(r < rs, below, above))


def time_to_collision(p, v, p_o, v_o, tc_max: float = 5.0):
    """Time to collision t_c = D / v_c (method.md section 4) [s], in [0, tc_max].

    ``v_c = -(p_o - p).(v_o - v) / D`` is the closing speed; ``t_c = tc_max`` when ``v_c <= 0`` and
    ``t_c = 0`` when the centres coincide. Shapes as in :func:`velocity_obstacle_geometry`.
    """
    p, v, p_o, v_o = (np.asarray(a, dtype=float) for a in (p, v, p_o, v_o))
    d = p_o - p
    d2 = np.sum(d * d, axis=-1)
    closing = np.sum(d * (v - v_o), axis=-1)  # = D v_c
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(closing > 0, d2 / closing, np.inf)
    t = np.where(d2 == 0, 0.0, t)
    return _out(np.minimum(t, tc_max))


def fused_field(U_v, U_s, c0, form: str = "convex"):
    """Fused field (eq 20): "convex" c0 U_s + (1 - c0) U_v, or "additive" U_v + c0 U_s [-]."""
    if form == "convex":
        return c0 * U_s + (1.0 - c0) * U_v
    if form == "additive":
        return U_v + c0 * U_s
    raise ValueError(f"fields.fusion_form must be one of {FUSION_FORMS}, got {form!r}")


# ---- CasADi (smoothed) forms ----------------------------------------------------------------
def _softplus(x):
    # log(1 + e^x) written so that it neither overflows nor loses its derivative at 0
    return ca.fmax(x, 0) + ca.log1p(ca.exp(-ca.fabs(x)))


def _sigmoid(x):
    return 0.5 * (1.0 + ca.tanh(0.5 * x))


def _smax(a, b, k: float):
    """Smooth max, >= max(a, b), overestimates by at most ln(2)/k."""
    return b + _softplus(k * (a - b)) / k


def _smin(a, b, k: float):
    """Smooth min, <= min(a, b)."""
    return b - _softplus(k * (b - a)) / k


def _sabs(x, k: float):
    """Smooth |x| = x tanh(k x): exact to 2|x| exp(-2k|x|), zero slope at 0."""
    return x * ca.tanh(k * x)


def velocity_field_sx(p, v, p_o, v_o, params: FieldParams):
    """Smoothed velocity field of one obstacle for the NLP (CasADi SX/MX; 2-vector arguments).

    The indicators of ``s > 0`` and ``d_v < h`` become sigmoids of sharpness ``smooth_k``,
    ``|.|`` becomes x tanh(k x), ``min(R/D, sin(phi_max))`` a smooth min and D is floored at 1e-6 m.
    """
    k, kr = params.smooth_k, params.smooth_k_rho
    dx, dy = p_o[0] - p[0], p_o[1] - p[1]
    dist = ca.sqrt(dx**2 + dy**2 + _D_EPS**2)
    c, sn = dx / dist, dy / dist
    q = _smin(params.safe_distance / dist, math.sin(params.phi_max), kr)  # sin(phi) < 1
    tan_phi = q / ca.sqrt(1.0 - q**2)
    wx, wy = v[0] - v_o[0], v[1] - v_o[1]
    s = c * wx + sn * wy
    d_v = _sabs(sn * wx - c * wy, k)
    h = s * tan_phi
    hp = _smax(h, 0.0, k)
    if params.velocity_form == "khatib":
        u = 0.5 * params.c2 * (1.0 / (d_v + params.c1) - 1.0 / (hp + params.c1)) ** 2
        return u * _sigmoid(k * (h - d_v)) * _sigmoid(k * s)
    if params.velocity_form == "ratio":
        return params.c2 * 2.0 * hp / (d_v + params.c1) * _sigmoid(k * s)
    raise ValueError(f"fields.velocity_form must be one of {VELOCITY_FORMS}")


def rho_sx(v_x, v_y, r, env: Envelope, params: FieldParams):
    """Smoothed envelope gauge (CasADi) of :meth:`Envelope.rho`, defined at every speed.

    ``v_x`` is replaced by a smooth max(v_x, v_min) [m/s]; the |.| and the max of the two gauges
    are smoothed with ``smooth_k_rho`` (an overestimate of at most ln(2)/k near the corners).
    """
    vx = _smax(v_x, env.v_min, params.smooth_k)
    L = env.wheelbase
    # both axle bounds scale as 1/v_x, so their min is taken exactly on the constants
    k_r = min(env.eta_front * env.mu * env.fz_front * L / (env.mass * env.b),
              env.eta_rear * env.mu * env.fz_rear * L / (env.mass * env.a))
    g_r = _sabs(r * vx / k_r, params.smooth_k_rho)
    g_v = _sabs((v_y - env.b * r) / (vx * math.tan(env.alpha_sat_rear)), params.smooth_k_rho)
    return _smax(g_r, g_v, params.smooth_k_rho)


def stability_field_sx(rho, params: FieldParams):
    """Stability field of a CasADi rho; same value as :func:`stability_field` for rho >= 0."""
    if params.stability_form == "quadratic":
        return _barrier(rho, params, exp=ca.exp)
    rs = params.rho_star
    # min/max keep both pieces finite; their derivatives sum to the C1 slope at rho*
    return (_barrier(ca.fmin(rho, rs), params, exp=ca.exp)
            + _barrier_slope(rs, params) * ca.fmax(rho - rs, 0.0))


def fused_field_sx(U_v, U_s, c0, params: FieldParams):
    """Fused field (eq 20) of CasADi expressions, in ``params.fusion_form``."""
    return fused_field(U_v, U_s, c0, params.fusion_form)


# ---- grids for inspection -------------------------------------------------------------------
def velocity_field_grid_relvel(p, v, p_o, v_o, params: FieldParams, *, n: int = 81,
                               span: float | None = None) -> dict:
    """U_v over the relative-velocity plane w = v - v_o, positions fixed (single AV, obstacle).

    Returns:
        ``w_x``, ``w_y`` axes (n,) [m/s]; ``U_v`` (n, n) indexed [i_y, i_x]; ``w_rel`` the current
        relative velocity (2,) [m/s]; ``cone_edges`` (2, 2, 2): the two VR0 edges as polylines from
        the apex at w = 0 [m/s] (add ``v_o`` for the AV's own velocity plane); ``theta``, ``phi``
        [rad]; ``span`` [m/s] (default max(1.25 |w_rel|, 10 m/s)).
    """
    v, v_o = np.asarray(v, dtype=float), np.asarray(v_o, dtype=float)
    g = velocity_obstacle_geometry(p, v, p_o, v_o, params)
    w = v - v_o
    if span is None:
        span = max(1.25 * float(np.hypot(*w)), 10.0)
    ax = np.linspace(-span, span, n)
    wx, wy = np.meshgrid(ax, ax)
    u = velocity_field(p, np.stack([wx, wy], axis=-1) + v_o, p_o, v_o, params)
    theta, phi = float(g["theta"]), float(g["phi"])
    reach = span * math.sqrt(2.0)
    edges = np.array([[[0.0, 0.0], [reach * math.cos(a), reach * math.sin(a)]]
                      for a in (theta + phi, theta - phi)])
    return {"w_x": ax, "w_y": ax, "U_v": u, "w_rel": w, "cone_edges": edges,
            "theta": theta, "phi": phi, "span": span}


def road_field_grid(p, v, p_o, v_o, c0: float, rho_fn_or_value: Callable | float,
                    params: FieldParams, *, x_range: tuple[float, float] | None = None,
                    y_range: tuple[float, float] | None = None,
                    n: int | tuple[int, int] = 101) -> dict:
    """Bird's-eye fused field: the AV placed at each grid point with its current velocity.

    Args:
        p, v, p_o, v_o: current AV and obstacle position [m] and velocity [m/s], (2,).
        c0: fusion weight held over the grid [-].
        rho_fn_or_value: envelope gauge, a number or a function ``rho(X, Y)`` of grid arrays.
        params: field parameters (its ``fusion_form`` is used).
        x_range, y_range: global extents [m]; default 10 m behind to 60 m ahead, +-8 m.
        n: points per axis, or (n_x, n_y).

    Returns:
        ``x`` (n_x,), ``y`` (n_y,) [m]; ``U_v``, ``U_s``, ``U`` (n_y, n_x); ``c0``.
    """
    p = np.asarray(p, dtype=float)
    nx, ny = (n, n) if isinstance(n, int) else n
    x_range = x_range or (p[0] - 10.0, p[0] + 60.0)
    y_range = y_range or (p[1] - 8.0, p[1] + 8.0)
    xs, ys = np.linspace(*x_range, nx), np.linspace(*y_range, ny)
    gx, gy = np.meshgrid(xs, ys)
    u_v = velocity_field(np.stack([gx, gy], axis=-1), v, p_o, v_o, params)
    rho = rho_fn_or_value(gx, gy) if callable(rho_fn_or_value) else rho_fn_or_value
    u_s = np.broadcast_to(stability_field(rho, params), u_v.shape)
    u = fused_field(u_v, u_s, c0, params.fusion_form)
    return {"x": xs, "y": ys, "U_v": u_v, "U_s": u_s, "U": u, "c0": float(c0)}


def stability_field_grid(env: Envelope, v_x: float, params: FieldParams, *, n: int = 81,
                         margin: float = 1.5) -> dict:
    """U_s and rho over the (r, v_y) plane at speed v_x, with the envelope polygon.

    Returns:
        ``r`` (n,) [rad/s] and ``v_y`` (n,) [m/s] axes spanning ``margin`` times the envelope;
        ``rho``, ``U_s`` (n, n) indexed [i_vy, i_r]; ``polygon`` (5, 2) [rad/s, m/s]; ``v_x``.
    """
    poly = env.polygon(v_x)
    r_ext, vy_ext = margin * np.abs(poly).max(axis=0)
    rs, vys = np.linspace(-r_ext, r_ext, n), np.linspace(-vy_ext, vy_ext, n)
    gr, gvy = np.meshgrid(rs, vys)
    rho = np.asarray(env.rho(v_x, gvy, gr))
    return {"r": rs, "v_y": vys, "rho": rho, "U_s": stability_field(rho, params),
            "polygon": poly, "v_x": float(v_x)}
