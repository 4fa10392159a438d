"""Sweeps: strict specs, stable keys and seeds, isolation of crashes and hangs, resume, backends.

Crashes and hangs are injected through the spec's test-only ``[[_test_hook]]`` table, accepted
only with PFR_MUJOCO_TEST_HOOKS=1.
"""

import argparse
import csv
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from pfr_mujoco.sweep import Progress, register, run_sweep
from pfr_mujoco.sweep_exec import run_isolated
from pfr_mujoco.sweep_spec import (
    TEST_HOOKS_ENV,
    SweepSpecError,
    load_sweep_spec,
    loads_sweep_spec,
    spawn_seeds,
    variant_key,
)

ROOT = Path(__file__).resolve().parents[1]
SCEN = ROOT / "scenarios" / "paper_test1.toml"
CI_SMALL = ROOT / "scenarios" / "sweeps" / "ci_small.toml"
PAPER = ROOT / "scenarios" / "sweeps" / "paper.toml"

HEAD = f"""\
format_version = 1
name = "t"
scenario = "{SCEN}"
"""
SHORT = '"sim.duration" = 0.5'  # in [set]: 0.5 s of simulated time, the obstacle is never seen


def spec_text(body: str, head: str = HEAD) -> str:
    return head + textwrap.dedent(body)


def cli(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="pfr-mujoco")
    register(p.add_subparsers(dest="command", required=True))
    args = p.parse_args(argv)
    return args.func(args)


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture
def hooks(monkeypatch):
    monkeypatch.setenv(TEST_HOOKS_ENV, "1")


# ---- the spec ---------------------------------------------------------------------------------

def test_variants_enumerate_cases_grid_planners_seeds_in_file_order():
    spec = loads_sweep_spec(spec_text("""
        seeds = [3, 1]
        [grid]
        mu = [0.85, 0.4]
        ego.speed = [15, 20.0]
        [[cases]]
        "perception.trigger_distance" = 30.0
        [[cases]]
        "perception.trigger_distance" = 50.0
    """))
    assert spec.axes == ("mu", "ego.speed", "perception.trigger_distance")
    assert len(spec.variants) == 2 * 2 * 2 * 2
    points = [(dict(v.axis_values)["perception.trigger_distance"], dict(v.axis_values)["mu"],
               dict(v.axis_values)["ego.speed"], v.seed) for v in spec.variants]
    assert points[:5] == [(30.0, 0.85, 15.0, 3), (30.0, 0.85, 15.0, 1), (30.0, 0.85, 20.0, 3),
                          (30.0, 0.85, 20.0, 1), (30.0, 0.4, 15.0, 3)]
    assert [v.index for v in spec.variants] == list(range(16))
    assert isinstance(dict(spec.variants[0].overrides)["ego.speed"], float)  # typed: 15 -> 15.0


def test_keys_are_a_stable_hash_of_scenario_overrides_planner_and_seed():
    # stored value: a change here orphans every existing sweep directory's verdicts on --resume
    assert variant_key("paper_test1", {"mu": 0.4, "ego.speed": 15.0}, "pfr", 0) == \
        variant_key("paper_test1", {"ego.speed": 15.0, "mu": 0.4}, "pfr", 0) == "4b28ecb640969b27"
    a = loads_sweep_spec(spec_text('[grid]\n"ego.speed" = [15]\n'))
    b = loads_sweep_spec(spec_text('[set]\nego.speed = 15.0\n'))
    assert a.variants[0].key == b.variants[0].key  # quoted, dotted, int or float: one variant
    c = loads_sweep_spec(spec_text('seeds = [1]\n[set]\nego.speed = 15.0\n'))
    assert c.variants[0].key != a.variants[0].key


def test_a_seed_count_spawns_deterministic_seeds_from_the_spec_seed():
    spec = loads_sweep_spec(spec_text("seed = 42\nseeds = 3\n"))
    children = np.random.SeedSequence(42).spawn(3)
    expected = tuple(int(c.generate_state(1, np.uint64)[0] >> np.uint64(1)) for c in children)
    assert spec.seeds == expected == spawn_seeds(42, 3)
    assert len(set(spec.seeds)) == 3 and all(0 <= s < 2**63 for s in spec.seeds)
    assert loads_sweep_spec(spec_text("seed = 42\nseeds = 3\n")).seeds == spec.seeds
    assert loads_sweep_spec(spec_text("")).seeds == (0,)  # absent: the scenario's own seed


def test_shipped_specs_load():
    small, paper = load_sweep_spec(CI_SMALL), load_sweep_spec(PAPER)
    assert len(small.variants) == 4 and small.axes == ("ego.speed", "mu")
    assert len(paper.variants) == 120
    assert set(paper.axes) == {"ego.speed", "obstacle.speed", "mu", "perception.trigger_distance"}


BAD_SPECS = [
    ("plannerz = ['pfr']\n", r"plannerz: unknown key \(did you mean 'planners'\?\)"),
    ("planners = ['nope']\n", r"planners\[0\]: must be one of"),
    ("timeout = -1.0\n", r"timeout: must be > 0"),
    ("seeds = 0\n", r"seeds: a count must be >= 1"),
    ("seeds = [1, 'a']\n", r"seeds\[1\]: expected an integer"),
    ("[grid]\n\"ego.sped\" = [1.0]\n", r"grid\.ego\.sped: unknown key \(did you mean 'speed'\?\)"),
    ("[grid]\nmu = [0.85, -1.0]\n", r"grid\.mu\[1\]: must be in \(0, 2\]"),
    ("[grid]\nmu = ['high']\n", r"grid\.mu\[0\]: expected a number, got string 'high'"),
    ("[grid]\nmu = 0.4\n", r"grid\.mu: expected a non-empty array"),
    ("[grid]\nseed = [1, 2]\n", r"grid\.seed: seed cannot be swept: use the spec's `seeds`"),
    ("[set]\nmu = 0.4\n[grid]\nmu = [0.5]\n", r"grid\.mu: mu is also in \[set\]"),
    ("[[cases]]\n\"sim.physics_dt\" = 0.0\n", r"cases\[0\]\.sim\.physics_dt: must be in \(0, 0\.005\]"),
    ("[grid]\n\"ego.speed\" = [15.0, 40.0]\n",
     r"variant \(ego\.speed=40\.0\): sim\.duration: at ego\.speed 40 m/s"),
    ("[[_test_hook]]\naction = 'exit'\n", r"_test_hook: unknown key \(test-only"),
]


@pytest.mark.parametrize("body, message", BAD_SPECS)
def test_a_bad_spec_names_the_field(body, message):
    with pytest.raises(SweepSpecError, match=message):
        loads_sweep_spec(spec_text(body))


def test_every_problem_is_reported_together_and_a_missing_scenario_is_named(tmp_path):
    with pytest.raises(SweepSpecError) as exc:
        loads_sweep_spec('format_version = 2\nname = "x"\nscenario = "nowhere.toml"\n',
                         base_dir=tmp_path)
    paths = [e.path for e in exc.value.errors]
    assert paths == ["format_version", "scenario"]
    assert "nowhere.toml" in str(exc.value)


def test_the_command_line_refuses_a_bad_spec_with_exit_2(tmp_path, capsys):
    spec = tmp_path / "bad.toml"
    spec.write_text(spec_text("[grid]\n\"obstacle.sped\" = [1.0]\n"))
    assert cli(["sweep", str(spec), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "grid.obstacle.sped" in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


# ---- the unit of work -------------------------------------------------------------------------

@pytest.mark.parametrize("method", ["forkserver", "subprocess"])
def test_the_unit_of_work_reports_crashes_and_hangs(method):
    task = {"scenario_text": SCEN.read_text(), "scenario_name": SCEN.name, "planner": "pfr",
            "overrides": ("sim.duration=0.5",), "record": False, "timeout": 30.0}
    kill = run_isolated({**task, "hook": "kill"}, method=method)["verdict"]
    assert kill["status"] == "CRASHED" and "SIGKILL" in kill["message"]
    exc = run_isolated({**task, "hook": "raise"}, method=method)["verdict"]
    assert exc["status"] == "CRASHED" and "RuntimeError: injected" in exc["message"]
    t0 = time.monotonic()
    hang = run_isolated({**task, "hook": "hang", "timeout": 1.0}, method=method)["verdict"]
    assert hang["status"] == "TIMEOUT" and time.monotonic() - t0 < 5.0


# ---- sweeps -----------------------------------------------------------------------------------

def test_a_crash_and_a_hang_cost_one_variant_each_and_the_sweep_completes(tmp_path, hooks,
                                                                          capsys):
    spec = tmp_path / "faults.toml"
    spec.write_text(spec_text(f"""
        timeout = 6.0
        [set]
        {SHORT}
        [grid]
        "ego.speed" = [14.0, 15.0, 16.0, 17.0]
        [[_test_hook]]
        action = "exit"
        where = {{"ego.speed" = 14.0}}
        [[_test_hook]]
        action = "raise"
        where = {{"ego.speed" = 15.0}}
        [[_test_hook]]
        action = "hang"
        where = {{"ego.speed" = 16.0}}
    """))
    out = tmp_path / "out"
    assert cli(["sweep", str(spec), "--out", str(out), "--workers", "2"]) == 3
    rows = read_csv(out / "results.csv")
    assert [r["status"] for r in rows] == ["CRASHED", "CRASHED", "TIMEOUT", "PASS"]
    assert "exited with code 3" in rows[0]["message"]
    assert "RuntimeError" in rows[1]["message"] and "6 s" in rows[2]["message"]
    v = json.loads((out / "variants" / rows[2]["key"] / "verdict.json").read_text())
    assert v["status"] == "TIMEOUT" and v["variant"]["overrides"]["ego.speed"] == 16.0
    err = capsys.readouterr().err
    assert "4/4 done" in err and "3 failed" in err


def test_resume_skips_finished_keys_and_runs_the_rest(tmp_path):
    spec = tmp_path / "s.toml"
    spec.write_text(spec_text(f'seeds = [5, 6]\n[set]\n{SHORT}\n'))
    out = tmp_path / "out"
    first = run_sweep(spec, out=out, workers=2, record=True, progress=None)
    assert first.ran == 2 and first.counts["PASS"] == 2
    keys = [v.key for v in first.spec.variants]
    assert [first.verdicts[k]["seed"] for k in keys] == [5, 6]  # the seed reached the run
    assert all((out / "variants" / k / "run.rrd").stat().st_size > 0 for k in keys)
    csv_before = (out / "results.csv").read_text()
    verdict0 = out / "variants" / keys[0] / "verdict.json"
    mtime0 = verdict0.stat().st_mtime_ns

    again = run_sweep(spec, out=out, resume=True, progress=None)
    assert (again.ran, again.resumed) == (0, 2)
    assert verdict0.stat().st_mtime_ns == mtime0
    assert (out / "results.csv").read_text() == csv_before

    (out / "variants" / keys[1] / "verdict.json").unlink()
    third = run_sweep(spec, out=out, resume=True, progress=None)
    assert (third.ran, third.resumed) == (1, 1)
    assert (out / "results.csv").read_text() == csv_before
    assert not (out / "variants" / keys[1] / "run.rrd").exists()  # not recorded this time


def test_ctrl_c_stops_cleanly_and_keeps_what_finished(tmp_path):
    spec = tmp_path / "s.toml"
    spec.write_text(spec_text(f"""
        [set]
        {SHORT}
        [grid]
        "ego.speed" = [15.0, 16.0]
        [[_test_hook]]
        action = "hang"
        where = {{"ego.speed" = 16.0}}
    """))
    out = tmp_path / "out"
    code = ("import argparse, sys\n"
            "from pfr_mujoco.sweep import register\n"
            "p = argparse.ArgumentParser(prog='pfr-mujoco')\n"
            "register(p.add_subparsers(dest='command', required=True))\n"
            f"a = p.parse_args(['sweep', {str(spec)!r}, '--out', {str(out)!r}, '--workers', '2'])\n"
            "sys.exit(a.func(a))\n")
    env = {**os.environ, TEST_HOOKS_ENV: "1"}
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, env=env,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while not list((out / "variants").glob("*/verdict.json")):
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.1)
        time.sleep(0.5)  # the hanging variant is running now
        os.killpg(proc.pid, signal.SIGINT)  # what the terminal does: the whole process group
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    rows = read_csv(out / "results.csv")
    assert [r["status"] for r in rows] == ["PASS", "NOT_RUN"]
    assert len(list((out / "variants").glob("*/verdict.json"))) == 1


def test_local_and_dask_backends_give_identical_results(tmp_path):
    pytest.importorskip("distributed")
    local = run_sweep(CI_SMALL, out=tmp_path / "local", backend="local", workers=2,
                      progress=None)
    dask = run_sweep(CI_SMALL, out=tmp_path / "dask", backend="dask", workers=2, progress=None)
    text = (tmp_path / "local" / "results.csv").read_text()
    assert text == (tmp_path / "dask" / "results.csv").read_text()
    rows = read_csv(tmp_path / "local" / "results.csv")
    assert len(rows) == 4 and all(r["status"] not in ("CRASHED", "TIMEOUT") for r in rows)
    assert "wall_time_s" not in rows[0] and "planner_ms" not in rows[0]
    assert not local.interrupted and not dask.interrupted
    png = tmp_path / "local" / "maps" / "ego.speed__mu.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_dask_backend_reports_a_crash_without_retrying_it(tmp_path, hooks):
    pytest.importorskip("distributed")
    spec = tmp_path / "s.toml"
    spec.write_text(spec_text(f"""
        [set]
        {SHORT}
        [grid]
        "ego.speed" = [15.0, 16.0]
        [[_test_hook]]
        action = "kill"
        where = {{"ego.speed" = 15.0}}
    """))
    res = run_sweep(spec, out=tmp_path / "out", backend="dask", workers=2, progress=None)
    rows = read_csv(tmp_path / "out" / "results.csv")
    assert [r["status"] for r in rows] == ["CRASHED", "PASS"]
    assert "SIGKILL" in rows[0]["message"] and res.ran == 2


def test_backend_options_are_checked(tmp_path, capsys):
    args = ["sweep", str(CI_SMALL), "--out", str(tmp_path / "o")]
    assert cli(args + ["--scheduler", "tcp://127.0.0.1:1"]) == 2
    assert "--scheduler needs --backend dask" in capsys.readouterr().err
    assert cli(args + ["--workers", "0"]) == 2
    assert cli(args + ["--timeout", "0"]) == 2
    assert "--timeout: must be > 0" in capsys.readouterr().err


def test_progress_line_shows_done_failed_and_time_left():
    bar = Progress(10, resumed=2, stream=None, name="s")
    bar.add("PASS")
    bar.add("COLLISION")
    bar.add("TIMEOUT")
    line = bar.line()
    assert "5/10 done (2 resumed), 1 unsafe, 1 failed" in line and "left " in line


@pytest.mark.slow
def test_dask_backend_on_an_existing_scheduler(tmp_path):
    """--scheduler: a cluster the sweep did not start (daemonic workers: subprocess children)."""
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        run_sweep(CI_SMALL, out=tmp_path / "remote", backend="dask",
                  scheduler=cluster.scheduler_address, progress=None)
    run_sweep(CI_SMALL, out=tmp_path / "local", workers=2, progress=None)
    assert (tmp_path / "remote" / "results.csv").read_text() == \
        (tmp_path / "local" / "results.csv").read_text()
