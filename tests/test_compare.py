"""pfr-mujoco compare: the claims evaluator on synthetic verdicts, the run metrics, and a tiny
end-to-end comparison (two planners, two worker processes)."""

from __future__ import annotations

import argparse
import copy
import json

import numpy as np
import pytest

from pfr_mujoco import compare
from pfr_mujoco.compare import evaluate_claims, run_metrics

PLANNERS = ("pfr", "pf_mp", "mb_mp")


def verdict(*, status="PASS", d=3.0, collided=False, rho=0.5, outside=0.0, onset=1.0, u_v=3.0,
            u_s=0.1, metrics=None) -> dict:
    """A synthetic verdict with the keys the evaluator reads."""
    v = {"status": status, "min_distance_m": d, "collided": collided,
         "envelope": {"max_rho": rho, "time_outside_s": outside, "first_exit_s": None},
         "avoidance_onset_s": onset, "peak_u_v": u_v, "peak_u_s": u_s}
    if metrics is not None:
        v["compare_metrics"] = metrics
    return v


FIELDS_T1 = {"u_v_peak_after_detection_s": 0.1, "u_s_peak_after_detection_s": 2.0,
             "u_v_time_above_half_peak_s": 0.3, "u_s_time_above_half_peak_s": 1.5}


def paper_as_reported() -> dict:
    """Verdicts that match method.md section 9 in every point."""
    return {
        "paper_test1": {"pfr": verdict(onset=0.3, u_s=0.2, metrics=dict(FIELDS_T1)),
                        "pf_mp": verdict(onset=1.2), "mb_mp": verdict(onset=0.8)},
        "paper_test2": {"pfr": verdict(rho=0.95, u_s=1.5),
                        "pf_mp": verdict(status="UNSAFE_DISTANCE", d=1.6, rho=1.3, outside=0.4),
                        "mb_mp": verdict(status="ENVELOPE_VIOLATION", rho=1.2, outside=0.2)},
        "paper_test3": {"pfr": verdict(status="ENVELOPE_VIOLATION", rho=1.1, outside=0.1, u_s=5.0),
                        "pf_mp": verdict(status="COLLISION", d=1.0, collided=True, rho=2.0,
                                         outside=0.9),
                        "mb_mp": verdict(status="ENVELOPE_VIOLATION", rho=1.6, outside=0.6)},
    }


def by_id(claims) -> dict:
    return {c["id"]: c for c in claims}


def test_every_claim_holds_on_verdicts_that_match_the_paper():
    claims = evaluate_claims(paper_as_reported())
    assert len(claims) == 21 and len({c["id"] for c in claims}) == 21
    assert {c["test"] for c in claims} == {1, 2, 3}
    bad = [c["id"] for c in claims if c["reproduced"] is not True]
    assert bad == []
    c = by_id(claims)["test2.pf_mp_not_keep_2m"]
    assert c["measured"]["test2.pf_mp"]["min_distance_m"] == 1.6  # the numbers behind it


@pytest.mark.parametrize("scenario, planner, change, claim_id", [
    ("paper_test2", "pf_mp", {"d": 2.6, "status": "PASS"}, "test2.pf_mp_not_keep_2m"),
    ("paper_test1", "pfr", {"onset": 1.5}, "test1.pfr_avoids_earlier_than_pf_mp"),
    ("paper_test1", "pfr", {"onset": None}, "test1.pfr_avoids_earlier_than_pf_mp"),
    ("paper_test1", "mb_mp", {"d": 1.9}, "test1.all_keep_2m"),
    ("paper_test1", "pf_mp", {"rho": 1.01}, "test1.all_inside_envelope"),
    ("paper_test2", "pfr", {"rho": 0.7}, "test2.pfr_nears_boundary"),
    ("paper_test2", "pfr", {"rho": 1.05}, "test2.pfr_inside_envelope"),
    ("paper_test2", "pfr", {"u_s": 0.1}, "test2.pfr_peak_u_s_above_test1"),
    ("paper_test2", "mb_mp", {"rho": 0.9}, "test2.mb_mp_leaves_envelope"),
    ("paper_test3", "pf_mp", {"collided": False, "d": 2.5}, "test3.pf_mp_collides"),
    ("paper_test3", "pfr", {"collided": True}, "test3.pfr_keeps_2m"),
    ("paper_test3", "mb_mp", {"status": "SIM_DIVERGED"}, "test3.mb_mp_keeps_2m"),  # a fault
    ("paper_test3", "pfr", {"rho": 1.7}, "test3.pfr_least_max_rho"),
    ("paper_test3", "pfr", {"outside": 0.7}, "test3.pfr_least_time_outside"),
    ("paper_test3", "mb_mp", {"rho": 0.99}, "test3.all_leave_envelope"),
    ("paper_test3", "pfr", {"u_s": 2.0}, "test3.pfr_u_s_exceeds_u_v"),
])
def test_a_claim_is_false_when_the_numbers_say_so(scenario, planner, change, claim_id):
    vs = paper_as_reported()
    old = vs[scenario][planner]
    kw = {"status": old["status"], "d": old["min_distance_m"], "collided": old["collided"],
          "rho": old["envelope"]["max_rho"], "outside": old["envelope"]["time_outside_s"],
          "onset": old["avoidance_onset_s"], "u_v": old["peak_u_v"], "u_s": old["peak_u_s"],
          "metrics": old.get("compare_metrics")}
    kw.update(change)
    vs[scenario][planner] = verdict(**kw)
    result = by_id(evaluate_claims(vs))
    assert result[claim_id]["reproduced"] is False
    others = [c for k, c in result.items() if k != claim_id and c["reproduced"] is not True]
    assert all(planner in "".join(c["measured"]) for c in others)  # only claims on that run move


@pytest.mark.parametrize("key, value, claim_id", [
    ("u_v_peak_after_detection_s", 0.8, "test1.pfr_u_v_jumps_at_detection"),
    ("u_s_peak_after_detection_s", 0.05, "test1.pfr_u_s_rises_after_u_v"),
    ("u_s_time_above_half_peak_s", 0.2, "test1.pfr_u_s_lasts_longer"),
])
def test_field_timing_claims_read_the_compare_metrics(key, value, claim_id):
    vs = paper_as_reported()
    vs["paper_test1"]["pfr"]["compare_metrics"][key] = value
    assert by_id(evaluate_claims(vs))[claim_id]["reproduced"] is False


def test_pre_contact_values_decide_the_envelope_claims():
    """A contact kicks the car: the impact's rho does not count against the manoeuvre."""
    vs = paper_as_reported()
    vs["paper_test3"]["pfr"] = verdict(status="COLLISION", collided=True, rho=500.0, outside=0.8,
                                       u_s=1e6, metrics={"max_rho_before_contact": 1.05,
                                                         "time_outside_before_contact_s": 0.05,
                                                         "peak_u_v_before_contact": 3.0,
                                                         "peak_u_s_before_contact": 2.0,
                                                         "first_contact_s": 5.7})
    c = by_id(evaluate_claims(vs))
    assert c["test3.pfr_least_max_rho"]["reproduced"] is True
    assert c["test3.pfr_least_time_outside"]["reproduced"] is True
    assert c["test3.pfr_u_s_exceeds_u_v"]["reproduced"] is False  # 2.0 before contact < 3.0
    assert c["test3.pfr_keeps_2m"]["reproduced"] is False
    assert c["test3.pfr_least_max_rho"]["measured"]["test3.pfr"]["first_contact_s"] == 5.7


def test_missing_or_invalid_runs_leave_their_claims_undetermined():
    vs = paper_as_reported()
    del vs["paper_test3"]
    vs["paper_test1"]["pf_mp"] = None
    vs["paper_test2"]["mb_mp"] = {"status": "INVALID_SCENARIO", "errors": ["bad"]}
    c = by_id(evaluate_claims(vs))
    undetermined = {k for k, x in c.items() if x["reproduced"] is None}
    assert {k for k in c if k.startswith("test3.")} <= undetermined
    assert {"test1.all_keep_2m", "test1.pfr_avoids_earlier_than_pf_mp", "test2.mb_mp_keeps_2m",
            "test2.mb_mp_leaves_envelope"} <= undetermined
    assert c["test2.pfr_keeps_2m"]["reproduced"] is True
    assert evaluate_claims({}) and all(x["reproduced"] is None for x in evaluate_claims({}))
    # the evaluator is pure: its input is untouched
    ref = paper_as_reported()
    snapshot = copy.deepcopy(ref)
    evaluate_claims(ref)
    assert ref == snapshot


def test_run_metrics_cut_at_the_first_contact_and_time_the_fields():
    t = np.arange(0.0, 10.0, 0.01)
    rho = np.where(t < 6.0, 0.5, 40.0)
    rho[(t > 5.0) & (t < 5.5)] = 1.2
    collided = (t >= 6.0).astype(float)
    tp = np.arange(0.0, 10.0, 0.1)
    u_v = np.where((tp >= 5.0) & (tp < 5.3), 3.0, 0.0)
    u_s = np.where((tp >= 5.2) & (tp < 6.0), 1.0, 0.0) + np.where(tp >= 6.0, 1e6, 0.0)
    m = run_metrics({"t": t, "rho": rho, "collided": collided}, {"t": tp, "u_v": u_v, "u_s": u_s},
                    5.0)
    assert m["first_contact_s"] == pytest.approx(6.0)
    assert m["max_rho_before_contact"] == pytest.approx(1.2)
    assert m["time_outside_before_contact_s"] == pytest.approx(0.49, abs=0.02)
    assert m["peak_u_s_before_contact"] == 1.0 and m["peak_u_v_before_contact"] == 3.0
    assert m["u_v_peak_after_detection_s"] == pytest.approx(0.0, abs=1e-9)
    assert m["u_s_peak_after_detection_s"] == pytest.approx(0.2)
    assert m["u_v_time_above_half_peak_s"] == pytest.approx(0.3)
    assert m["u_s_time_above_half_peak_s"] == pytest.approx(0.8)
    none = run_metrics({"t": t, "rho": rho * 0, "collided": 0 * t}, {"t": tp, "u_v": 0 * tp,
                                                                    "u_s": 0 * tp}, None)
    assert none["first_contact_s"] is None and none["u_v_peak_after_detection_s"] is None


def _parse(argv):
    parser = argparse.ArgumentParser()
    compare.register(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(argv)


def test_compare_runs_pairs_in_parallel_and_writes_the_report(tmp_path, capsys):
    out = tmp_path / "cmp"
    args = _parse(["compare", "scenarios/paper_test1.toml", "--planners", "pfr,pf_mp",
                   "--out", str(out), "--jobs", "2", "--set", "sim.duration=8",
                   "--set", "obstacle.x0=60"])
    assert args.func(args) == 0
    captured = capsys.readouterr()
    assert "2/2" in captured.err and "claims:" in captured.out
    report = json.loads((out / "report.json").read_text())
    assert report["planners"] == ["pfr", "pf_mp"] and report["workers"] == min(2, report["workers"])
    for pl in ("pfr", "pf_mp"):
        v = report["verdicts"]["paper_test1"][pl]
        assert v["status"] == "PASS" and v["planner"] == pl
        assert "u_v_peak_after_detection_s" in v["compare_metrics"]
        assert (out / "paper_test1" / pl / "verdict.json").exists()
        assert (out / "paper_test1" / pl / "run.rrd").stat().st_size > 0
    c = by_id(report["claims"])
    assert len(c) == 21 and c["test3.pf_mp_collides"]["reproduced"] is None  # no test-3 run
    assert c["test1.pfr_avoids_earlier_than_pf_mp"]["reproduced"] in (True, False)
    for name in compare.FIGURES:
        png = out / "paper_test1" / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (out / "report.md").read_text()
    assert "| paper_test1 | PFR-BPPS | PASS |" in md and "| paper_test1 | PF-MP | PASS |" in md
    assert "![paper_test1 tracks](paper_test1/tracks.png)" in md
    assert "test1: PFR-BPPS starts avoiding earlier than PF-MP" in md


@pytest.mark.parametrize("argv, match", [
    (["scenarios/paper_test1.toml", "--planners", "pfr,apf"], "planners must be among"),
    (["scenarios/paper_test1.toml", "scenarios/paper_test1.toml"], "distinct"),
    (["scenarios/paper_test1.toml", "--jobs", "0"], "--jobs"),
])
def test_compare_refuses_bad_input_before_running(tmp_path, capsys, argv, match):
    args = _parse(["compare", *argv, "--out", str(tmp_path / "x")])
    assert args.func(args) == compare.EXIT_INVALID
    assert match in capsys.readouterr().err
    assert not (tmp_path / "x" / "report.json").exists()
