"""Open-loop handling manoeuvres on the MuJoCo plant, with the standard metrics.

- ``step_steer`` (ISO 7401): steady-state yaw rate, response time, overshoot.
- ``sine_with_dwell`` (FMVSS 126): 0.7 Hz sine with a 500 ms dwell at the third quarter; yaw-rate
  ratios 1.00 s and 1.75 s after the completion of steer, lateral displacement 1.07 s after the
  beginning of steer. The car coasts (no drive torque), as in the standard.
- ``steady_state_ramp`` (ISO 4138-like, constant speed): slow steer ramp; understeer gradient.

Amplitudes are road-wheel angles. Speed is held by a P controller on the wheel torque except in
sine with dwell.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .envelope import Envelope
from .plant.plant import Plant
from .vehicle import G, ParameterError, VehicleParams

MANEUVERS = ("step_steer", "sine_with_dwell", "steady_state_ramp")
LEAD_TIME = 1.0
"""Straight running before every manoeuvre [s]."""
SAMPLE_DT = 0.005
"""Sampling interval of the recorded trace [s]."""
COLUMNS = (
    "t", "x", "y", "yaw", "vx", "vy", "yaw_rate", "sideslip", "steer", "steer_cmd", "ay", "speed",
    "rho", "fz_fl", "fz_fr", "fz_rl", "fz_rr", "alpha_fl", "alpha_fr", "alpha_rl", "alpha_rr",
)


@dataclass
class ManeuverResult:
    """Trace (columns of COLUMNS) and summary metrics of one manoeuvre."""

    name: str
    speed: float
    amplitude: float
    mu: float
    trace: dict[str, np.ndarray]
    summary: dict[str, float] = field(default_factory=dict)

    def write_csv(self, path) -> None:
        """Write the trace as CSV with a header line (SI units, radians)."""
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(COLUMNS)
            cols = [self.trace[c] for c in COLUMNS]
            for row in zip(*cols, strict=True):
                w.writerow([repr(float(x)) for x in row])


def _profile(name: str, amplitude: float, speed: float) -> tuple[Callable[[float], float], float, bool]:
    """(steer(t), duration, hold_speed) of a manoeuvre."""
    t0 = LEAD_TIME
    if name == "step_steer":
        rate = math.radians(40.0)  # road-wheel rate of the step [rad/s]
        return (lambda t: math.copysign(min(max(t - t0, 0.0) * rate, abs(amplitude)), amplitude),
                t0 + 5.0, True)
    if name == "sine_with_dwell":
        f = 0.7
        w = 2 * math.pi * f
        t_q3 = 0.75 / f
        dwell = 0.5

        def steer(t: float) -> float:
            tau = t - t0
            if tau <= 0:
                return 0.0
            if tau < t_q3:
                return amplitude * math.sin(w * tau)
            if tau < t_q3 + dwell:
                return -amplitude
            if tau < 1.0 / f + dwell:
                return amplitude * math.sin(w * (tau - dwell))
            return 0.0

        return steer, t0 + 1.0 / f + dwell + 3.0, False
    if name == "steady_state_ramp":
        rate = math.radians(0.5)  # road-wheel ramp rate [rad/s]: quasi-steady
        return (lambda t: math.copysign(min(max(t - t0, 0.0) * rate, abs(amplitude)), amplitude),
                t0 + abs(amplitude) / rate + 0.5, True)
    raise ParameterError(f"maneuver name must be one of {', '.join(MANEUVERS)}, got {name!r}")


DEFAULT_AMPLITUDE_DEG = {"step_steer": 1.0, "sine_with_dwell": 6.0, "steady_state_ramp": 6.0}


def run_maneuver(
    name: str,
    *,
    speed: float,
    amplitude: float | None = None,
    mu: float = 0.85,
    vehicle: VehicleParams | None = None,
    timestep: float = 0.001,
    on_step: Callable[[Plant], None] | None = None,
) -> ManeuverResult:
    """Run one open-loop manoeuvre and compute its metrics.

    Args:
        name: one of MANEUVERS.
        speed: entry speed [m/s].
        amplitude: road-wheel steer amplitude [rad] (default per manoeuvre).
        mu: road friction [-].
        vehicle: vehicle parameters (default sedan).
        timestep: physics step [s].
        on_step: called after every physics step (tests use it to check per-step invariants).
    """
    vehicle = vehicle or VehicleParams()
    if amplitude is None:
        amplitude = math.radians(DEFAULT_AMPLITUDE_DEG.get(name, 1.0))
    if not math.isfinite(amplitude) or abs(amplitude) > vehicle.max_steer:
        raise ParameterError(
            f"amplitude must be finite and within the steer limit {math.degrees(vehicle.max_steer):.1f} deg"
        )
    if not (math.isfinite(speed) and speed > 0):
        raise ParameterError(f"speed must be a finite number > 0, got {speed!r}")
    steer_fn, duration, hold = _profile(name, amplitude, speed)
    plant = Plant(vehicle, mu=mu, timestep=timestep, ego_speed=speed)
    env = Envelope.from_vehicle(vehicle, mu=mu)
    n_sample = max(1, int(round(SAMPLE_DT / timestep)))
    n_total = int(round(duration / timestep))
    rows: list[tuple] = []
    drag = 0.5 * vehicle.air_density * vehicle.drag_area
    for k in range(0, n_total, n_sample):
        st = plant.state()
        cmd = steer_fn(st.t)
        rows.append((st.t, st.x, st.y, st.yaw, st.vx, st.vy, st.yaw_rate, st.sideslip, st.steer,
                     cmd, st.ay, st.speed, env.rho(st.vx, st.vy, st.yaw_rate),
                     *st.wheel_loads, *st.slip_angles))
        torque = 0.0
        if hold:
            # Feed-forward for drag and a proportional term (about 0.5 s time constant).
            force = drag * st.speed**2 + vehicle.mass * 2.0 * (speed - st.speed)
            torque = force * vehicle.wheel_radius
        plant.set_commands(steer=cmd, wheel_torque=torque)
        if on_step is None:
            plant.step(min(n_sample, n_total - k))
        else:
            for _ in range(min(n_sample, n_total - k)):
                plant.step(1)
                on_step(plant)
    arr = np.array(rows)
    trace = {c: arr[:, i] for i, c in enumerate(COLUMNS)}
    # The trace stores the unwrapped yaw so that a spin reads as a continuous angle.
    trace["yaw"] = np.unwrap(trace["yaw"])
    result = ManeuverResult(name=name, speed=speed, amplitude=amplitude, mu=mu, trace=trace)
    result.summary = SUMMARIES[name](result, vehicle)
    result.summary.update(_envelope_summary(trace, plant.timestep * n_sample))
    return result


def _envelope_summary(tr: dict[str, np.ndarray], dt: float) -> dict[str, float]:
    rho = tr["rho"]
    finite = np.isfinite(rho)
    outside = finite & (rho > 1.0)
    yaw_dev = np.abs(tr["yaw"] - tr["yaw"][0])
    return {
        "max_rho": float(np.max(rho[finite])) if finite.any() else float("nan"),
        "time_outside_s": float(outside.sum() * dt),
        "max_abs_sideslip_deg": float(np.degrees(np.max(np.abs(tr["sideslip"])))),
        "max_abs_yaw_rate_degps": float(np.degrees(np.max(np.abs(tr["yaw_rate"])))),
        "max_heading_change_deg": float(np.degrees(np.max(yaw_dev))),
        "spun": bool(np.max(np.abs(tr["sideslip"])) > math.radians(20.0)),
    }


def _summary_step(res: ManeuverResult, v: VehicleParams) -> dict[str, float]:
    tr = res.trace
    t, r, cmd = tr["t"], tr["yaw_rate"], tr["steer_cmd"]
    late = t >= t[-1] - 1.0
    r_ss = float(np.mean(r[late]))
    t50 = float(t[np.argmax(np.abs(cmd) >= 0.5 * abs(res.amplitude))])
    reached = np.abs(r) >= 0.9 * abs(r_ss)
    t90 = float(t[np.argmax(reached & (t >= t50))])
    peak = float(np.max(np.abs(r)))
    steer_ss = float(np.mean(tr["steer"][late]))
    vx_ss = float(np.mean(tr["vx"][late]))
    lin = v.yaw_rate_gain(vx_ss) * steer_ss
    return {
        "steady_state_yaw_rate_radps": r_ss,
        "steady_state_ay_g": float(np.mean(tr["ay"][late]) / G),
        "response_time_s": t90 - t50,
        "overshoot_pct": 100.0 * (peak - abs(r_ss)) / abs(r_ss),
        "linear_model_yaw_rate_radps": lin,
        "yaw_gain_error_pct": 100.0 * (r_ss - lin) / lin,
    }


def _summary_sine(res: ManeuverResult, v: VehicleParams) -> dict[str, float]:
    tr = res.trace
    t, r, y, yaw0 = tr["t"], tr["yaw_rate"], tr["y"], tr["yaw"][0]
    f, dwell = 0.7, 0.5
    t_bos = LEAD_TIME
    t_cos = LEAD_TIME + 1.0 / f + dwell
    # First yaw-rate peak after the steering reversal: sign of the dwell (-amplitude).
    window = (t >= t_bos + 0.25 / f) & (t <= t_cos + 0.5)
    sign = -math.copysign(1.0, res.amplitude)
    peak = float(np.max(sign * r[window]))

    def at(tq: float, arr: np.ndarray) -> float:
        return float(np.interp(tq, t, arr))

    # Lateral displacement of the CG from the initial path (initial heading along yaw0).
    lateral = -(tr["x"] - tr["x"][0]) * math.sin(yaw0) + (y - y[0]) * math.cos(yaw0)
    return {
        "peak_yaw_rate_radps": peak,
        "yaw_rate_ratio_1p00s": at(t_cos + 1.0, sign * r) / peak,
        "yaw_rate_ratio_1p75s": at(t_cos + 1.75, sign * r) / peak,
        "lateral_displacement_1p07s_m": abs(at(t_bos + 1.07, lateral)),
        "fmvss126_pass": bool(
            at(t_cos + 1.0, sign * r) / peak <= 0.35
            and at(t_cos + 1.75, sign * r) / peak <= 0.20
            and abs(at(t_bos + 1.07, lateral)) >= 1.83
        ),
    }


def _summary_ramp(res: ManeuverResult, v: VehicleParams) -> dict[str, float]:
    tr = res.trace
    ay, r, vx, steer = tr["ay"], tr["yaw_rate"], tr["vx"], tr["steer"]
    # Linear range of the tyres: 0.04 g to 0.15 g (the Fiala curve softens by about
    # ay / (3 mu g) at ay, so the gradient grows with lateral acceleration beyond that).
    sel = (tr["t"] > LEAD_TIME + 1.0) & (np.abs(ay) > 0.04 * G) & (np.abs(ay) < 0.15 * G)
    if sel.sum() < 10:
        return {"understeer_gradient_degpg": float("nan"), "max_ay_g": float(np.max(np.abs(ay)) / G)}
    # delta = L r / v_x + K a_y  (kinematic steer plus understeer)
    excess = steer[sel] - v.wheelbase * r[sel] / vx[sel]
    k = float(np.polyfit(ay[sel], excess, 1)[0])
    ay_ref = np.abs(ay[sel])
    k_fiala = float(np.polyfit(ay_ref, fiala_single_track_excess(v, ay_ref, res.mu), 1)[0])
    return {
        "understeer_gradient_degpg": math.degrees(k * G),
        "linear_model_understeer_gradient_degpg": math.degrees(v.understeer_gradient * G),
        "fiala_single_track_understeer_gradient_degpg": math.degrees(k_fiala * G),
        "max_ay_g": float(np.max(np.abs(ay)) / G),
        "fit_range_g": "0.04-0.15",
    }


def fiala_single_track_excess(v: VehicleParams, ay, mu: float) -> np.ndarray:
    """Steady-state ``alpha_f - alpha_r`` [rad] of the analytic single-track model with Fiala axle
    tyres (static axle loads, pure lateral slip) at lateral acceleration ``ay`` [m/s^2]."""
    ay = np.asarray(ay, dtype=float)
    fzf, fzr = v.static_axle_loads
    out = []
    for fz, c, lever in ((fzf, v.cornering_stiffness_front, v.b), (fzr, v.cornering_stiffness_rear, v.a)):
        fy = v.mass * ay * lever / v.wheelbase
        ratio = np.clip(fy / (mu * fz), 0.0, 1.0)
        z = 1.0 - np.cbrt(1.0 - ratio)  # inverse of F / (mu Fz) = 1 - (1 - z)^3
        out.append(np.arctan(3 * mu * fz * z / c))
    return out[0] - out[1]


SUMMARIES = {
    "step_steer": _summary_step,
    "sine_with_dwell": _summary_sine,
    "steady_state_ramp": _summary_ramp,
}
