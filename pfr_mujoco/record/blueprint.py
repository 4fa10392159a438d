"""The default layout of a recording: bird's-eye view, fields, phase plane, time series, events."""

from __future__ import annotations

import rerun.blueprint as rrb

from . import schema as S


def _series(name: str, paths: list[str]) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(origin="/", contents=[f"/{p}" for p in paths], name=name,
                              plot_legend=rrb.PlotLegend(corner="LeftTop"))


def _samples(*cols: str) -> list[str]:
    return [S.column_path("samples", c) for c in cols]


def _planner(*cols: str) -> list[str]:
    return [S.column_path("planner", c) for c in cols]


def make_blueprint(*, x_range: tuple[float, float], y_range: tuple[float, float],
                   r_extent: float, vy_extent: float) -> rrb.Blueprint:
    """The layout saved in every recording.

    Args:
        x_range, y_range: global extents of the bird's-eye view [m] (the road the ego drives).
        r_extent, vy_extent: half-extents of the phase plane [rad/s, m/s] (fixed, so a spin does
            not zoom the envelope away).
    """
    k = S.WORLD_Y_STRETCH
    bev = rrb.Spatial2DView(
        origin=f"/{S.WORLD}", name="Bird's-eye view: fused field, plan, driven path",
        visual_bounds=rrb.VisualBounds2D(x_range=x_range,
                                         y_range=(-k * y_range[1], -k * y_range[0])))
    relvel = rrb.Spatial2DView(origin=f"/{S.RELVEL}", name="Velocity field U_v (w = v - v_o) + VR0")
    kr = S.PHASE_R_STRETCH
    phase = rrb.Spatial2DView(
        origin=f"/{S.PHASE}", name=f"Phase plane (r x{kr:g} [rad/s], v_y [m/s])",
        visual_bounds=rrb.VisualBounds2D(x_range=(-kr * r_extent, kr * r_extent),
                                         y_range=(-vy_extent, vy_extent)))
    stability = rrb.Vertical(
        _series("Yaw rate and +-r_max [rad/s]", _samples("yaw_rate") + [S.R_MAX_POS, S.R_MAX_NEG]),
        _series("Sideslip and +-beta_max [rad]",
                _samples("sideslip") + [S.BETA_MAX_POS, S.BETA_MAX_NEG]),
        _series("rho (envelope gauge)", _samples("rho") + [S.RHO_LIMIT]),
        name="Stability")
    planner = rrb.Vertical(
        _series("Fields U_v, U_s, c0", _planner("u_v", "u_s", "c0")),
        _series("t_c [s]", _planner("t_c")),
        _series("Solve times [ms]", [S.column_path("planner", "solve_ms"),
                                     S.column_path("tracker", "solve_ms")]),
        _series("Status: planner success / fallback, tracker ok",
                _planner("success", "fallback") + [S.column_path("tracker", "status_ok")]),
        name="Planner internals")
    vehicle = rrb.Vertical(
        _series("Distance, clearance, safe distance [m]",
                _samples("distance", "clearance") + [S.SAFE_DISTANCE]),
        _series("Steer command and actual [rad]", _samples("steer_cmd", "steer")),
        _series("Speed [m/s]", _samples("speed") + [S.column_path("tracker", "v_ref")]),
        name="Safety and control")
    events = rrb.TextLogView(origin=f"/{S.EVENTS}", name="Events")
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(bev, rrb.Horizontal(phase, relvel), events, row_shares=[2, 3, 1]),
            rrb.Tabs(stability, planner, vehicle, active_tab=0),
            column_shares=[3, 2]),
        rrb.TimePanel(expanded=True, timeline=S.SIM_TIME, play_state="following"),
        rrb.SelectionPanel(expanded=False),
        rrb.BlueprintPanel(expanded=False),
        auto_views=False,
    )
