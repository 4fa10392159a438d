"""The Rerun recorder: a passive sink of the closed loop that writes ``run.rrd``.

Almost everything is sent at the end with ``send_columns`` from the finished Trace; per planning
step only the field heatmaps are computed (every ``field_every``-th step after detection), since
they are not in the Trace. The file is written as ``run.rrd.part`` and renamed once the stream is
disconnected (only then does it carry its footer), so a crash never leaves a file that looks whole.

Determinism: no log time/tick, no automatic properties, no batching, fixed recording id; the
content is a function of the Trace, so the same Trace always gives a ``rerun rrd compare``-equal
file (two live runs still differ in their wall-clock solve times).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
from importlib import metadata
from pathlib import Path

import numpy as np
import rerun as rr

from ..envelope import Envelope
from ..planning import fields
from . import schema as S
from .blueprint import make_blueprint

FIELD_EVERY = 5
"""Default: compute the field heatmaps every 5th planning step after detection [-]."""
FIELD_U_MAX = 5.0
"""Top of the heatmap colour scale (the head-on velocity-field peak is about 4) [-]."""
DISPLAY_R_MAX = 1.5
"""The +-r_max curves are clipped here for display (r_max grows as 1/v_x) [rad/s]."""
DISPLAY_BETA_MAX = 0.5
"""The +-beta_max curves are clipped here for display [rad]."""
_COLORS = {"mpc": (40, 200, 80), "shifted": (255, 170, 0), "braking": (230, 40, 40),
           "none": (128, 128, 128)}
_LEVELS = {"detection": "INFO", "fallback": "WARN", "collision": "ERROR", "fault": "ERROR",
           "interrupted": "WARN", "mujoco_warning": "WARN", "envelope_exit": "WARN",
           "envelope_return": "INFO", "verdict": "INFO", "aborted": "ERROR", "recorder": "WARN"}


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "unknown"


def git_revision() -> str:
    """``git rev-parse HEAD`` of the source tree, or "unknown"."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent,
                             capture_output=True, text=True, timeout=5, check=False)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    rev = out.stdout.strip()
    return rev if out.returncode == 0 and rev else "unknown"


def _json(obj) -> str:
    return json.dumps(obj, sort_keys=True, default=str)


def _outlines(x, y, yaw, length: float, width: float) -> np.ndarray:
    """Closed box outlines (n, 5, 2) at poses (x, y, yaw) [m, m, rad]."""
    hl, hw = length / 2, width / 2
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw], [hl, hw]])
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    gx = x[:, None] + c * local[:, 0] - s * local[:, 1]
    gy = y[:, None] + s * local[:, 0] + c * local[:, 1]
    return np.stack([gx, gy], axis=-1)


def _env_events(t: np.ndarray, rho: np.ndarray, limit: float) -> list[tuple[float, str, str]]:
    """Envelope exits and returns (rho crossing the limit; NaN counts as inside)."""
    out = np.isfinite(rho) & (rho > limit)
    events = []
    for k in np.flatnonzero(np.diff(out.astype(int), prepend=0)):
        if out[k]:
            events.append((float(t[k]), "envelope_exit", f"left the envelope (rho {rho[k]:.3f})"))
        else:
            events.append((float(t[k]), "envelope_return", "back inside the envelope"))
    return events


class Recorder:
    """Sink of :meth:`~pfr_mujoco.sim.loop.ClosedLoop.run` that writes a Rerun recording.

    Args:
        path: the final ``.rrd`` path; ``<path>.part`` is written until :meth:`close`.
        scenario: the validated scenario (properties, road, view extents).
        planner: planner name (a property).
        field_every: heatmap period in planning steps (0 disables the heatmaps) [-].
    """

    def __init__(self, path, *, scenario, planner: str = "pfr", field_every: int = FIELD_EVERY):
        self.path = Path(path)
        self.part = self.path.with_name(self.path.name + ".part")
        self.scenario = scenario
        self.field_every = int(field_every)
        self._first_detect_step: int | None = None
        self._closed = False
        self._notes: list[tuple[float, str, str]] = []
        sc = scenario
        self.envelope = Envelope.from_vehicle(sc.vehicle, mu=sc.mu)
        self.rec = rr.RecordingStream(S.APPLICATION_ID, recording_id=f"{sc.name}-{planner}-{sc.seed}",
                                      send_properties=False,
                                      batcher_config=rr.ChunkBatcherConfig.NEVER())
        self.rec.set_log_time_enabled(False)
        self.rec.set_log_tick_enabled(False)
        T = sc.sim.duration
        xs = (sc.ego.x0, sc.ego.x0 + sc.ego.speed * T, sc.obstacle.x0,
              sc.obstacle.x0 + sc.obstacle.speed * T)
        poly = self.envelope.polygon(max(sc.ego.speed, self.envelope.v_min))
        r_ext, vy_ext = 2.0 * np.abs(poly).max(axis=0)
        bp = make_blueprint(x_range=(max(min(xs), sc.road.x_start) - 10.0,
                                     min(max(xs), sc.road.x_end) + 10.0),
                            y_range=(sc.road.y_right - 1.0, sc.road.y_left + 1.0),
                            r_extent=float(r_ext), vy_extent=float(vy_ext))
        self.part.unlink(missing_ok=True)
        self.rec.save(self.part, default_blueprint=bp)
        self._properties(planner)
        self._static()

    # ---- set-up ----------------------------------------------------------------------------------
    def _properties(self, planner: str) -> None:
        from ..config import scenario_to_dict

        sc, rec = self.scenario, self.rec
        rec.send_recording_name(f"{sc.name} [{planner}] seed {sc.seed}")
        rec.send_property(S.PROP_SCHEMA, rr.AnyValues(version=S.SCHEMA_VERSION,
                                                      application=S.APPLICATION_ID))
        rec.send_property(S.PROP_SCENARIO, rr.AnyValues(json=_json(scenario_to_dict(sc))))
        rec.send_property(S.PROP_VEHICLE, rr.AnyValues(json=_json(sc.vehicle.to_dict())))
        rec.send_property(S.PROP_PROVENANCE, rr.AnyValues(
            seed=int(sc.seed), planner=planner, git_revision=git_revision(),
            pfr_mujoco=_version("pfr-mujoco"), mujoco=_version("mujoco"), casadi=_version("casadi"),
            osqp=_version("osqp"), rerun=_version("rerun-sdk")))

    def _static(self) -> None:
        sc, rec = self.scenario, self.rec
        rec.log(S.WORLD_PLANE, rr.Transform3D(scale=[1.0, -S.WORLD_Y_STRETCH, 1.0]), static=True)
        rec.log(S.RELVEL_PLANE, rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
        rec.log(S.PHASE_PLANE, rr.Transform3D(scale=[S.PHASE_R_STRETCH, -1.0, 1.0]), static=True)
        road = sc.road
        x0, x1 = road.x_start, road.x_end
        rec.log(S.ROAD_EDGES, rr.LineStrips2D([[[x0, road.y_right], [x1, road.y_right]],
                                               [[x0, road.y_left], [x1, road.y_left]]],
                                              colors=[(230, 230, 230)], radii=[0.08]), static=True)
        lines = [[[x0, road.y_right + i * road.lane_width], [x1, road.y_right + i * road.lane_width]]
                 for i in range(1, road.n_lanes)]
        if lines:
            rec.log(S.ROAD_LANES, rr.LineStrips2D(lines, colors=[(230, 210, 60)], radii=[0.05]),
                    static=True)
        styles = {
            S.column_path("samples", "yaw_rate"): ("yaw rate", (80, 160, 255)),
            S.R_MAX_POS: ("+r_max", (230, 60, 60)), S.R_MAX_NEG: ("-r_max", (230, 60, 60)),
            S.column_path("samples", "sideslip"): ("sideslip", (80, 160, 255)),
            S.BETA_MAX_POS: ("+beta_max", (230, 60, 60)), S.BETA_MAX_NEG: ("-beta_max", (230, 60, 60)),
            S.column_path("samples", "rho"): ("rho", (255, 200, 40)),
            S.RHO_LIMIT: ("rho limit", (230, 60, 60)),
            S.SAFE_DISTANCE: ("safe distance", (230, 60, 60)),
            S.column_path("samples", "steer"): ("steer (actual)", (80, 160, 255)),
            S.column_path("samples", "steer_cmd"): ("steer command", (255, 170, 0)),
            S.column_path("planner", "solve_ms"): ("planner", (255, 170, 0)),
            S.column_path("tracker", "solve_ms"): ("tracker", (80, 160, 255)),
        }
        for path, (name, color) in styles.items():
            rec.log(path, rr.SeriesLines(names=name, colors=[color]), static=True)

    # ---- the loop's hook -----------------------------------------------------------------------------
    def on_plan(self, trace, i: int, loop) -> None:
        """After planning step ``i``: the field heatmaps every ``field_every``-th step after detection.

        A passive sink never ends a run: an error here turns the heatmaps off and becomes an event.
        """
        if self.field_every <= 0 or self._closed:
            return
        try:
            self._fields(trace, i, loop)
        except Exception as exc:  # recording must never kill the run
            self.field_every = 0
            t = float(trace.planner["t"][-1]) if len(trace.planner["t"]) else 0.0
            self._notes.append((t, "recorder", f"field heatmaps off: {type(exc).__name__}: {exc}"))

    def _fields(self, trace, i: int, loop) -> None:
        s = trace.samples
        if not s["detected"] or not s["detected"][-1]:
            return
        if self._first_detect_step is None:
            self._first_detect_step = i
        if (i - self._first_detect_step) % self.field_every:
            return
        ox, oy = s["obs_x"][-1], s["obs_y"][-1]
        if not (math.isfinite(ox) and math.isfinite(oy)):
            return
        planner = loop.planner
        fp = getattr(planner, "field_params", None)
        if fp is None:
            return
        yaw, vx, vy = s["yaw"][-1], s["vx"][-1], s["vy"][-1]
        p = np.array([s["x"][-1], s["y"][-1]])
        v = np.array([math.cos(yaw) * vx - math.sin(yaw) * vy, math.sin(yaw) * vx + math.cos(yaw) * vy])
        po, vo = np.array([ox, oy]), np.array([s["obs_vx"][-1], s["obs_vy"][-1]])
        pl = trace.planner
        c0 = float(pl["c0"][-1]) if pl["c0"] else math.nan
        rho = float(pl["rho"][-1]) if pl["rho"] else math.nan
        c0 = c0 if math.isfinite(c0) else 0.5  # the planner's own choice when c0 is undefined
        road = self.scenario.road
        self.rec.set_time(S.STEP, sequence=i)
        self.rec.set_time(S.SIM_TIME, duration=float(pl["t"][-1]))
        g = fields.road_field_grid(p, v, po, vo, c0, rho, fp, x_range=(p[0] - 10.0, p[0] + 60.0),
                                   y_range=(road.y_right - 1.0, road.y_left + 1.0), n=(141, 41))
        self._heatmap(S.FIELD_FUSED, g["U"], g["x"], g["y"])
        gv = fields.velocity_field_grid_relvel(p, v, po, vo, fp, n=81)
        self._heatmap(S.FIELD_VELOCITY, gv["U_v"], gv["w_x"], gv["w_y"])
        self.rec.log(S.VR0_CONE, rr.LineStrips2D(gv["cone_edges"], colors=[(255, 255, 255)],
                                                 radii=[0.08]))
        self.rec.log(S.W_REL, rr.Points2D([gv["w_rel"]], colors=[(255, 60, 60)], radii=[0.3],
                                          labels=["w = v - v_o"]))

    def _heatmap(self, path: str, u: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> None:
        dx, dy = xs[1] - xs[0], ys[1] - ys[0]
        img = np.nan_to_num(np.asarray(u, dtype=np.float32), nan=0.0, posinf=FIELD_U_MAX)
        self.rec.log(path, rr.Transform3D(translation=[xs[0] - dx / 2, ys[0] - dy / 2, 0.0],
                                          scale=[dx, dy, 1.0]),
                     rr.DepthImage(img, meter=1.0, colormap="turbo", depth_range=(0.0, FIELD_U_MAX)))

    # ---- the end -------------------------------------------------------------------------------------
    def close(self, trace, verdict: dict | None = None) -> Path:
        """Send the whole Trace, the events and the verdict; disconnect; rename to ``path``.

        Idempotent: a second call does nothing and returns the path.
        """
        if self._closed:
            return self.path
        try:
            self._send_trace(trace, verdict)
            self.rec.log(S.TRACE_META + "/complete", rr.AnyValues(complete=True), static=True)
        finally:
            self._closed = True
            self.rec.flush()
            self.rec.disconnect()
        os.replace(self.part, self.path)
        return self.path

    def abort(self, trace=None, reason: str = "") -> Path:
        """Finish after an exception: write what there is, keep the file as ``<path>.part``.

        The file verifies (it is disconnected, with its footer) but has no completion marker, so
        ``check`` refuses it; its name says it is not a finished run.
        """
        if self._closed:
            return self.part
        try:
            if trace is not None:
                self._send_trace(trace, None)
            self.rec.log(S.EVENTS, rr.TextLog(f"[aborted] {reason}", level="ERROR"))
        finally:
            self._closed = True
            self.rec.flush()
            self.rec.disconnect()
        return self.part

    def _send_trace(self, trace, verdict: dict | None) -> None:
        trace.freeze()
        rec = self.rec
        rec.reset_time()
        meta = dict(trace.meta)
        if verdict is not None:
            meta["run_status"] = verdict.get("status")
        rec.log(S.TRACE_META, rr.TextDocument(_json(meta), media_type="text/plain"), static=True)
        rec.send_property(S.PROP_TRACE_META, rr.AnyValues(json=_json(meta)))
        for table, (_, cols) in S.TABLES.items():
            data = getattr(trace, table)
            n = len(data["t"])
            if n == 0:
                continue
            idx = [rr.TimeColumn(S.SIM_TIME, duration=data["t"])]
            if table == "planner":
                idx.append(rr.TimeColumn(S.STEP, sequence=np.arange(n)))
            for c in cols:
                rec.send_columns(S.column_path(table, c), indexes=idx,
                                 columns=rr.Scalars.columns(scalars=np.asarray(data[c], float)))
        n_plan = len(trace.plan_xy)
        if n_plan:
            t_pl = trace.planner["t"]
            steps = np.arange(n_plan)
            rec.send_columns(S.TRACE_PLANS, indexes=[rr.TimeColumn(S.STEP, sequence=steps)],
                             columns=rr.AnyValues.columns(
                                 x=[np.asarray(p[:, 0], float) for p in trace.plan_xy],
                                 y=[np.asarray(p[:, 1], float) for p in trace.plan_xy],
                                 source=list(trace.plan_source[:n_plan]),
                                 status=[str(x) for x in trace.plan_status[:n_plan]]))
            m = min(n_plan, len(t_pl))
            colors = [_COLORS.get(src, _COLORS["none"]) for src in trace.plan_source[:m]]
            rec.send_columns(S.PLAN, indexes=[rr.TimeColumn(S.STEP, sequence=steps[:m]),
                                              rr.TimeColumn(S.SIM_TIME, duration=t_pl[:m])],
                             columns=rr.LineStrips2D.columns(
                                 strips=[np.asarray(p, np.float32) for p in trace.plan_xy[:m]],
                                 colors=colors).partition(np.ones(m, int)))
        if trace.events:
            rec.send_columns(S.TRACE_EVENTS, indexes=[rr.TimeColumn(
                S.SIM_TIME, duration=[e[0] for e in trace.events])],
                columns=rr.AnyValues.columns(i=np.arange(len(trace.events)),
                                             t=np.array([e[0] for e in trace.events], float),
                                             kind=[e[1] for e in trace.events],
                                             message=[e[2] for e in trace.events]))
        self._send_views(trace, verdict)

    def _send_views(self, trace, verdict: dict | None) -> None:
        rec, s, sc = self.rec, trace.samples, self.scenario
        t = s["t"]
        n = len(t)
        limit = float(trace.meta.get("rho_limit", sc.checks.rho_limit))
        events = list(trace.events) + self._notes
        if n:
            events += _env_events(t, s["rho"], limit)
            tcol = [rr.TimeColumn(S.SIM_TIME, duration=t)]
            # the bounds grow as 1/v_x: clipped for display only (the trace columns are exact)
            r_max = np.minimum(s["r_max"], DISPLAY_R_MAX)
            beta_max = np.minimum(s["beta_max"], DISPLAY_BETA_MAX)
            for path, vals in ((S.R_MAX_POS, r_max), (S.R_MAX_NEG, -r_max),
                               (S.BETA_MAX_POS, beta_max), (S.BETA_MAX_NEG, -beta_max),
                               (S.RHO_LIMIT, np.full(n, limit)),
                               (S.SAFE_DISTANCE, np.full(n, float(
                                   trace.meta.get("safe_distance", sc.checks.safe_distance))))):
                rec.send_columns(path, indexes=tcol, columns=rr.Scalars.columns(scalars=vals))
            ones = np.ones(n, int)
            ego = _outlines(s["x"], s["y"], s["yaw"], sc.vehicle.length, sc.vehicle.width)
            rec.send_columns(S.EGO, indexes=tcol, columns=rr.LineStrips2D.columns(
                strips=list(ego.astype(np.float32)), colors=[(80, 160, 255)] * n,
                radii=np.full(n, 0.1, np.float32)).partition(ones))
            has_obs = np.isfinite(s["obs_x"])
            if has_obs.any():
                k = int(has_obs.sum())
                obs = _outlines(s["obs_x"][has_obs], s["obs_y"][has_obs], s["obs_yaw"][has_obs],
                                sc.obstacle.length, sc.obstacle.width)
                rec.send_columns(S.OBSTACLE, indexes=[rr.TimeColumn(S.SIM_TIME, duration=t[has_obs])],
                                 columns=rr.LineStrips2D.columns(
                                     strips=list(obs.astype(np.float32)), colors=[(230, 60, 60)] * k,
                                     radii=np.full(k, 0.1, np.float32)).partition(np.ones(k, int)))
            self._send_histories(trace, limit)
            det = np.flatnonzero(s["detected"] > 0)
            if det.size:
                j = int(det[0])
                rec.set_time(S.SIM_TIME, duration=float(t[j]))
                pts = [[s["x"][j], s["y"][j]]]
                rec.log(S.DETECTION, rr.Points2D(pts, colors=[(255, 255, 0)], radii=[0.6],
                                                 labels=[f"detection t = {t[j]:.2f} s"]),
                        rr.LineStrips2D([[pts[0], [s["obs_x"][j], s["obs_y"][j]]]],
                                        colors=[(255, 255, 0)], radii=[0.05]))
                rec.reset_time()
        if verdict is not None:
            rec.log(S.VERDICT, rr.TextDocument(json.dumps(verdict, indent=2, sort_keys=True,
                                                          default=str), media_type="text/plain"),
                    static=True)
            t_end = float(t[-1]) if n else 0.0
            env = verdict.get("envelope") or {}
            events.append((t_end, "verdict",
                           f"verdict {verdict.get('status')}: min distance "
                           f"{verdict.get('min_distance_m')} m, max rho {env.get('max_rho')}, outside "
                           f"{env.get('time_outside_s')} s, first exit {env.get('first_exit_s')} s"))
        if events:
            events.sort(key=lambda e: e[0])
            levels = [("ERROR" if e[1] == "verdict" and verdict and verdict.get("status") != "PASS"
                       else _LEVELS.get(e[1], "INFO")) for e in events]
            rec.send_columns(S.EVENTS, indexes=[rr.TimeColumn(S.SIM_TIME, duration=[e[0] for e in events])],
                             columns=rr.TextLog.columns(text=[f"[{e[1]}] {e[2]}" for e in events],
                                                        level=levels))

    def _send_histories(self, trace, limit: float) -> None:
        """Driven path, phase-plane trajectory and envelope at every planning step (growing)."""
        rec, s = self.rec, trace.samples
        t = s["t"]
        t_pl = trace.planner["t"]
        if len(t_pl) == 0:
            t_pl = t[::10]
        ends = np.searchsorted(t, t_pl, side="right")
        keep = ends > 0
        t_pl, ends = t_pl[keep], ends[keep]
        if len(ends) == 0:
            return
        m = len(ends)
        ones = np.ones(m, int)
        idx = [rr.TimeColumn(S.SIM_TIME, duration=t_pl)]
        xy = np.stack([s["x"], s["y"]], axis=1).astype(np.float32)
        rec.send_columns(S.DRIVEN, indexes=idx, columns=rr.LineStrips2D.columns(
            strips=[xy[:e:5] if e > 5 else xy[:e] for e in ends], colors=[(160, 200, 255)] * m,
            radii=np.full(m, 0.06, np.float32)).partition(ones))
        ph = np.stack([s["yaw_rate"], s["vy"]], axis=1).astype(np.float32)
        rec.send_columns(S.PHASE_TRAJECTORY, indexes=idx, columns=rr.LineStrips2D.columns(
            strips=[ph[:e] for e in ends], colors=[(120, 170, 255)] * m,
            radii=np.full(m, 0.01, np.float32)).partition(ones))
        out = np.isfinite(s["rho"]) & (s["rho"] > limit)
        counts = np.concatenate([[0], np.cumsum(out)])[ends]
        out_pts = ph[out]
        total = int(counts.sum())
        pos = (np.concatenate([out_pts[:c] for c in counts]) if total
               else np.zeros((0, 2), np.float32))
        rec.send_columns(S.PHASE_OUTSIDE, indexes=idx, columns=rr.Points2D.columns(
            positions=pos, colors=[(255, 40, 40)] * total,
            radii=np.full(total, 0.03, np.float32)).partition(counts))
        vx = s["vx"]
        polys = [self.envelope.polygon(float(vx[e - 1])).astype(np.float32)
                 if vx[e - 1] >= self.envelope.v_min else np.zeros((0, 2), np.float32)
                 for e in ends]
        rec.send_columns(S.ENVELOPE_POLYGON, indexes=idx, columns=rr.LineStrips2D.columns(
            strips=polys, colors=[(230, 60, 60)] * m,
            radii=np.full(m, 0.015, np.float32)).partition(ones))
        cur_col = [(255, 40, 40) if o else (80, 230, 120) for o in out[ends - 1]]
        rec.send_columns(S.PHASE_STATE, indexes=idx, columns=rr.Points2D.columns(
            positions=ph[ends - 1], colors=cur_col, radii=np.full(m, 0.05, np.float32)).partition(ones))


def record_trace(trace, path, *, scenario, planner: str = "pfr", verdict: dict | None = None) -> Path:
    """Write a recording of a finished Trace (no field heatmaps: they need the live planner)."""
    rec = Recorder(path, scenario=scenario, planner=planner, field_every=0)
    return rec.close(trace, verdict)
