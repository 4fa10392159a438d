"""Headless scenario runs: scenario file -> closed loop -> verdict.json (+ recording).

Whatever happens, a run ends with a verdict: invalid input, faults and interruptions are written
as verdicts too, atomically (temp file, fsync, rename), so a reader never sees half a file.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path

from ..checks import exit_code, verdict_from_trace
from ..config import ScenarioError, feasibility, load_scenario, scenario_to_dict
from ..vehicle import ParameterError


class OutputError(OSError):
    """The output directory or a file in it cannot be written."""


def write_json_atomic(path: Path, data: dict) -> None:
    """Write JSON to ``path`` via a temp file in the same directory, fsync and rename."""
    path = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=2, allow_nan=False)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        raise OutputError(f"cannot write {path}: {exc.strerror or exc}") from exc


def prepare_out_dir(out: Path) -> Path:
    """Create the output directory; refuse paths that cannot hold files."""
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot create output directory {out}: {exc.strerror or exc}") from exc
    if not os.access(out, os.W_OK):
        raise OutputError(f"output directory {out} is not writable")
    return out


@dataclass
class RunResult:
    verdict: dict
    exit_code: int
    trace: object | None = None


def _invalid(scenario: str, planner: str, errors: list[str]) -> dict:
    """Verdict of a scenario refused before simulating (the errors also go to stderr)."""
    for e in errors:
        print(f"pfr-mujoco: invalid scenario: {e}", file=sys.stderr)
    return {"schema": 1, "scenario": scenario, "planner": planner, "seed": None,
            "status": "INVALID_SCENARIO", "errors": errors}


def run_scenario(path, *, planner: str = "pfr", out: Path | None = None,
                 overrides: tuple[str, ...] = (), record: bool = True,
                 progress: bool = True) -> RunResult:
    """Run one scenario file headless and write ``out/verdict.json``.

    Returns the verdict and the exit code (0 pass, 1 verdict failure, 2 invalid input, 3 fault,
    4 I/O error, 130 interrupted).
    """
    from .loop import ClosedLoop, RateError

    name = Path(path).stem
    out_dir = prepare_out_dir(out) if out is not None else None

    def finish(verdict: dict, trace=None) -> RunResult:
        if out_dir is not None:
            write_json_atomic(out_dir / "verdict.json", verdict)
        return RunResult(verdict, exit_code(verdict["status"]), trace)

    try:
        sc = load_scenario(path, overrides)
    except ScenarioError as exc:
        return finish(_invalid(name, planner, str(exc).splitlines()))
    problems = feasibility(sc)
    if problems:
        return finish(_invalid(sc.name, planner, problems))
    try:
        loop = ClosedLoop(sc, planner=planner)
    except (ParameterError, RateError, ValueError) as exc:
        return finish(_invalid(sc.name, planner, [str(exc)]))

    def on_progress(t: float, t_end: float) -> None:
        if progress and sys.stderr.isatty():
            print(f"\r{sc.name} [{planner}] t = {t:5.1f} / {t_end:.1f} s", end="", file=sys.stderr)

    # Ctrl-C and SIGTERM only raise a flag that the loop reads every tracker step: an exception
    # raised inside a solver call could be swallowed by the solver (CasADi turns it into a
    # failed solve), so the run would go on.
    stop = threading.Event()
    old_handlers = {}

    def on_signal(signum, frame):
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            if signal.getsignal(sig) is signal.SIG_IGN:
                continue  # ignored on purpose (a sweep's worker: its parent decides)
            old_handlers[sig] = signal.signal(sig, on_signal)
        except ValueError:  # not in the main thread: KeyboardInterrupt still ends the run
            break
    recorder = None
    if record and out_dir is not None:
        from ..record.recorder import Recorder  # only record/ imports rerun

        recorder = Recorder(out_dir / "run.rrd", scenario=sc, planner=planner)
    try:
        outcome = loop.run(progress=on_progress, sink=recorder, should_stop=stop.is_set)
    except BaseException as exc:
        if recorder is not None:
            recorder.abort(reason=f"{type(exc).__name__}: {exc}")
        raise
    finally:
        for sig, handler in old_handlers.items():
            signal.signal(sig, handler)
        if progress and sys.stderr.isatty():
            print(file=sys.stderr)
    verdict = verdict_from_trace(outcome.trace, safe_distance=sc.checks.safe_distance,
                                 rho_limit=sc.checks.rho_limit, status=outcome.fault)
    if recorder is not None:
        try:
            recorder.close(outcome.trace, verdict)
        except OSError as exc:
            raise OutputError(f"cannot write {out_dir / 'run.rrd'}: {exc}") from exc
    if outcome.message:
        verdict["message"] = outcome.message
    verdict["scenario_file"] = str(path)
    verdict["scenario_params"] = scenario_to_dict(sc)
    verdict["events"] = [list(e) for e in outcome.trace.events[:200]]
    return finish(verdict, outcome.trace)


def summary_line(v: dict) -> str:
    """One human line of a verdict."""
    head = f"{v['scenario']} [{v['planner']}]: {v['status']}"
    if v["status"] == "INVALID_SCENARIO":
        return head
    env = v["envelope"]

    def f(x, fmt=".2f"):
        return "n/a" if x is None else format(x, fmt)

    return (f"{head}  min distance {f(v['min_distance_m'])} m, min clearance "
            f"{f(v['min_clearance_m'])} m, max rho {f(env['max_rho'], '.3f')}, outside "
            f"{f(env['time_outside_s'])} s, planner median {f(v['planner_ms']['median'])} ms, "
            f"fallback steps {v['fallback_steps']}")
