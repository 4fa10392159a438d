"""The unit of work of a sweep: one variant, run in its own process, with a wall-clock limit.

:func:`run_isolated` is what every backend runs (the local thread pool, a Dask worker): it starts a
child process that runs ``run_scenario`` into a private temporary directory and leaves a pickled
result file; it waits for the child up to the timeout and turns every way of ending into a result:

- the child wrote its result: the verdict (and the recording's bytes, with ``record``);
- the child raised: ``CRASHED`` with the exception; it died (``os._exit``, a signal, a segfault):
  ``CRASHED`` with its exit code or signal; it ran past the timeout: killed, ``TIMEOUT``;
- the caller's ``stop`` event was set (Ctrl-C): killed, ``INTERRUPTED``.

The child comes from the ``forkserver`` start method with numpy, MuJoCo, CasADi and the closed
loop preloaded (a fork of a warm server, about 10 ms), or, where this process may not have
multiprocessing children (a daemonic Dask worker), from ``python -m pfr_mujoco.sweep_exec``.
The child ignores SIGINT (the caller decides what an interrupt stops) and arms ``alarm()`` past its
timeout, so it ends by itself even if its parent is gone. Nothing here writes to the sweep's
directory: the caller does, so a remote worker needs no shared file system.
"""

from __future__ import annotations

import contextlib
import faulthandler
import math
import multiprocessing
import multiprocessing.connection
import multiprocessing.forkserver
import os
import pickle
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from pathlib import Path
from typing import Any

__all__ = ["run_isolated", "start_forkserver", "PRELOAD", "SWEEP_STATUSES"]

PRELOAD = ("numpy", "mujoco", "casadi", "osqp", "pfr_mujoco.sim.runner", "pfr_mujoco.sim.loop",
           "pfr_mujoco.sweep_exec")
"""Modules the fork server imports once, so that every variant starts warm."""

SWEEP_STATUSES = ("CRASHED", "TIMEOUT", "INTERRUPTED")
"""Statuses a sweep sets itself, on top of the verdict statuses of ``checks.STATUSES``."""

ALARM_GRACE_S = 10
"""The child's own alarm fires this long after the timeout, if nobody killed it before [s]."""

POLL_S = 0.05
"""How often the waiting thread looks at the stop event [s]."""

_SINGLE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
"""One BLAS thread per variant: the sweep already runs one variant per core."""


# ---- in the child -------------------------------------------------------------------------

def _apply_hook(action: str | None) -> None:
    """Test-only fault injection (a spec's ``[[_test_hook]]``, accepted only under tests)."""
    if action == "exit":
        os._exit(3)
    if action == "kill":
        os.kill(os.getpid(), signal.SIGKILL)
    if action == "raise":
        raise RuntimeError("injected failure (test hook)")
    if action == "hang":
        while True:
            time.sleep(3600)


def _exit_with(readable_when_parent_dies, work: str) -> None:
    """End this process at once when the parent is gone (a worker killed with its cluster),
    removing the work directory the parent can no longer remove."""

    def watch() -> None:
        with contextlib.suppress(OSError, ValueError):
            if callable(readable_when_parent_dies):
                readable_when_parent_dies()
            else:
                multiprocessing.connection.wait([readable_when_parent_dies])
        shutil.rmtree(work, ignore_errors=True)
        os._exit(70)

    threading.Thread(target=watch, name="pfr-sweep-orphan-watch", daemon=True).start()


def _child_main(task: dict, work: str) -> None:
    """Run one variant and leave ``work/result.pkl``; any failure is reported by the parent."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    parent = multiprocessing.parent_process()
    if parent is not None:  # forkserver child: the parent's sentinel pipe closes when it dies
        _exit_with(parent.sentinel, work)
    signal.alarm(int(math.ceil(task["timeout"])) + ALARM_GRACE_S)
    work_dir = Path(work)
    # Solver banners and the runner's messages go to the variant's log, not the sweep's terminal.
    sys.stdout.flush()
    sys.stderr.flush()
    log = os.open(work_dir / "child.log", os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(log, 1)
    os.dup2(log, 2)
    os.close(log)
    faulthandler.enable()  # a segfault leaves its Python stack in the log
    try:
        _apply_hook(task.get("hook"))
        from pfr_mujoco.sim.runner import run_scenario

        # The scenario travels as text, so a remote worker needs no shared file system.
        scenario = work_dir / task["scenario_name"]
        scenario.write_text(task["scenario_text"])
        out = work_dir / "out"
        res = run_scenario(scenario, planner=task["planner"], out=out,
                           overrides=tuple(task["overrides"]), record=task["record"],
                           progress=False)
        rrd = out / "run.rrd"
        result = {"verdict": res.verdict,
                  "recording": rrd.read_bytes() if task["record"] and rrd.exists() else None}
    except BaseException as exc:  # noqa: BLE001 - every failure is this variant's result
        result = {"error": f"{type(exc).__name__}: {exc}",
                  "traceback": traceback.format_exc(limit=20)}
    tmp = work_dir / "result.pkl.tmp"
    tmp.write_bytes(pickle.dumps(result, protocol=pickle.HIGHEST_PROTOCOL))
    os.replace(tmp, work_dir / "result.pkl")


# ---- in the parent ------------------------------------------------------------------------

def start_forkserver() -> None:
    """Start the fork server now, preloaded and with one BLAS thread, if it is not running yet.

    Call it from the main thread before starting variants (it sets the server's environment).
    """
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(list(PRELOAD))
    saved = {k: os.environ.get(k) for k in _SINGLE_THREAD_ENV}
    os.environ.update(_SINGLE_THREAD_ENV)
    try:
        multiprocessing.forkserver.ensure_running()
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _can_fork_children() -> bool:
    return not multiprocessing.current_process().daemon


class _ForkChild:
    def __init__(self, task: dict, work: str) -> None:
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(list(PRELOAD))  # no-op once the server runs
        self.proc = ctx.Process(target=_child_main, args=(task, work), name="pfr-sweep-variant")
        self.proc.start()

    def wait(self, seconds: float) -> int | None:
        self.proc.join(seconds)
        return self.proc.exitcode

    def kill(self) -> None:
        self.proc.kill()
        self.proc.join()

    def close(self) -> None:
        if self.proc.exitcode is None:
            self.kill()
        self.proc.close()


class _SubprocessChild:
    def __init__(self, task: dict, work: str) -> None:
        task_path = Path(work) / "task.pkl"
        task_path.write_bytes(pickle.dumps(task))
        env = {**os.environ, **_SINGLE_THREAD_ENV}
        with open(Path(work) / "child.log", "ab") as log:  # interpreter errors before dup2
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "pfr_mujoco.sweep_exec", str(task_path), work],
                stdin=subprocess.PIPE, stdout=log, stderr=log, env=env)

    def wait(self, seconds: float) -> int | None:
        try:
            return self.proc.wait(seconds)
        except subprocess.TimeoutExpired:
            return None

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait()

    def close(self) -> None:
        if self.proc.poll() is None:
            self.kill()
        with contextlib.suppress(OSError):
            self.proc.stdin.close()


def _exit_text(code: int) -> str:
    if code < 0:
        try:
            return f"killed by signal {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exited with code {code} without a result"


def run_isolated(task: dict, *, stop: threading.Event | None = None,
                 method: str = "auto") -> dict[str, Any]:
    """Run one variant in a child process and return what became of it.

    Args:
        task: ``scenario_text`` and ``scenario_name`` (the base scenario file's text and
            name), ``planner``, ``overrides`` (``key=value`` strings), ``record``,
            ``timeout`` [s] and optionally ``hook`` (test-only).
        stop: When set, the child is killed and the result is ``INTERRUPTED``.
        method: "forkserver", "subprocess", or "auto" (the fork server where this process may
            have multiprocessing children, else a subprocess).

    Returns:
        ``{"verdict": dict, "recording": bytes | None, "elapsed_s": float}`` where a verdict made
        here (CRASHED, TIMEOUT, INTERRUPTED) has ``status`` and ``message`` only.
    """
    if method == "auto":
        method = "forkserver" if _can_fork_children() else "subprocess"
    if method not in ("forkserver", "subprocess"):
        raise ValueError(f"method must be auto, forkserver or subprocess, got {method!r}")
    work = tempfile.mkdtemp(prefix="pfr-sweep-")
    t0 = time.monotonic()
    child = None
    try:
        child = (_ForkChild if method == "forkserver" else _SubprocessChild)(task, work)
        deadline = t0 + float(task["timeout"])
        code, ended = None, None
        while code is None:
            if stop is not None and stop.is_set():
                ended = "INTERRUPTED"
            elif time.monotonic() >= deadline:
                ended = "TIMEOUT"
            if ended:
                child.kill()
                break
            code = child.wait(min(POLL_S, max(0.0, deadline - time.monotonic())))
        elapsed = time.monotonic() - t0
        if ended == "TIMEOUT":
            return _made("TIMEOUT", f"no result after {task['timeout']:g} s; killed", elapsed)
        if ended == "INTERRUPTED":
            return _made("INTERRUPTED", "stopped by the user", elapsed)
        result_path = Path(work) / "result.pkl"
        if not result_path.exists():
            return _made("CRASHED", f"the variant's process {_exit_text(code)}", elapsed,
                         log_tail=_tail(Path(work) / "child.log"))
        result = pickle.loads(result_path.read_bytes())
        if "error" in result:
            return _made("CRASHED", result["error"], elapsed, traceback=result["traceback"])
        return {"verdict": result["verdict"], "recording": result["recording"], "elapsed_s": elapsed}
    finally:
        if child is not None:
            child.close()  # kills it first if it still runs (an error in this function)
        shutil.rmtree(work, ignore_errors=True)


def _tail(path: Path, n: int = 20) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return ""


def _made(status: str, message: str, elapsed: float, **extra) -> dict[str, Any]:
    return {"verdict": {"status": status, "message": message, **extra}, "recording": None,
            "elapsed_s": elapsed}


def _subprocess_main(argv: list[str]) -> int:
    task_path, work = argv
    with contextlib.suppress(KeyboardInterrupt):
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    _exit_with(sys.stdin.buffer.read, work)  # the parent holds our stdin open: EOF = it is gone
    _child_main(pickle.loads(Path(task_path).read_bytes()), work)
    return 0


if __name__ == "__main__":
    sys.exit(_subprocess_main(sys.argv[1:]))
