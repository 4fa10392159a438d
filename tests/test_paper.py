"""The paper's emergency tests in CI, checked on their recordings (the users' CI use case).

PFR-BPPS must keep more than 2 m and stay inside the stability envelope in tests 1 and 2 (the
paper's claim, and what this testbed reproduces); the check runs on the recording, not on the
live verdict. Test 3 (d_t = 30 m at 35 m/s closing) is at the physical limit: there only the
contract is asserted (the recording's verdict equals the live one).
"""

import pytest

from pfr_mujoco.record import check_recording
from pfr_mujoco.sim.runner import run_scenario


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    out = {}
    for n in (1, 2, 3):
        d = tmp_path_factory.mktemp(f"paper{n}")
        res = run_scenario(f"scenarios/paper_test{n}.toml", out=d, progress=False)
        out[n] = (res.verdict, d / "run.rrd")
    return out


@pytest.mark.parametrize("n", [1, 2])
def test_pfr_bpps_keeps_distance_and_stays_in_the_envelope(runs, n):
    live, rrd = runs[n]
    v = check_recording(rrd)
    assert v["status"] == "PASS", v["status"]
    assert v["envelope"]["max_rho"] < 1.0 and v["envelope"]["time_outside_s"] == 0.0
    assert v["min_distance_m"] > 2.0 and v["min_clearance_m"] > 0.0 and not v["collided"]
    assert v["fallback_steps"] == 0


@pytest.mark.parametrize("n", [1, 2, 3])
def test_recorded_verdict_equals_the_live_one(runs, n):
    live, rrd = runs[n]
    v = check_recording(rrd)
    assert v["status"] == live["status"]
    for key in ("min_distance_m", "min_clearance_m"):
        assert v[key] == pytest.approx(live[key], abs=1e-9)
    for key in ("max_rho", "time_outside_s"):
        assert v["envelope"][key] == pytest.approx(live["envelope"][key], abs=1e-9)
    assert v["envelope"]["first_exit_s"] == live["envelope"]["first_exit_s"]


def test_detection_happens_near_5_s_as_the_scenarios_intend(runs):
    for n in (1, 2, 3):
        assert runs[n][0]["detection_time_s"] == pytest.approx(5.0, abs=0.15)
