"""Every run ends with a verdict: invalid input, I/O errors, plant faults (pfr-mujoco run)."""

import json

import numpy as np
import pytest

from pfr_mujoco.cli import main
from pfr_mujoco.config import load_scenario
from pfr_mujoco.sim.loop import ClosedLoop
from pfr_mujoco.sim.runner import run_scenario

SCEN = "scenarios/paper_test1.toml"


def test_invalid_override_gives_exit_2_and_an_invalid_verdict(tmp_path, capsys):
    code = main(["run", SCEN, "--out", str(tmp_path), "--no-record", "--set", "mu=-1",
                 "--set", "sim.physics_dt=0"])
    assert code == 2
    err = capsys.readouterr().err
    assert "mu" in err and "sim.physics_dt" in err  # both reported together
    v = json.loads((tmp_path / "verdict.json").read_text())
    assert v["status"] == "INVALID_SCENARIO" and len(v["errors"]) == 2
    assert not (tmp_path / "run.rrd").exists()


def test_unknown_key_is_named(tmp_path, capsys):
    assert main(["run", SCEN, "--out", str(tmp_path), "--set", "ego.sped=3"]) == 2
    assert "ego.sped" in capsys.readouterr().err


def test_infeasible_scenario_is_flagged_not_blamed_on_the_planner(tmp_path, capsys):
    code = main(["run", SCEN, "--out", str(tmp_path), "--no-record",
                 "--set", "perception.trigger_distance=5"])
    assert code == 2
    assert "no planner can avoid" in capsys.readouterr().err


def test_output_below_a_regular_file_is_an_io_error_without_traceback(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    code = main(["run", SCEN, "--out", str(f / "sub"), "--no-record"])
    assert code == 4
    err = capsys.readouterr().err
    assert str(f / "sub") in err and "Traceback" not in err


def test_full_disk_is_an_io_error(capsys):
    code = main(["run", SCEN, "--out", "/dev/full", "--no-record"])
    assert code == 4
    assert "/dev/full" in capsys.readouterr().err


def test_plant_nan_ends_the_run_as_sim_diverged(monkeypatch):
    sc = load_scenario(SCEN, ["sim.duration=2.0"])
    loop = ClosedLoop(sc)
    real_step = loop.plant.step

    def poisoned(n=1):
        if loop.plant.time > 1.0:
            loop.plant.data.qvel[6] = np.nan
        real_step(n)

    monkeypatch.setattr(loop.plant, "step", poisoned)
    out = loop.run()
    assert out.fault == "SIM_DIVERGED"
    assert 1.0 < out.trace.samples["t"][-1] < 1.2
    assert any(e[1] == "fault" for e in out.trace.events)


def test_a_short_run_writes_an_atomic_verdict_with_every_documented_key(tmp_path):
    res = run_scenario(SCEN, out=tmp_path, overrides=("sim.duration=1.0",), record=False,
                       progress=False)
    v = json.loads((tmp_path / "verdict.json").read_text())
    for key in ("schema", "scenario", "planner", "seed", "status", "min_distance_m",
                "min_clearance_m", "collided", "min_ttc_s", "envelope", "max_abs_yaw_rate_radps",
                "max_abs_sideslip_rad", "avoidance_onset_s", "peak_u_v", "peak_u_s", "planner_ms",
                "tracker_ms", "fallback_steps", "sim_time_s", "wall_time_s"):
        assert key in v, key
    assert set(v["envelope"]) >= {"max_rho", "time_outside_s", "first_exit_s"}
    assert set(v["planner_ms"]) == {"median", "p95", "max"}
    assert v["schema"] == 1 and v["status"] == res.verdict["status"] == "PASS"
    assert v["sim_time_s"] == pytest.approx(1.0)
    assert not list(tmp_path.glob("*.tmp"))
