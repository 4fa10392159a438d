"""The command line contract: vehicle --json keys, maneuver CSV columns and summary, exit codes."""

import csv
import json

import pytest

from pfr_mujoco.cli import main
from pfr_mujoco.vehicle import SURFACES, VehicleParams, parse_mu


def test_vehicle_json_has_the_documented_keys(capsys):
    assert main(["vehicle", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("mass_kg", "yaw_inertia_kgm2", "a_m", "b_m", "track_m", "cg_height_m",
                "wheel_radius_m", "cornering_stiffness_front_npr",
                "cornering_stiffness_rear_npr", "mu"):
        assert key in out, key
    v = VehicleParams()
    assert out["mass_kg"] == v.mass and out["a_m"] + out["b_m"] == pytest.approx(2.7)
    assert out["cornering_stiffness_rear_npr"] == v.cornering_stiffness_rear
    assert out["mu"] == 0.85


def test_maneuver_writes_the_trace_and_prints_the_summary(tmp_path, capsys):
    path = tmp_path / "step.csv"
    code = main(["maneuver", "step_steer", "--speed-kmh", "60", "--amplitude-deg", "1",
                 "--trace", str(path), "--json"])
    assert code == 0
    lines = capsys.readouterr().out.splitlines()
    summary = json.loads(lines[-1])
    assert {"steady_state_yaw_rate_radps", "response_time_s", "overshoot_pct"} <= set(summary)
    with open(path) as f:
        rows = list(csv.reader(f))
    header = rows[0]
    for col in ("t", "x", "y", "yaw", "vx", "vy", "yaw_rate", "sideslip", "steer", "ay", "rho"):
        assert col in header
    t = [float(r[0]) for r in rows[1:]]
    assert t[0] == 0.0 and all(b > a for a, b in zip(t, t[1:], strict=False))
    steer = [float(r[header.index("steer")]) for r in rows[1:]]
    assert max(steer) == pytest.approx(0.01745, rel=0.02)  # the actual road-wheel angle, 1 deg


@pytest.mark.parametrize("argv, fragment", [
    (["maneuver", "step_steer", "--speed-kmh", "60", "--mu", "0"], "mu"),
    (["maneuver", "step_steer", "--speed-kmh", "60", "--mu", "mud"], "mu"),
    (["maneuver", "step_steer", "--speed-kmh", "-5"], "speed"),
    (["maneuver", "step_steer", "--speed-kmh", "60", "--amplitude-deg", "45"], "amplitude"),
])
def test_bad_maneuver_input_exits_2_with_the_field_named(argv, fragment, capsys):
    assert main(argv) == 2
    assert fragment in capsys.readouterr().err


def test_surface_presets():
    assert parse_mu("dry") == 0.85 and parse_mu("WET") == SURFACES["wet"] and parse_mu("0.3") == 0.3
