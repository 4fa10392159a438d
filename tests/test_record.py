"""Recordings: round trip to the live verdict, file integrity, blueprint, checks on recordings."""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pfr_mujoco.checks import verdict_from_trace
from pfr_mujoco.config import load_scenario
from pfr_mujoco.planning.mpc import Plan
from pfr_mujoco.record import check_recording, read_trace
from pfr_mujoco.record import schema as S
from pfr_mujoco.record.check import check_main
from pfr_mujoco.record.reader import RecordingError
from pfr_mujoco.record.recorder import Recorder, record_trace
from pfr_mujoco.sim.loop import ClosedLoop
from pfr_mujoco.sim.runner import run_scenario
from pfr_mujoco.sim.trace import Trace

ROOT = Path(__file__).resolve().parents[1]
PAPER1 = ROOT / "scenarios" / "paper_test1.toml"
SHORT = ("sim.duration=3", "perception.trigger_distance=100")
"""3 s of paper test 1, the obstacle detected from the start (so the heatmaps are recorded)."""
METRICS = ("max_rho", "time_outside_s", "first_exit_s")


def _rerun_cli() -> str:
    exe = Path(sys.executable).with_name("rerun")
    found = str(exe) if exe.exists() else shutil.which("rerun")
    if found is None:
        pytest.skip("the rerun command line is not installed")
    return found


def _verify(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([_rerun_cli(), "rrd", "verify", str(path)], capture_output=True,
                          text=True, timeout=60)


def _same(a, b) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return math.isclose(a, b, rel_tol=0.0, abs_tol=1e-9)


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    out = tmp_path_factory.mktemp("live")
    res = run_scenario(PAPER1, out=out, overrides=SHORT, progress=False)
    return res, out / "run.rrd"


def test_live_recording_round_trips_to_the_live_verdict(live):
    res, rrd = live
    assert rrd.is_file() and not rrd.with_name("run.rrd.part").exists()
    v = check_recording(rrd)
    live_v = res.verdict
    for k in METRICS:
        assert _same(v["envelope"][k], live_v["envelope"][k]), k
    assert _same(v["min_distance_m"], live_v["min_distance_m"])
    assert v["status"] == live_v["status"]
    assert read_trace(rrd).equals(res.trace)


def test_live_recording_verifies_and_holds_blueprint_fields_and_properties(live):
    from rerun.chunk import RrdReader

    _, rrd = live
    r = _verify(rrd)
    assert r.returncode == 0, r.stderr + r.stdout
    reader = RrdReader(rrd)
    blueprints = reader.blueprints()
    assert [b.application_id for b in blueprints] == [S.APPLICATION_ID]
    bp_entities = {ch.entity_path for ch in reader.stream(store=blueprints[0])}
    assert any("view" in e for e in bp_entities), sorted(bp_entities)[:10]
    entities = {ch.entity_path.lstrip("/") for ch in reader.stream()}
    for path in (S.FIELD_FUSED, S.FIELD_VELOCITY, S.VR0_CONE, S.EGO, S.OBSTACLE, S.PLAN, S.DRIVEN,
                 S.ENVELOPE_POLYGON, S.PHASE_TRAJECTORY, S.EVENTS, S.R_MAX_POS,
                 S.column_path("samples", "rho"), S.column_path("planner", "u_v")):
        assert path in entities, path
    props = {}
    for ch in reader.stream().filter(content=f"/{S.PROPERTIES_ENTITY}/**"):
        props[ch.entity_path.rsplit("/", 1)[-1]] = ch.to_record_batch().to_pydict()
    prov = props[S.PROP_PROVENANCE]
    for key in ("mujoco", "casadi", "osqp", "rerun", "git_revision", "seed"):
        assert key in prov, key
    assert json.loads(props[S.PROP_SCENARIO]["json"][0][0])["name"] == "paper_test1"


def _synthetic(n: int = 300, *, exit_at: float | None = None, rho_out: float = 1.4) -> Trace:
    """A deterministic trace sampled at 100 Hz; rho > 1 from ``exit_at`` for 0.3 s."""
    tr = Trace(meta={"scenario": "paper_test1", "planner": "synthetic", "seed": 0, "y_ref": 0.0,
                     "safe_distance": 2.0, "rho_limit": 1.0})
    t = np.round(np.arange(n) * 0.01, 10)
    rho = 0.2 + 0.1 * np.sin(t)
    if exit_at is not None:
        rho[(t >= exit_at) & (t < exit_at + 0.3)] = rho_out
    base = {c: 0.1 * np.cos(t + k) for k, c in enumerate(tr.samples)}
    base.update(t=t, x=15.0 * t, y=0.05 * t, vx=np.full(n, 15.0), speed=np.full(n, 15.0), rho=rho,
                r_max=np.full(n, 0.5), beta_max=np.full(n, 0.1), obs_x=60.0 + 5.0 * t,
                obs_y=np.zeros(n), distance=60.0 - 10.0 * t, clearance=55.0 - 10.0 * t,
                detected=(t >= 1.0).astype(float), collided=np.zeros(n), ttc=np.full(n, 4.0))
    tr.samples = dict(base)
    k_tr, k_pl = np.arange(0, n, 5), np.arange(0, n, 10)
    tr.tracker = {c: 0.01 * (k_tr + j) for j, c in enumerate(tr.tracker)}
    tr.tracker["t"] = t[k_tr]
    tr.planner = {c: 0.02 * (k_pl + j) for j, c in enumerate(tr.planner)}
    tr.planner["t"] = t[k_pl]
    for i, t0 in enumerate(t[k_pl]):
        tr.plan_source.append(("mpc", "shifted", "braking")[i % 3])
        tr.plan_status.append("ok")
        tr.plan_xy.append(np.stack([15.0 * t0 + np.arange(21.0), np.full(21, 0.1 * i)], axis=1))
    tr.events = [(1.0, "detection", "obstacle detected"), (1.5, "fallback", "shifted plan"),
                 (1.5, "fallback", "braking plan")]
    return tr.freeze()


def test_recording_the_same_trace_twice_gives_equal_content(tmp_path):
    import pyarrow as pa
    from rerun.chunk import RrdReader

    sc = load_scenario(PAPER1, SHORT)
    tr = _synthetic()
    paths = [record_trace(tr, tmp_path / f"{k}.rrd", scenario=sc, planner="synthetic")
             for k in "ab"]

    def content(p):
        out = {}
        for ch in RrdReader(p).stream():
            b = ch.to_record_batch()
            d = {name: (col.cast(pa.int64()) if pa.types.is_duration(col.type) else col).to_pylist()
                 for name, col in zip(b.schema.names, b.columns, strict=True)
                 if name != "rerun.controls.RowId"}  # time-based ids: the only difference
            out.setdefault(ch.entity_path, []).append(repr(d))
        return out

    assert content(paths[0]) == content(paths[1])
    # rerun's own comparison, on a trace without NaN (it counts NaN != NaN as a difference)
    r = subprocess.run([_rerun_cli(), "rrd", "compare", *map(str, paths)], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr[-2000:]


def test_synthetic_envelope_exit_fails_the_check_with_its_first_exit_time(tmp_path):
    sc = load_scenario(PAPER1, SHORT)
    tr = _synthetic(exit_at=1.23)
    live_v = verdict_from_trace(tr, safe_distance=2.0, rho_limit=1.0)
    rrd = record_trace(tr, tmp_path / "run.rrd", scenario=sc, planner="synthetic", verdict=live_v)
    out = tmp_path / "check.json"
    assert check_main(str(rrd), str(out)) == 1
    v = json.loads(out.read_text())
    assert v["status"] == "ENVELOPE_VIOLATION"
    assert v["envelope"]["first_exit_s"] == pytest.approx(1.23, abs=1e-12)
    assert _same(v["envelope"]["time_outside_s"], live_v["envelope"]["time_outside_s"])
    assert read_trace(rrd).equals(tr)


class _Slalom:
    """A planning module that asks for a 3 m lane change every 40 m: on mu 0.4 at 22 m/s the
    tracker pulls the car out of the envelope (a physical exit, independent of the MPC)."""

    name = "slalom"

    def plan(self, ego, obstacle, *, v_ref, y_ref, road):
        t = np.arange(21) * 0.1
        y = np.full(21, 3.0 if (ego.X // 40) % 2 == 0 else 0.0)
        y[0] = ego.Y
        z = np.zeros(21)
        return Plan(t=t, X=ego.X + v_ref * t, Y=y, Xdot=np.full(21, v_ref), Ydot=z, a_x=z[:20],
                    a_y=z[:20], course=z, status="ok", success=True), None


def test_a_run_driven_out_of_the_envelope_makes_check_exit_1(tmp_path, capsys):
    sc = load_scenario(PAPER1, ("sim.duration=4", "mu=0.4", "ego.speed=22", "obstacle.x0=300"))
    loop = ClosedLoop(sc, planner=_Slalom())
    rec = Recorder(tmp_path / "run.rrd", scenario=sc, planner="slalom")
    outcome = loop.run(sink=rec)
    live_v = verdict_from_trace(outcome.trace, safe_distance=sc.checks.safe_distance,
                                rho_limit=sc.checks.rho_limit)
    rec.close(outcome.trace, live_v)
    assert live_v["status"] == "ENVELOPE_VIOLATION"
    assert check_main(str(tmp_path / "run.rrd"), None) == 1
    v = check_recording(tmp_path / "run.rrd")
    t, rho = outcome.trace.samples["t"], outcome.trace.samples["rho"]
    first = float(t[np.argmax(rho > 1.0)])
    assert v["envelope"]["first_exit_s"] == first == live_v["envelope"]["first_exit_s"]
    assert f"first envelope exit at t = {first:.3f} s" in capsys.readouterr().out


def test_interrupted_run_leaves_a_verified_recording(tmp_path, monkeypatch):
    import pfr_mujoco.record.recorder as recorder_mod

    class CtrlC(Recorder):
        def on_plan(self, trace, i, loop):
            super().on_plan(trace, i, loop)
            if i == 8:
                raise KeyboardInterrupt

    monkeypatch.setattr(recorder_mod, "Recorder", CtrlC)
    res = run_scenario(PAPER1, out=tmp_path, overrides=SHORT, progress=False)
    assert res.verdict["status"] == "INTERRUPTED"
    rrd = tmp_path / "run.rrd"
    assert not (tmp_path / "run.rrd.part").exists()
    assert _verify(rrd).returncode == 0
    v = check_recording(rrd)
    assert v["status"] == "INTERRUPTED" and check_main(str(rrd)) == 130
    assert _same(v["envelope"]["max_rho"], res.verdict["envelope"]["max_rho"])


@pytest.mark.skipif(os.name != "posix", reason="SIGINT")
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_on_the_command_line_leaves_a_verified_recording(tmp_path, sig):
    out = tmp_path / "run"
    # long enough (60 s simulated) that the signal always lands mid-run
    cmd = [sys.executable, "-c", "import sys; from pfr_mujoco.cli import main; sys.exit(main())",
           "run", str(PAPER1), "--out", str(out), "--set", "sim.duration=60",
           "--set", "road.length=1200"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30.0
        while not (out / "run.rrd.part").exists() and p.poll() is None:  # recording started
            assert time.monotonic() < deadline
            time.sleep(0.05)
        time.sleep(1.0)
        p.send_signal(sig)
        stdout, stderr = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, stdout + stderr
    assert _verify(out / "run.rrd").returncode == 0
    assert check_recording(out / "run.rrd")["status"] == "INTERRUPTED"
    verdict = json.loads((out / "verdict.json").read_text())
    assert verdict["status"] == "INTERRUPTED" and 0.0 < verdict["sim_time_s"] < 60.0


def test_abort_keeps_a_verifiable_part_file_that_check_refuses(tmp_path):
    sc = load_scenario(PAPER1, SHORT)
    rec = Recorder(tmp_path / "run.rrd", scenario=sc)
    part = rec.abort(_synthetic(), reason="RuntimeError: boom")
    assert part == tmp_path / "run.rrd.part" and not (tmp_path / "run.rrd").exists()
    assert rec.abort() == part  # idempotent; a later close() is a no-op
    rec.close(_synthetic())
    assert not (tmp_path / "run.rrd").exists()
    assert _verify(part).returncode == 0
    with pytest.raises(RecordingError, match="incomplete recording"):
        check_recording(part)


@pytest.mark.parametrize("make, message", [
    (lambda p, good: p.write_bytes(b"not a recording" * 50), "not a readable Rerun recording"),
    (lambda p, good: p.write_bytes(good.read_bytes()[: good.stat().st_size // 2]), "not a readable"),
    (lambda p, good: p.write_bytes(good.read_bytes()[:-64]), "recording"),
    (lambda p, good: None, "no such file"),
])
def test_bad_or_truncated_files_exit_2_with_a_clear_message(tmp_path, live, capsys, make, message):
    _, good = live
    bad = tmp_path / "bad.rrd"
    make(bad, good)
    assert check_main(str(bad)) == 2
    err = capsys.readouterr().err
    assert err.startswith("pfr-mujoco check: ") and message in err


def test_a_recorder_error_during_the_run_becomes_an_event_not_a_crash(tmp_path):
    sc = load_scenario(PAPER1, SHORT)
    tr = _synthetic()
    live = Trace(meta=tr.meta)
    for c in live.samples:
        live.samples[c] = list(tr.samples[c][:150])
    for c in live.planner:
        live.planner[c] = list(tr.planner[c][:15])
    rec = Recorder(tmp_path / "run.rrd", scenario=sc)
    rec.on_plan(live, 14, object())  # a loop without a planner: the heatmaps fail
    assert rec.field_every == 0
    rec.close(tr)
    assert check_recording(tmp_path / "run.rrd")["status"] == "PASS"
