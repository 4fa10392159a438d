"""Sweeps: run every variant of a sweep spec and draw where a planner stops being safe.

``pfr-mujoco sweep SPEC.toml --out DIR [--backend local|dask] [--scheduler ADDRESS] [--workers N]
[--resume] [--record] [--timeout S]``

The spec format is in :mod:`pfr_mujoco.sweep_spec`; the unit of work (one variant in its own
process, with a timeout) in :mod:`pfr_mujoco.sweep_exec`; results.csv and the maps in
:mod:`pfr_mujoco.sweep_report`. Backends (design.md, "Sweeps"):

- ``local`` (default, standard library): at most one variant per core (or ``--workers``), each in
  its own process, so a crash (``CRASHED``) or a hang (``TIMEOUT``) costs that variant only;
  Ctrl-C kills the running variants and keeps every finished one;
- ``dask``: the same unit of work on a Dask distributed cluster through
  ``Client.get_executor()`` (a ``concurrent.futures.Executor``): ``--scheduler tcp://host:8786``,
  or a local cluster of N single-threaded worker processes bound to 127.0.0.1 with the dashboard
  off. Retries are off (``retries=0``; the local cluster's scheduler also has
  ``allowed-failures = 0``), so a crash is reported, never hidden. Needs ``pfr-mujoco[dask]``.

Output: ``DIR/sweep.json`` (the spec and its variants), ``DIR/variants/<key>/verdict.json`` (and
``run.rrd`` with ``--record``), ``DIR/results.csv`` and ``DIR/maps/*.png``. The parent writes
every file, atomically, as variants finish; workers only send results back.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import contextlib
import functools
import json
import logging
import os
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from .sweep_exec import run_isolated, start_forkserver
from .sweep_report import atomic_write, write_maps, write_results_csv
from .sweep_spec import SweepSpec, SweepSpecError, Variant, load_sweep_spec, replace_timeout

__all__ = ["run_sweep", "SweepResult", "SweepError", "register", "BACKENDS", "FAILED_STATUSES"]

BACKENDS = ("local", "dask")
FAILED_STATUSES = ("CRASHED", "TIMEOUT", "SIM_DIVERGED", "SOLVER_FAILED", "IO_ERROR")
"""Statuses of a variant that did not produce a verdict of the planner ("failed" in progress)."""
UNSAFE_STATUSES = ("COLLISION", "UNSAFE_DISTANCE", "ENVELOPE_VIOLATION")


class SweepError(RuntimeError):
    """A sweep that cannot start (bad backend options, dask missing, scheduler unreachable)."""


@dataclass
class SweepResult:
    """What a sweep did."""

    spec: SweepSpec
    out: Path
    verdicts: dict[str, dict] = field(default_factory=dict)
    """Verdict per variant key, for every variant that has one (run now or resumed)."""
    ran: int = 0
    """Variants run by this call [-]."""
    resumed: int = 0
    """Variants skipped because they already had a verdict (--resume) [-]."""
    interrupted: bool = False
    maps: list[Path] = field(default_factory=list)
    run_time_s: float = 0.0
    """Wall time until the last variant was stored (backend start-up included) [s]."""
    wall_time_s: float = 0.0
    """Wall time of the whole sweep, results.csv and the maps included [s]."""

    @property
    def counts(self) -> Counter:
        """Variants per status (NOT_RUN for those without a verdict)."""
        return Counter(self.verdicts.get(v.key, {}).get("status", "NOT_RUN")
                       for v in self.spec.variants)


# ---- progress -------------------------------------------------------------------------------

def _clock(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


class Progress:
    """A one-line progress bar on a stream: done, unsafe, failed, elapsed and time left."""

    def __init__(self, total: int, *, resumed: int, stream: TextIO | None, name: str) -> None:
        self.total, self.resumed, self.stream, self.name = total, resumed, stream, name
        self.done = self.unsafe = self.failed = 0
        self.t0 = time.monotonic()
        self.tty = bool(stream is not None and getattr(stream, "isatty", lambda: False)())
        self._last_line = -1

    def add(self, status: str) -> None:
        self.done += 1
        self.unsafe += status in UNSAFE_STATUSES
        self.failed += status in FAILED_STATUSES
        self.show()

    def line(self) -> str:
        n = self.resumed + self.done
        width = 24
        fill = int(width * n / self.total) if self.total else width
        elapsed = time.monotonic() - self.t0
        todo = self.total - n
        eta = _clock(elapsed / self.done * todo) if self.done and todo else ("0:00" if not todo
                                                                           else "?")
        resumed = f" ({self.resumed} resumed)" if self.resumed else ""
        return (f"sweep {self.name} [{'#' * fill}{'.' * (width - fill)}] {n}/{self.total} done"
                f"{resumed}, {self.unsafe} unsafe, {self.failed} failed, "
                f"elapsed {_clock(elapsed)}, left {eta}")

    def show(self, *, tick: bool = False) -> None:
        if self.stream is None:
            return
        if self.tty:
            print("\r" + self.line() + "\x1b[K", end="", file=self.stream, flush=True)
        elif not tick:
            step = max(1, self.total // 50)
            if self.done % step == 0 or self.resumed + self.done == self.total:
                print(self.line(), file=self.stream, flush=True)

    def close(self) -> None:
        if self.stream is not None and self.tty:
            print(file=self.stream, flush=True)


# ---- backends -------------------------------------------------------------------------------

@contextlib.contextmanager
def _local_executor(workers: int, stop: threading.Event) -> Iterator[tuple[Any, Any]]:
    start_forkserver()
    pool = cf.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="pfr-sweep")
    try:
        yield pool, functools.partial(run_isolated, stop=stop)
    finally:  # after Ctrl-C, _drive has set `stop`: the running variants are being killed
        pool.shutdown(wait=True, cancel_futures=True)


@contextlib.contextmanager
def _dask_executor(scheduler: str | None, workers: int,
                   stream: TextIO | None) -> Iterator[tuple[Any, Any]]:
    try:
        import dask
        from distributed import Client, LocalCluster
    except ImportError as exc:
        raise SweepError("the dask backend needs dask[distributed]: pip install "
                         "'pfr-mujoco[dask]'") from exc
    cluster = None
    # Local cluster: no retries (allowed-failures 0), and worker processes that may have children
    # of their own (non-daemonic), so the unit of work can use the preloaded fork server.
    config = {"distributed.scheduler.allowed-failures": 0, "distributed.worker.daemon": False}
    with dask.config.set(config):
        try:
            if scheduler:
                client = Client(scheduler, timeout="20s")
            else:
                with _sigint_ignored():  # the workers inherit it: Ctrl-C is the client's to handle
                    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                           host="127.0.0.1", dashboard_address=None,
                                           silence_logs=logging.ERROR)
                client = Client(cluster)
        except (OSError, TimeoutError) as exc:
            if cluster is not None:
                cluster.close()
            raise SweepError(f"cannot reach the Dask scheduler {scheduler or '(local)'}: {exc}") \
                from exc
    try:
        if scheduler and stream is not None:
            allowed = client.run_on_scheduler(_allowed_failures)
            if allowed:
                print(f"pfr-mujoco: note: the scheduler re-runs a task whose worker died up to "
                      f"{allowed} times; start it with DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES"
                      f"=0 to see such crashes at once", file=stream)
        yield client.get_executor(retries=0, pure=False), run_isolated
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


@contextlib.contextmanager
def _sigint_ignored() -> Iterator[None]:
    try:
        old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:  # not the main thread: leave it
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


def _allowed_failures(dask_scheduler=None) -> int:
    return int(dask_scheduler.allowed_failures)


# ---- the sweep ------------------------------------------------------------------------------

def _task(spec: SweepSpec, v: Variant, record: bool) -> dict:
    return {"scenario_text": spec.scenario_text, "scenario_name": spec.scenario_path.name,
            "planner": v.planner, "overrides": v.override_strings(), "record": record,
            "timeout": spec.timeout, "hook": v.hook}


def _variant_info(spec: SweepSpec, v: Variant) -> dict:
    return {"sweep": spec.name, "key": v.key, "index": v.index, "planner": v.planner,
            "seed": v.seed, "overrides": dict(v.overrides), "feasible": v.feasible}


def _store(out: Path, spec: SweepSpec, v: Variant, result: dict) -> dict:
    """Write one finished variant (verdict.json, run.rrd) and return its verdict."""
    verdict = dict(result["verdict"])
    if verdict["status"] in ("CRASHED", "TIMEOUT"):
        verdict = {"schema": 1, "scenario": spec.scenario_name, "planner": v.planner,
                   "seed": v.seed, **verdict}
    else:
        verdict["scenario_file"] = str(spec.scenario_path)
    verdict["variant"] = {**_variant_info(spec, v), "elapsed_s": result.get("elapsed_s")}
    vdir = out / "variants" / v.key
    vdir.mkdir(parents=True, exist_ok=True)
    rrd = vdir / "run.rrd"
    if result.get("recording") is not None:
        atomic_write(rrd, result["recording"])
    else:
        rrd.unlink(missing_ok=True)  # a stale recording of an earlier run of this key
    atomic_write(vdir / "verdict.json",
                  (json.dumps(verdict, indent=2, allow_nan=False) + "\n").encode())
    return verdict


def _finished(out: Path, v: Variant) -> dict | None:
    path = out / "variants" / v.key / "verdict.json"
    try:
        verdict = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return verdict if verdict.get("status") not in (None, "INTERRUPTED") else None


def default_workers() -> int:
    """One variant per core this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def run_sweep(spec: SweepSpec | str | Path, *, out: str | Path, backend: str = "local",
              scheduler: str | None = None, workers: int | None = None, resume: bool = False,
              record: bool = False, timeout: float | None = None,
              progress: TextIO | bool | None = True) -> SweepResult:
    """Run a sweep and write its results under ``out``.

    Args:
        spec: A loaded spec or a spec file.
        out: The sweep directory.
        backend: "local" or "dask".
        scheduler: Dask scheduler address (``tcp://host:8786``); None starts a local cluster.
        workers: Concurrent variants (local) or local-cluster workers; default one per core.
        resume: Skip variants that already have a verdict.json in ``out``.
        record: Also keep each variant's Rerun recording (run.rrd).
        timeout: Per-variant wall-clock limit, replacing the spec's [s].
        progress: Stream for the progress bar; True: stderr; False or None: quiet.

    Returns:
        The result; ``interrupted`` is True after Ctrl-C (finished variants are kept, results.csv
        and the maps are written with the others marked NOT_RUN).

    Raises:
        SweepSpecError: The spec is invalid.
        SweepError: Bad backend options or the backend cannot start.
        OSError: ``out`` cannot be written.
    """
    if not isinstance(spec, SweepSpec):
        spec = load_sweep_spec(spec)
    spec = replace_timeout(spec, timeout)
    if backend not in BACKENDS:
        raise SweepError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if scheduler and backend != "dask":
        raise SweepError("--scheduler needs --backend dask")
    if scheduler and workers is not None:
        raise SweepError("--workers sizes a local cluster; a --scheduler's cluster has its own")
    if workers is not None and workers < 1:
        raise SweepError(f"--workers must be >= 1, got {workers}")
    workers = workers or default_workers()
    if progress is True:
        progress = sys.stderr
    progress = progress or None

    out = Path(out)
    (out / "variants").mkdir(parents=True, exist_ok=True)
    atomic_write(out / "sweep.json", (json.dumps(spec.to_dict(), indent=2) + "\n").encode())
    result = SweepResult(spec=spec, out=out)
    t0 = time.monotonic()
    todo = []
    for v in spec.variants:
        done = _finished(out, v) if resume else None
        if done is not None:
            result.verdicts[v.key] = done
        else:
            todo.append(v)
    result.resumed = len(spec.variants) - len(todo)
    bar = Progress(len(spec.variants), resumed=result.resumed, stream=progress, name=spec.name)
    stop = threading.Event()
    try:
        if todo:
            executor = (_local_executor(workers, stop) if backend == "local" else
                        _dask_executor(scheduler, workers, progress))
            with executor as (pool, unit):
                _drive(pool, unit, spec, todo, out, record, result, bar, stop)
    except KeyboardInterrupt:
        result.interrupted = True
    finally:
        bar.close()
    result.run_time_s = time.monotonic() - t0
    write_results_csv(out / "results.csv", spec, result.verdicts)
    result.maps = write_maps(out / "maps", spec, result.verdicts)
    result.wall_time_s = time.monotonic() - t0
    return result


def _drive(pool, unit, spec, todo, out, record, result, bar, stop) -> None:
    futures = {pool.submit(unit, _task(spec, v, record)): v for v in todo}
    pending = set(futures)
    try:
        while pending:
            finished, pending = cf.wait(pending, timeout=0.5, return_when=cf.FIRST_COMPLETED)
            for fut in sorted(finished, key=lambda f: futures[f].index):
                v = futures[fut]
                try:
                    res = fut.result()
                except Exception as exc:  # noqa: BLE001 - a backend failure (a worker died)
                    res = {"verdict": {"status": "CRASHED",
                                       "message": f"{type(exc).__name__}: {exc}"}}
                if res["verdict"]["status"] == "INTERRUPTED":
                    continue
                result.verdicts[v.key] = _store(out, spec, v, res)
                result.ran += 1
                bar.add(res["verdict"]["status"])
            bar.show(tick=True)
    except BaseException:
        stop.set()
        for fut in pending:
            fut.cancel()
        raise


# ---- command line ---------------------------------------------------------------------------

def _cmd_sweep(args: argparse.Namespace) -> int:
    """``pfr-mujoco sweep``: 0 all variants ran, 3 some CRASHED/TIMEOUT, 2 bad spec, 130 Ctrl-C."""
    try:
        spec = load_sweep_spec(args.spec)
        spec = replace_timeout(spec, args.timeout)
    except SweepSpecError as exc:
        for e in exc.errors:
            print(f"pfr-mujoco: invalid sweep spec {args.spec}: {e}", file=sys.stderr)
        return 2
    n_infeasible = sum(not v.feasible for v in spec.variants)
    print(f"sweep {spec.name}: {len(spec.variants)} variants ({len(spec.planners)} planners x "
          f"{len(spec.seeds)} seeds), backend {args.backend} -> {args.out}/", file=sys.stderr)
    if n_infeasible:
        print(f"  {n_infeasible} variants are infeasible (no planner can avoid the obstacle): "
              "reported INVALID_SCENARIO", file=sys.stderr)
    try:
        res = run_sweep(spec, out=args.out, backend=args.backend, scheduler=args.scheduler,
                        workers=args.workers, resume=args.resume, record=args.record)
    except SweepError as exc:
        print(f"pfr-mujoco: {exc}", file=sys.stderr)
        return 2
    counts = res.counts
    summary = ", ".join(f"{n} {s}" for s, n in sorted(counts.items()))
    print(f"{len(spec.variants)} variants: {summary} ({res.ran} run, {res.resumed} resumed, "
          f"{_clock(res.wall_time_s)})", file=sys.stderr)
    print(f"results: {res.out / 'results.csv'}")
    for m in res.maps:
        print(f"map: {m}")
    if res.interrupted:
        print("pfr-mujoco: interrupted; finished variants are kept (--resume runs the rest)",
              file=sys.stderr)
        return 130
    return 3 if counts["CRASHED"] or counts["TIMEOUT"] else 0


def register(subparsers) -> None:
    """Add the ``sweep`` subcommand to the ``pfr-mujoco`` parser."""
    s = subparsers.add_parser("sweep", help="run a sweep spec: many variants, results.csv, maps")
    s.add_argument("spec", help="sweep spec TOML (see scenarios/sweeps/)")
    s.add_argument("--out", required=True, help="sweep directory")
    s.add_argument("--backend", choices=BACKENDS, default="local",
                   help="local processes (default) or a Dask cluster")
    s.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="Dask scheduler, e.g. tcp://host:8786 (default: a local cluster)")
    s.add_argument("--workers", type=int, default=None, metavar="N",
                   help="concurrent variants / local-cluster workers (default: one per core)")
    s.add_argument("--resume", action="store_true", help="skip variants that have a verdict")
    s.add_argument("--record", action="store_true", help="keep each variant's run.rrd")
    s.add_argument("--timeout", type=float, default=None, metavar="S",
                   help="per-variant wall-clock limit [s] (default: the spec's)")
    s.set_defaults(func=_cmd_sweep)
