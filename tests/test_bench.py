"""The benchmark harness on its quick configuration: it runs, the JSON has every figure, every
ratio is finite and positive. No test asserts a time."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import pytest

from pfr_mujoco import bench
from pfr_mujoco.bench_planner import SETUPS

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"

HEADLINE = [
    "plant.real_time_factor_1ms", "plant.real_time_factor_0.5ms",
    *[f"planner.{s}.{k}" for s in SETUPS for k in ("median_ms", "p95_ms")],
    "planner.speedup_vs_opti_default", "planner.speedup_vs_slsqp", "tracker.median_ms",
    "loop.real_time_factor",
]


def _get(d: dict, dotted: str):
    """Nested look-up of a dotted key; a key may itself hold a dot (``real_time_factor_0.5ms``)."""
    parts, node, i = dotted.split("."), d, 0
    while i < len(parts):
        for j in range(len(parts), i, -1):
            key = ".".join(parts[i:j])
            if isinstance(node, dict) and key in node:
                node, i = node[key], j
                break
        else:
            raise KeyError(dotted)
    return node


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    parser = argparse.ArgumentParser(prog="pfr-mujoco")
    bench.register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["bench", "--quick", "--json", str(out / "b.json"), "--md",
                              str(out / "b.md"), "--scenarios", str(SCENARIOS)])
    assert args.func(args) == 0
    return json.loads((out / "b.json").read_text()), (out / "b.md").read_text()


def test_json_has_every_figure(quick):
    res, _ = quick
    for key in HEADLINE:
        value = _get(res, key)
        assert isinstance(value, float) and math.isfinite(value) and value > 0, key
        assert res["headline"][key] == value
    for setup in SETUPS:
        s = res["planner"][setup]
        for k in ("success_rate", "iterations_median", "closed_loop_cost", "min_distance_m",
                  "build_s", "n"):
            assert s[k] is not None, (setup, k)
        assert 0.0 <= s["success_rate"] <= 1.0
    assert res["tracker"]["re_setup"]["median_ms"] > 0
    assert res["plant"]["mj_step_1ms"]["real_time_factor"] > 0
    run = res["loop"]["runs"]["paper_test2/pfr"]
    assert run["record"]["real_time_factor"] > 0 and run["record"]["rrd_bytes"] > 0
    assert run["no_record"]["status"] in ("PASS", "FAIL")


def test_ratios_finite_and_positive(quick):
    res, _ = quick
    pl = res["planner"]
    ratios = [pl["speedup_vs_opti_default"], pl["speedup_vs_slsqp"], pl["speedup_vs_ipopt_tuned"],
              *pl["p20"]["speedups_of_default"].values(), res["tracker"]["re_setup_over_update"],
              res["plant"]["overhead_vs_mj_step_1ms"], res["plant"]["overhead_vs_mj_step_0.5ms"]]
    assert all(isinstance(r, float) and math.isfinite(r) and r > 0 for r in ratios)
    for t in res["targets"]:
        assert isinstance(t["met"], bool) and math.isfinite(t["value_over_goal"]), t


def test_machine_info_and_config(quick):
    res, md = quick
    m = res["machine"]
    assert m["cpu_count"] >= 1 and m["python"]
    for dist in ("numpy", "mujoco", "casadi", "osqp", "rerun-sdk"):
        assert m["versions"][dist], dist
    assert res["mode"] == "quick" and res["config"]["horizons"] == [20]
    assert all(b["threads_used"] == 1 for b in m["blas"])
    assert "| target | measured | goal | met |" in md and "opti_default" in md


def test_setups_solve_the_same_nlp(quick):
    """At the first step every setup starts from the same state: the same optimum."""
    p20 = quick[0]["planner"]["p20"]
    for setup in SETUPS:
        assert p20[setup]["cost_step0_rel_diff_vs_default"] < 0.02, setup


def test_blas_threads_restored():
    before = [b["threads_used"] for b in _blas_state()]
    with bench.blas_threads(1) as info:
        assert all(b["threads_used"] == 1 for b in info)
    assert [b["threads_used"] for b in _blas_state()] == before


def _blas_state():
    with bench.blas_threads(None) as info:
        return info


def test_unknown_planner_is_reported_not_raised():
    from pfr_mujoco.bench_sections import loop_section

    out = loop_section({"t2": (str(SCENARIOS / "paper_test2.toml"), ("sim.duration=0.2",))},
                       ("no_such_planner",), 1)
    assert "no_such_planner" in out["unavailable_planners"]
    assert "real_time_factor" not in out


def test_clean_makes_json_safe():
    import numpy as np

    out = bench.clean({"a": float("nan"), "b": np.float64(1.5), "c": (np.int64(2), math.inf)})
    assert out == {"a": None, "b": 1.5, "c": [2, None]}
    json.dumps(out, allow_nan=False)


def test_missing_scenarios_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="--scenarios"):
        bench.find_scenarios(str(tmp_path))
