"""Checks on recordings: the verdict recomputed from ``run.rrd`` alone, and the ``check`` command.

The envelope, distance and collision verdict is recomputed from the recorded trace columns with the
same :func:`~pfr_mujoco.checks.verdict_from_trace` as a live run; the stored verdict is not read.
Only a fault of the run itself (simulation diverged, solver failed, interrupted), which no check can
recompute, is taken from the recording.
"""

from __future__ import annotations

import sys
from pathlib import Path

from ..checks import FAULTS, exit_code, verdict_from_trace
from .reader import RecordingError, read_run

EXIT_BAD_FILE = 2
"""Exit code of ``check`` for a missing, unreadable, truncated or incomplete recording."""


def check_recording(path) -> dict:
    """The verdict (``verdict.json`` schema) of a recording, recomputed from its trace.

    Raises:
        RecordingError: the file is missing, unreadable, truncated or incomplete.
    """
    path = Path(path)
    trace, run_status = read_run(path)
    meta = trace.meta
    if "safe_distance" not in meta or "rho_limit" not in meta:
        raise RecordingError(f"{path}: the recording has no safe_distance / rho_limit")
    fault = run_status if run_status in (*FAULTS, "INTERRUPTED") else None
    verdict = verdict_from_trace(trace, safe_distance=float(meta["safe_distance"]),
                                 rho_limit=float(meta["rho_limit"]), status=fault)
    verdict["recording"] = str(path)
    verdict["events"] = [list(e) for e in trace.events[:200]]  # as the runner writes them
    return verdict


def check_main(rrd_path: str, json_out: str | None = None) -> int:
    """``pfr-mujoco check RUN.rrd [--json OUT]``: print a summary, return the exit code.

    0 pass, 1 verdict failure (envelope, distance, collision), 2 bad or unreadable file; a run that
    faulted keeps its fault code (3, or 130 when interrupted).
    """
    from ..sim.runner import OutputError, summary_line, write_json_atomic

    try:
        verdict = check_recording(rrd_path)
    except RecordingError as exc:
        print(f"pfr-mujoco check: {exc}", file=sys.stderr)
        return EXIT_BAD_FILE
    print(summary_line(verdict))
    env = verdict["envelope"]
    if env["first_exit_s"] is not None:
        print(f"first envelope exit at t = {env['first_exit_s']:.3f} s")
    if json_out:
        try:
            write_json_atomic(Path(json_out), verdict)
        except OutputError as exc:
            print(f"pfr-mujoco check: I/O error: {exc}", file=sys.stderr)
            return 4
    return exit_code(verdict["status"])


if __name__ == "__main__":  # pragma: no cover
    sys.exit(check_main(sys.argv[1], sys.argv[2] if len(sys.argv) > 2 else None))
