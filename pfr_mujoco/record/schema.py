"""The recording schema: every entity path, timeline and property name of ``run.rrd``.

This module is an API (listed in the README): tools that read recordings rely on these names.
Bump :data:`SCHEMA_VERSION` when a name or a meaning changes.

Frames: the bird's-eye world is the global road frame (X along the road, Y to the left) [m]; the
2D views are y-down, so each 2D space has a static flip (and stretch) transform on its ``plane``
child entity and the data stay in their own units.
"""

from __future__ import annotations

from ..sim.trace import PLANNER_COLUMNS, SAMPLE_COLUMNS, TRACKER_COLUMNS

SCHEMA_VERSION = 1
"""Version of this schema, stored in the ``schema`` recording property [-]."""
APPLICATION_ID = "pfr_mujoco"
"""Rerun application id of every recording (the blueprint is stored for it) [-]."""

# ---- timelines --------------------------------------------------------------------------------
SIM_TIME = "sim_time"
"""Simulated time (duration timeline) [s]."""
STEP = "step"
"""Planning-step index (sequence timeline) [-]."""

# ---- the lossless trace (what read_trace rebuilds a Trace from) -------------------------------
TRACE = "trace"
TRACE_SAMPLES = f"{TRACE}/samples"
"""``trace/samples/<column>``: Scalars (float64) on sim_time, one entity per SAMPLE_COLUMNS entry."""
TRACE_TRACKER = f"{TRACE}/tracker"
"""``trace/tracker/<column>``: Scalars (float64) on sim_time, one per TRACKER_COLUMNS entry."""
TRACE_PLANNER = f"{TRACE}/planner"
"""``trace/planner/<column>``: Scalars (float64) on sim_time and step, one per PLANNER_COLUMNS."""
TRACE_PLANS = f"{TRACE}/plans"
"""AnyValues on step: ``x``, ``y`` (float64 planned path), ``source``, ``status``."""
TRACE_EVENTS = f"{TRACE}/events"
"""AnyValues on sim_time: ``t`` (float64), ``kind``, ``message``: the Trace's own events."""
TRACE_META = f"{TRACE}/meta"
"""Static TextDocument: trace.meta as JSON (also the ``trace_meta`` property)."""

TABLES = {"samples": (TRACE_SAMPLES, SAMPLE_COLUMNS), "tracker": (TRACE_TRACKER, TRACKER_COLUMNS),
          "planner": (TRACE_PLANNER, PLANNER_COLUMNS)}
"""Trace table name -> (entity prefix, columns)."""


def column_path(table: str, column: str) -> str:
    """Entity path of one trace column, e.g. ``trace/samples/rho``."""
    return f"{TABLES[table][0]}/{column}"


# ---- derived series for the plots (bounds drawn next to the trace columns) ----------------------
BOUNDS = "bounds"
R_MAX_POS, R_MAX_NEG = f"{BOUNDS}/r_max_pos", f"{BOUNDS}/r_max_neg"
"""+- r_max(v_x) on sim_time [rad/s]."""
BETA_MAX_POS, BETA_MAX_NEG = f"{BOUNDS}/beta_max_pos", f"{BOUNDS}/beta_max_neg"
"""+- beta_max(v_x) on sim_time [rad]."""
RHO_LIMIT = f"{BOUNDS}/rho_limit"
"""The check's rho limit on sim_time [-]."""
SAFE_DISTANCE = f"{BOUNDS}/safe_distance"
"""The check's safe distance on sim_time [m]."""

# ---- bird's-eye world ------------------------------------------------------------------------------
WORLD = "world"
"""Origin of the bird's-eye 2D view."""
WORLD_PLANE = f"{WORLD}/plane"
"""Static Transform3D: flip Y (the view is y-down) and stretch it by WORLD_Y_STRETCH."""
WORLD_Y_STRETCH = 2.0
"""Display stretch of the lateral axis in the bird's-eye view (a 7 m road next to 200 m) [-]."""
ROAD_EDGES = f"{WORLD_PLANE}/road/edges"
ROAD_LANES = f"{WORLD_PLANE}/road/lane_lines"
FIELD_FUSED = f"{WORLD_PLANE}/fields/fused"
"""DepthImage (colormapped) of the fused field U over the road ahead, every Nth planning step after
detection; its Transform3D maps pixels to metres."""
DRIVEN = f"{WORLD_PLANE}/driven_path"
"""LineStrips2D on sim_time/step: the path driven so far."""
PLAN = f"{WORLD_PLANE}/plan"
"""LineStrips2D on step: the planned path over the horizon (colour by plan source)."""
EGO = f"{WORLD_PLANE}/ego"
"""LineStrips2D on sim_time: the ego body outline (box at its pose)."""
OBSTACLE = f"{WORLD_PLANE}/obstacle"
"""LineStrips2D on sim_time: the obstacle body outline."""
DETECTION = f"{WORLD_PLANE}/detection"
"""Points2D + line from the ego to the obstacle at the detection moment."""

# ---- relative-velocity plane -------------------------------------------------------------------------
RELVEL = "relvel"
"""Origin of the relative-velocity 2D view (w = v - v_o) [m/s]."""
RELVEL_PLANE = f"{RELVEL}/plane"
FIELD_VELOCITY = f"{RELVEL_PLANE}/velocity_field"
"""DepthImage of U_v over the relative-velocity plane, every Nth planning step after detection."""
VR0_CONE = f"{RELVEL_PLANE}/vr0_cone"
"""LineStrips2D: the two edges of the collision cone VR0."""
W_REL = f"{RELVEL_PLANE}/w_rel"
"""Points2D: the current relative velocity."""

# ---- stability phase plane ---------------------------------------------------------------------------
PHASE = "phase"
"""Origin of the (r, v_y) phase-plane 2D view (x = r [rad/s], y = v_y [m/s])."""
PHASE_PLANE = f"{PHASE}/plane"
PHASE_R_STRETCH = 4.0
"""Display stretch of the r axis (r ~ 0.5 rad/s next to v_y ~ 2 m/s) [-]."""
ENVELOPE_POLYGON = f"{PHASE_PLANE}/envelope"
"""LineStrips2D on sim_time: the envelope at the current speed."""
PHASE_TRAJECTORY = f"{PHASE_PLANE}/trajectory"
"""LineStrips2D on sim_time: the (r, v_y) trajectory so far."""
PHASE_OUTSIDE = f"{PHASE_PLANE}/outside"
"""Points2D on sim_time: the samples so far with rho > rho_limit (red)."""
PHASE_STATE = f"{PHASE_PLANE}/state"
"""Points2D on sim_time: the current state."""

# ---- text ------------------------------------------------------------------------------------------------
EVENTS = "events"
"""TextLog on sim_time: detection, fallbacks, envelope exits/returns, collision, faults, verdict."""
VERDICT = "verdict"
"""Static TextDocument: the live verdict as JSON (informative; ``check`` recomputes it)."""

# ---- recording properties (``rec.send_property`` names) -----------------------------------------------
PROP_SCHEMA = "schema"
"""``version`` (schema version), ``application`` [-]."""
PROP_SCENARIO = "scenario"
"""``json``: the scenario as a nested dict (config.scenario_to_dict)."""
PROP_VEHICLE = "vehicle"
"""``json``: the vehicle parameters."""
PROP_PROVENANCE = "provenance"
"""``seed``, ``planner``, ``git_revision``, ``pfr_mujoco``, ``mujoco``, ``casadi``, ``osqp``, ``rerun``."""
PROP_TRACE_META = "trace_meta"
"""``json``: trace.meta (safe_distance, rho_limit, scenario, planner, seed, y_ref, ...)."""
PROPERTIES_ENTITY = "__properties"
"""Where Rerun stores recording properties (``/__properties/<name>``)."""
