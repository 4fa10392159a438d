"""``pfr-mujoco bench``: the speed figures of the testbed, measured in one process.

Sections (each builds first, runs an excluded warm-up, then measured rounds in which its variants
take turns; times are CPU times, ``time.process_time``, medians and p95; every ratio comes from
the same run):

- plant: physics steps per second and real-time factor at 1 ms and 0.5 ms with the Fiala tyre,
  against bare ``mj_step`` of the same model (:func:`~pfr_mujoco.bench_sections.plant_section`);
- planner: per-step solve time, success, iterations, closed-loop cost and minimum distance of
  four setups of the PFR-BPPS NLP on the closed test-2 sequence (:mod:`pfr_mujoco.bench_planner`);
- tracker: per-step time with the QP updated in place versus set up again;
- loop: real-time factor of each paper test with each known planner, recording off and on.

BLAS: the OpenBLAS libraries loaded in the process (numpy's, scipy's, CasADi's for MUMPS) are
set to one thread for the run (``--blas-threads``) and restored after. With two threads an idle
OpenBLAS worker spins after every small call and its CPU time is counted: SLSQP measured 4.5x
slower and every setup run after it up to 2x slower. No environment variable is changed.

``--quick`` (the CI configuration) runs tiny repetitions, p = 20 only and one short loop.

    pfr-mujoco bench [--quick] [--json OUT] [--md OUT]
    python -m pfr_mujoco.bench [--quick] ...
"""

from __future__ import annotations

import argparse
import ctypes
import dataclasses
import datetime
import math
import os
import platform
import shutil
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

TESTS = ("paper_test1", "paper_test2", "paper_test3")
LOOP_PLANNERS = ("pfr", "pf_mp", "mb_mp")
QUICK_LOOP = ("paper_test2", ("obstacle.x0=60", "sim.duration=2.0"))
"""Quick mode's one short loop: test 2 with the obstacle detected at 1 s, 2 s long."""


@dataclass(frozen=True)
class BenchConfig:
    """What to run; :meth:`full` and :meth:`quick` are the two presets."""

    mode: str = "full"
    plant_chunks: int = 30
    horizons: tuple[int, ...] = (20, 40)
    planner_steps: int = 30
    planner_repeats: int = 3
    planner_warmup_steps: int = 3
    tracker_steps: int = 60
    tracker_repeats: int = 5
    loop_tests: tuple[str, ...] = TESTS
    loop_overrides: tuple[str, ...] = ()
    loop_planners: tuple[str, ...] = LOOP_PLANNERS
    loop_repeats: int = 2
    jit: bool = True
    """Also time the default with compiled functions (needs a C compiler; skipped without)."""
    blas_threads: int | None = 1
    scenarios_dir: str | None = None

    @classmethod
    def full(cls, **kw) -> BenchConfig:
        return cls(**kw)

    @classmethod
    def quick(cls, **kw) -> BenchConfig:
        base = dict(mode="quick", plant_chunks=3, horizons=(20,), planner_steps=6,
                    planner_repeats=1, planner_warmup_steps=2, tracker_steps=10,
                    tracker_repeats=1, loop_tests=(QUICK_LOOP[0],), loop_overrides=QUICK_LOOP[1],
                    loop_planners=("pfr",), loop_repeats=1, jit=False)
        base.update(kw)
        return cls(**base)


# ---- environment ------------------------------------------------------------------------------
def _openblas_libs() -> list[tuple[str, ctypes.CDLL, str, str]]:
    """(path, handle, getter, setter) of every OpenBLAS loaded in this process (Linux)."""
    try:
        with open("/proc/self/maps") as f:
            paths = sorted({ln.split()[-1] for ln in f if "openblas" in ln.rsplit("/", 1)[-1]})
    except OSError:
        return []
    found = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for pre, suf in (("scipy_openblas_", "64_"), ("scipy_openblas_", ""), ("openblas_", "")):
            get, put = f"{pre}get_num_threads{suf}", f"{pre}set_num_threads{suf}"
            if hasattr(lib, get) and hasattr(lib, put):
                found.append((path, lib, get, put))
                break
    return found


def _corename(lib: ctypes.CDLL, getter: str) -> str:
    fn = getattr(lib, getter.replace("get_num_threads", "get_corename"), None)
    if fn is None:
        return ""
    fn.restype = ctypes.c_char_p
    return (fn() or b"").decode()


@contextmanager
def blas_threads(n: int | None):
    """Set every loaded OpenBLAS to ``n`` threads (None: leave them); yields their description."""
    import casadi as ca
    import scipy.optimize  # noqa: F401  (loads scipy's OpenBLAS)

    x = ca.SX.sym("x")  # loads the IPOPT plugin and the OpenBLAS its MUMPS calls
    ca.nlpsol("blas_probe", "ipopt", {"x": x, "f": x * x}, {"print_time": False,
                                                            "ipopt": {"print_level": 0, "sb": "yes"}})
    libs = _openblas_libs()
    info, saved = [], []
    for path, lib, get, put in libs:
        before = int(getattr(lib, get)())
        if n is not None:
            getattr(lib, put)(ctypes.c_int(n))
            saved.append((lib, put, before))
        info.append({"library": Path(path).name, "core": _corename(lib, get),
                     "threads_default": before, "threads_used": int(getattr(lib, get)())})
    try:
        yield info
    finally:
        for lib, put, before in saved:
            getattr(lib, put)(ctypes.c_int(before))


def machine_info(blas: list[dict]) -> dict:
    from importlib import metadata

    def version(dist):
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            return None

    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")),
                       cpu)
    except OSError:
        pass
    affinity = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    return {
        "platform": platform.platform(), "machine": platform.machine(), "cpu": cpu,
        "cpu_count": os.cpu_count(), "cpus_usable": affinity,
        "python": platform.python_version(), "implementation": platform.python_implementation(),
        "versions": {d: version(d) for d in ("pfr-mujoco", "numpy", "scipy", "mujoco", "casadi",
                                             "osqp", "rerun-sdk", "scikit-fuzzy")},
        "blas": blas,
        "env": {k: os.environ.get(k) for k in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE",
                                               "OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")},
        "load_average_start": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }


def find_scenarios(directory: str | None) -> Path:
    """The folder of the paper scenarios: ``directory``, else ./scenarios, else the source tree's."""
    cands = [Path(directory)] if directory else [Path.cwd() / "scenarios",
                                                 Path(__file__).resolve().parents[1] / "scenarios"]
    for c in cands:
        if (c / "paper_test2.toml").is_file():
            return c
    raise FileNotFoundError(f"paper scenarios (paper_test2.toml) not found in "
                            f"{', '.join(map(str, cands))}: pass --scenarios DIR")


# ---- the run ----------------------------------------------------------------------------------
def run_bench(cfg: BenchConfig, *, log=None) -> dict:
    """Run every section and return the results (JSON-ready after :func:`clean`)."""
    from . import bench_planner, bench_sections

    def say(msg):
        if log is not None:
            print(msg, file=log, flush=True)

    scen = find_scenarios(cfg.scenarios_dir)
    t_all = time.perf_counter()
    res: dict = {"schema": 1, "mode": cfg.mode,
                 "date_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(
                     timespec="seconds"),
                 "config": dataclasses.asdict(cfg)}
    with blas_threads(cfg.blas_threads) as blas:
        res["machine"] = machine_info(blas)
        say("bench: plant")
        res["plant"] = bench_sections.plant_section(cfg.plant_chunks)
        say("bench: planner")
        planner: dict = {}
        setups = bench_planner.SETUPS
        if cfg.jit and (shutil.which("cc") or shutil.which("gcc")):
            setups = (*setups, bench_planner.JIT_SETUP)
        for p in cfg.horizons:
            b = bench_planner.PlannerBench(p, setups=setups)
            planner[f"p{p}"] = b.run(steps=cfg.planner_steps, repeats=cfg.planner_repeats,
                                     warmup_steps=cfg.planner_warmup_steps)
            say(f"bench: planner p = {p} done")
        head = planner[f"p{cfg.horizons[0]}"]
        for name in setups:
            planner[name] = head[name]
        base = head["default"]["median_ms"]
        planner["horizon"] = head["horizon"]
        planner["speedup_vs_opti_default"] = head["opti_default"]["median_ms"] / base
        planner["speedup_vs_slsqp"] = head["slsqp"]["median_ms"] / base
        planner["speedup_vs_ipopt_tuned"] = head["ipopt_tuned"]["median_ms"] / base
        for p in cfg.horizons:
            h = planner[f"p{p}"]
            h["speedups_of_default"] = {n: h[n]["median_ms"] / h["default"]["median_ms"]
                                        for n in setups if n != "default"}
        res["planner"] = planner
        say("bench: tracker")
        res["tracker"] = bench_sections.tracker_section(cfg.tracker_steps, cfg.tracker_repeats)
        say("bench: closed loop")
        tests = {t: (str(scen / f"{t}.toml"), cfg.loop_overrides) for t in cfg.loop_tests}
        res["loop"] = bench_sections.loop_section(tests, cfg.loop_planners, cfg.loop_repeats)
    res["machine"]["load_average_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") \
        else None
    res["total_wall_s"] = time.perf_counter() - t_all
    res["targets"] = targets(res)
    res["headline"] = headline(res)
    return res


def targets(res: dict) -> list[dict]:
    """The issue's targets, each with the measured value, the goal and whether it is met."""
    pl, d = res["planner"], res["planner"]["default"]
    out = []

    def add(name, value, goal, op, *, extra_ok=True, note=""):
        ok = (value >= goal if op == ">=" else value <= goal) and extra_ok
        out.append({"target": name, "value": value, "goal": goal, "op": op, "met": bool(ok),
                    "value_over_goal": value / goal, "note": note})

    add("plant real-time factor at 1 ms (Fiala)", res["plant"]["real_time_factor_1ms"], 20.0, ">=")
    jit = pl.get("default_jit")
    add(f"planner default median ms (p = {pl['horizon']})", d["median_ms"], 2.0, "<=",
        note=f"compiled: {jit['median_ms']:.2f} ms" if jit else "")
    add(f"planner default p95 ms (p = {pl['horizon']})", d["p95_ms"], 4.0, "<=",
        note=f"compiled: {jit['p95_ms']:.2f} ms" if jit else "")
    for key, other, goal in (("speedup_vs_opti_default", "opti_default", 3.0),
                             ("speedup_vs_slsqp", "slsqp", 20.0)):
        o = pl[other]
        same_ok = d["success_rate"] >= o["success_rate"]
        dist_ok = d["min_distance_m"] >= o["min_distance_m"] - 1e-3
        add(f"planner default speed-up vs {other}", pl[key], goal, ">=",
            extra_ok=same_ok and dist_ok,
            note=(f"success {d['success_rate']:.3f} vs {o['success_rate']:.3f}, "
                  f"min distance {d['min_distance_m']:.3f} vs {o['min_distance_m']:.3f} m"))
    add("tracker median ms", res["tracker"]["median_ms"], 0.5, "<=")
    lp = res["loop"]
    add("closed loop real-time factor, recording off (slowest paper test, pfr)",
        lp.get("real_time_factor", math.nan), 10.0, ">=", note=lp.get("slowest_test", ""))
    return out


def headline(res: dict) -> dict:
    """The figures the issue names, as flat dotted keys."""
    from .bench_planner import SETUPS

    pl = res["planner"]
    h = {"plant.real_time_factor_1ms": res["plant"]["real_time_factor_1ms"],
         "plant.real_time_factor_0.5ms": res["plant"]["real_time_factor_0.5ms"]}
    for n in SETUPS:
        h[f"planner.{n}.median_ms"] = pl[n]["median_ms"]
        h[f"planner.{n}.p95_ms"] = pl[n]["p95_ms"]
    if "default_jit" in pl:
        h["planner.default_jit.median_ms"] = pl["default_jit"]["median_ms"]
        h["planner.default_jit.p95_ms"] = pl["default_jit"]["p95_ms"]
    for k in ("speedup_vs_opti_default", "speedup_vs_slsqp", "speedup_vs_ipopt_tuned"):
        h[f"planner.{k}"] = pl[k]
    h["tracker.median_ms"] = res["tracker"]["median_ms"]
    h["loop.real_time_factor"] = res["loop"].get("real_time_factor", math.nan)
    return h


def clean(obj):
    """JSON-safe copy: numpy scalars to Python, non-finite floats to None."""
    import numpy as np

    if isinstance(obj, dict):
        return {str(k): clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [clean(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


# ---- markdown ---------------------------------------------------------------------------------
def _f(x, fmt=".2f"):
    return "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) else \
        format(x, fmt)


def markdown(res: dict) -> str:
    """The results as markdown tables."""
    m, cfg = res["machine"], res["config"]
    L = [f"### pfr-mujoco bench ({res['mode']}, {res['date_utc']})", "",
         f"{m['cpu']}, {m['cpu_count']} cores ({m['cpus_usable']} usable), {m['platform']}, "
         f"Python {m['python']}; numpy {m['versions']['numpy']}, mujoco {m['versions']['mujoco']}"
         f", casadi {m['versions']['casadi']}, osqp {m['versions']['osqp']}; BLAS threads "
         f"{cfg['blas_threads']}; load average {_f(m['load_average_start'][0])} at start, "
         f"{_f(m['load_average_end'][0])} at end. CPU time (process_time), one process.", "",
         "| target | measured | goal | met |", "|---|---|---|---|"]
    for t in res["targets"]:
        note = f" ({t['note']})" if t["note"] else ""
        L.append(f"| {t['target']}{note} | {_f(t['value'])} | {t['op']} {_f(t['goal'], 'g')} | "
                 f"{'yes' if t['met'] else '**no**'} |")
    pt = res["plant"]
    L += ["", f"Plant ({pt['tyre']} tyre, {pt['chunks']} chunks of {pt['chunk_sim_s']:g} s "
          "simulated per variant):", "",
          "| variant | us/step median | p95 | steps/s | real-time factor |", "|---|---|---|---|---|"]
    for k, v in pt.items():
        if isinstance(v, dict):
            L.append(f"| {k} | {_f(v['median_us_per_step'], '.1f')} | "
                     f"{_f(v['p95_us_per_step'], '.1f')} | {_f(v['steps_per_s'], '.0f')} | "
                     f"{_f(v['real_time_factor'], '.1f')} |")
    for hk in [k for k in res["planner"] if k.startswith("p") and k[1:].isdigit()]:
        h = res["planner"][hk]
        L += ["", f"Planner, p = {h['horizon']} (test-2 closed sequence, {h['steps']} steps x "
              f"{h['repeats']} repeats; solver CPU time per step):", "",
              "| setup | median ms | p95 ms | step median ms | success | iterations (median) | "
              "closed-loop cost | min distance m | min box clearance m | x default |",
              "|---|---|---|---|---|---|---|---|---|---|"]
        for n in h["setups"]:
            s = h[n]
            ratio = h["speedups_of_default"].get(n, 1.0)
            L.append(f"| {n} | {_f(s['median_ms'])} | {_f(s['p95_ms'])} | "
                     f"{_f(s['step_median_ms'])} | {_f(s['success_rate'], '.3f')} | "
                     f"{_f(s['iterations_median'], '.0f')} | {_f(s['closed_loop_cost'])} | "
                     f"{_f(s['min_distance_m'], '.3f')} | {_f(s['min_box_clearance_m'], '.3f')} | "
                     f"{_f(ratio, '.1f')} |")
    tr = res["tracker"]
    L += ["", f"Tracker ({tr['update']['n']} steps each):", "",
          "| variant | median ms | p95 ms | OSQP iterations (median) |", "|---|---|---|---|"]
    for n in ("update", "re_setup"):
        s = tr[n]
        L.append(f"| {n} | {_f(s['median_ms'], '.3f')} | {_f(s['p95_ms'], '.3f')} | "
                 f"{_f(s['iterations_median'], '.0f')} |")
    lp = res["loop"]
    L += ["", f"Closed loop ({lp['repeats']} runs each; real-time factor = simulated / CPU time):",
          "", "| test / planner | sim s | RTF rec off | RTF rec on | planner median ms (in loop) | "
          "tracker median ms (in loop) | verdict |", "|---|---|---|---|---|---|---|"]
    for k, r in lp["runs"].items():
        if "no_record" not in r:
            continue
        L.append(f"| {k} | {_f(r['sim_s'], '.1f')} | {_f(r['no_record']['real_time_factor'])} | "
                 f"{_f(r['record']['real_time_factor'])} | {_f(r['in_loop_planner_median_ms'])} | "
                 f"{_f(r['in_loop_tracker_median_ms'], '.3f')} | {r['no_record']['status']} |")
    if lp["unavailable_planners"]:
        L.append(f"\nPlanners not available: {', '.join(lp['unavailable_planners'])}.")
    builds = [f"plant {_f(pt['plant_1ms']['build_s'])} s"]
    h0 = res["planner"][f"p{res['planner']['horizon']}"]
    builds += [f"{n} {_f(h0[n]['build_wall_s'])} s" for n in h0["setups"]]
    builds.append(f"reference NLP {_f(h0['reference_nlp_build_s'])} s")
    L += ["", f"Excluded: build, wall time ({', '.join(builds)}; p = {h0['horizon']}), planner "
          f"warm-up {_f(h0['warmup_s'])} s. Total wall time {_f(res['total_wall_s'], '.0f')} s.",
          ""]
    return "\n".join(L)


# ---- command line -----------------------------------------------------------------------------
def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quick", action="store_true",
                   help="tiny repetitions, p = 20 only, one short loop (well under a minute)")
    p.add_argument("--json", default=None, metavar="OUT", help="write every figure as JSON here")
    p.add_argument("--md", default=None, metavar="OUT", help="write the markdown tables here")
    p.add_argument("--scenarios", default=None, metavar="DIR",
                   help="folder of paper_test{1,2,3}.toml (default ./scenarios or the source tree)")
    p.add_argument("--no-jit", action="store_true",
                   help="skip the default_jit planner setup (its first build compiles ~10 s)")
    p.add_argument("--blas-threads", type=int, default=1, metavar="N",
                   help="OpenBLAS threads during the run (default 1; 0 leaves them as they are)")


def _cmd_bench(args: argparse.Namespace) -> int:
    from .sim.runner import write_json_atomic

    kw = dict(scenarios_dir=args.scenarios, blas_threads=args.blas_threads or None)
    if args.no_jit:
        kw["jit"] = False
    cfg = BenchConfig.quick(**kw) if args.quick else BenchConfig.full(**kw)
    res = run_bench(cfg, log=sys.stderr)
    md = markdown(res)
    if args.json:
        write_json_atomic(Path(args.json), clean(res))
    if args.md:
        Path(args.md).write_text(md + "\n")
    print(md)
    return 0


def register(subparsers) -> None:
    """Add ``bench`` to the ``pfr-mujoco`` sub-commands."""
    p = subparsers.add_parser("bench", help="measure plant, planner, tracker and loop speed")
    _add_arguments(p)
    p.set_defaults(func=_cmd_bench)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="pfr-mujoco bench", description=__doc__.splitlines()[0])
    _add_arguments(parser)
    return _cmd_bench(parser.parse_args(argv))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
