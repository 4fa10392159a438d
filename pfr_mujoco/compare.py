"""``pfr-mujoco compare``: every (scenario, planner) pair, the paper's figures, and which claims
of method.md section 9 reproduce.

Each pair runs through :func:`~pfr_mujoco.sim.runner.run_scenario` in its own process (at most
``os.cpu_count()`` workers), writing ``DIR/<scenario>/<planner>/verdict.json`` and ``run.rrd``. The
parent then writes ``DIR/report.json`` (every verdict, plus the field metrics compare derives from
the trace, and the ``claims``), the PNG figures ``DIR/<scenario>/{distance,tracks,fields,phase}.png``
and ``DIR/report.md``. The claims are computed by the pure function :func:`evaluate_claims` from
the verdicts alone; nothing in them is written by hand.

Exit codes: 0 when every pair produced a verdict (whatever its status: a collision is a result of
the comparison), 2 invalid input (a scenario or planner name), 3 a worker crashed, 4 I/O error,
130 interrupted.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from .checks import FAULTS

DEFAULT_PLANNERS = ("pfr", "pf_mp", "mb_mp")
LABELS = {"pfr": "PFR-BPPS", "pf_mp": "PF-MP", "mb_mp": "MB-MP"}
PAPER_TESTS = {"paper_test1": 1, "paper_test2": 2, "paper_test3": 3}
"""Scenario names (file stems) of the paper's three tests."""
SAFE_DISTANCE = 2.0
"""The paper's "keeps more than 2 m": min centre distance > this and no collision [m]."""
NEAR_BOUNDARY_RHO = 0.8
"""[ours] "nears the envelope boundary": max rho at least this [-]."""
JUMP_WINDOW = 0.5
"""[ours] "U_v jumps at detection": its peak comes within this time of the detection [s]."""
SAMPLE_SERIES = ("t", "x", "y", "obs_x", "obs_y", "distance", "vx", "vy", "yaw_rate", "rho",
                 "collided")
PLANNER_SERIES = ("t", "u_v", "u_s")
FIGURES = ("distance", "tracks", "fields", "phase")
EXIT_OK, EXIT_INVALID, EXIT_CRASH, EXIT_IO, EXIT_INTERRUPTED = 0, 2, 3, 4, 130


# ---- run metrics (from a trace) ------------------------------------------------------------
def _num(x) -> float | None:
    return None if x is None or not math.isfinite(float(x)) else float(x)


def run_metrics(samples: Mapping, planner: Mapping, detection_time: float | None, *,
                rho_limit: float = 1.0) -> dict:
    """What the claims need beyond the verdict: field timing and the pre-contact envelope.

    A contact with the (kinematic, unyielding) obstacle kicks the car: rho and U_s after it
    describe the impact, not the manoeuvre. So the envelope and field peaks are also given over
    the run up to the first contact (the whole run when there is none).

    Args:
        samples: trace sample columns (``t``, ``rho``, ``collided``).
        planner: trace planner columns (``t``, ``u_v``, ``u_s``).
        detection_time: time of the detection [s], or None.
        rho_limit: envelope limit [-].

    Returns:
        ``first_contact_s``; ``max_rho_before_contact``, ``time_outside_before_contact_s``,
        ``peak_u_v_before_contact``, ``peak_u_s_before_contact``; ``u_v_peak_after_detection_s``,
        ``u_s_peak_after_detection_s`` (time from the detection to each field's peak before the
        contact) and ``u_v_time_above_half_peak_s``, ``u_s_time_above_half_peak_s`` (time each
        stays above half that peak) [s, -]; None where undefined.
    """
    from .checks import envelope_metrics

    st, rho = np.asarray(samples["t"], float), np.asarray(samples["rho"], float)
    hit = np.asarray(samples["collided"], float) > 0
    contact = float(st[np.argmax(hit)]) if hit.any() else None
    before = st < contact if contact is not None else np.ones(st.size, bool)
    env = envelope_metrics(st[before], rho[before], rho_limit=rho_limit)
    out = {"first_contact_s": contact, "max_rho_before_contact": env["max_rho"],
           "time_outside_before_contact_s": env["time_outside_s"]}
    pt = np.asarray(planner["t"], float)
    p_before = pt < contact if contact is not None else np.ones(pt.size, bool)
    after = p_before & (pt >= detection_time - 1e-9) if detection_time is not None else None
    dt = float(np.median(np.diff(pt))) if pt.size > 1 else 0.0
    for name in ("u_v", "u_s"):
        u = np.asarray(planner[name], float)
        ok = np.isfinite(u) & p_before
        out[f"peak_{name}_before_contact"] = float(np.max(u[ok])) if ok.any() else None
        out[f"{name}_peak_after_detection_s"] = out[f"{name}_time_above_half_peak_s"] = None
        if after is None or not (after & np.isfinite(u)).any():
            continue
        ua, ta = u[after & np.isfinite(u)], pt[after & np.isfinite(u)]
        k = int(np.argmax(ua))
        if ua[k] > 0:
            out[f"{name}_peak_after_detection_s"] = float(ta[k] - detection_time)
            out[f"{name}_time_above_half_peak_s"] = float(dt * np.sum(ua >= 0.5 * ua[k]))
    return out


# ---- claims (method.md section 9) -----------------------------------------------------------
def _usable(v) -> bool:
    return isinstance(v, Mapping) and v.get("status") not in (None, "INVALID_SCENARIO",
                                                              "INTERRUPTED", "IO_ERROR")


def _metric(v, key: str):
    """A run number: ``compare_metrics`` first, the verdict's own (no-contact) value otherwise."""
    m = v.get("compare_metrics") or {}
    if key in m:
        return m[key]
    fallback = {"max_rho_before_contact": (v.get("envelope") or {}).get("max_rho"),
                "time_outside_before_contact_s": (v.get("envelope") or {}).get("time_outside_s"),
                "peak_u_v_before_contact": v.get("peak_u_v"),
                "peak_u_s_before_contact": v.get("peak_u_s")}
    return fallback.get(key, v.get(key))


def _keeps(v) -> bool:
    """More than 2 m, no collision, and a complete run (a fault ends the run before the end)."""
    d = v.get("min_distance_m")
    return (d is not None and d > SAFE_DISTANCE and not v.get("collided", False)
            and v.get("status") not in FAULTS)


def _lt(a, b) -> bool:
    return a is not None and b is not None and a < b


KEEP = ("min_distance_m", "collided")
ENV = ("max_rho_before_contact", "time_outside_before_contact_s", "first_contact_s")


def evaluate_claims(verdicts: Mapping[str, Mapping[str, dict | None]]) -> list[dict]:
    """Each claim of method.md section 9, atomic, decided from the verdicts alone.

    Args:
        verdicts: ``{scenario: {planner: verdict}}``; scenarios named ``paper_test1/2/3`` are the
            paper's tests 1/2/3, planners ``pfr``, ``pf_mp``, ``mb_mp``. A verdict may carry
            ``compare_metrics`` (:func:`run_metrics`); without them the verdict's own envelope
            and field peaks are used. Missing or unusable runs (None, invalid, interrupted) make
            the claims that need them undetermined.

    Returns:
        One dict per claim: ``id``, ``test``, ``claim``, ``criterion``, ``reproduced`` (True,
        False, or None when a needed run is missing) and ``measured`` (``{"testN.planner":
        {status and the numbers the criterion reads}}``).

    Envelope and field claims read the values before the first contact (identical to the
    verdict's when there is no contact): after it they describe the impact.
    """
    by_test = {n: verdicts.get(name, {}) or {} for name, n in PAPER_TESTS.items()}
    claims = []

    def claim(cid, text, criterion, need, keys, decide):
        runs = {f"test{n}.{pl}": by_test[n].get(pl) for n, pl in need}
        measured = {k: {"status": v.get("status"), **{key: _metric(v, key) for key in keys}}
                    for k, v in runs.items() if _usable(v)}
        ok = None
        if len(measured) == len(runs):
            ok = bool(decide(*(runs[f"test{n}.{pl}"] for n, pl in need)))
        claims.append({"id": cid, "test": int(cid[4]), "claim": text, "criterion": criterion,
                       "reproduced": ok, "measured": measured})

    def onset(v):
        x = v.get("avoidance_onset_s")
        return math.inf if x is None else x

    def rho(v):
        return _metric(v, "max_rho_before_contact")

    def outside(v):
        return _metric(v, "time_outside_before_contact_s")

    all3 = ("pfr", "pf_mp", "mb_mp")
    keep_c = "min_distance_m > 2, not collided, run complete (no fault)"
    claim("test1.all_keep_2m", "test1: every planner keeps more than 2 m", keep_c,
          [(1, pl) for pl in all3], KEEP, lambda *vs: all(_keeps(v) for v in vs))
    claim("test1.pfr_avoids_earlier_than_pf_mp", "test1: PFR-BPPS starts avoiding earlier than PF-MP",
          "avoidance_onset_s(pfr) < avoidance_onset_s(pf_mp) (no onset = never)",
          [(1, "pfr"), (1, "pf_mp")], ("avoidance_onset_s",), lambda a, b: onset(a) < onset(b))
    t_keys = ("u_v_peak_after_detection_s", "u_s_peak_after_detection_s")
    claim("test1.pfr_u_v_jumps_at_detection", "test1: U_v (PFR-BPPS) jumps at detection",
          f"U_v peaks within {JUMP_WINDOW} s of the detection (window ours)", [(1, "pfr")],
          t_keys[:1], lambda a: _lt(_metric(a, t_keys[0]), JUMP_WINDOW + 1e-9))
    claim("test1.pfr_u_s_rises_after_u_v", "test1: U_s (PFR-BPPS) rises after U_v",
          "U_s peaks later after the detection than U_v", [(1, "pfr")], t_keys,
          lambda a: _lt(_metric(a, t_keys[0]), _metric(a, t_keys[1])))
    h_keys = ("u_v_time_above_half_peak_s", "u_s_time_above_half_peak_s")
    claim("test1.pfr_u_s_lasts_longer", "test1: U_v (PFR-BPPS) falls quickly while U_s lasts longer",
          "time above half its own peak after the detection: U_s > U_v", [(1, "pfr")], h_keys,
          lambda a: _lt(_metric(a, h_keys[0]), _metric(a, h_keys[1])))
    claim("test1.all_inside_envelope", "test1: every planner stays inside the envelope",
          "max_rho <= 1", [(1, pl) for pl in all3], ENV[:1],
          lambda *vs: all(rho(v) is not None and rho(v) <= 1.0 for v in vs))

    for pl in ("pfr", "mb_mp"):
        claim(f"test2.{pl}_keeps_2m", f"test2: {LABELS[pl]} keeps more than 2 m", keep_c,
              [(2, pl)], KEEP, _keeps)
    claim("test2.pf_mp_not_keep_2m", "test2: PF-MP does not keep more than 2 m",
          f"not ({keep_c})", [(2, "pf_mp")], KEEP, lambda v: not _keeps(v))
    claim("test2.pfr_inside_envelope", "test2: PFR-BPPS stays inside the envelope",
          "max_rho <= 1", [(2, "pfr")], ENV, lambda v: rho(v) is not None and rho(v) <= 1.0)
    claim("test2.pfr_nears_boundary", "test2: PFR-BPPS nears the envelope boundary",
          f"max_rho >= {NEAR_BOUNDARY_RHO} (threshold ours)", [(2, "pfr")], ENV[:1],
          lambda v: rho(v) is not None and rho(v) >= NEAR_BOUNDARY_RHO)
    for pl in ("pf_mp", "mb_mp"):
        claim(f"test2.{pl}_leaves_envelope", f"test2: {LABELS[pl]} leaves the envelope",
              "max_rho > 1", [(2, pl)], ENV, lambda v: rho(v) is not None and rho(v) > 1.0)
    claim("test2.pfr_peak_u_s_above_test1", "test2: peak U_s (PFR-BPPS) higher than in test 1",
          "peak_u_s(test2) > peak_u_s(test1)", [(2, "pfr"), (1, "pfr")],
          ("peak_u_s_before_contact",),
          lambda a, b: _lt(_metric(b, "peak_u_s_before_contact"),
                           _metric(a, "peak_u_s_before_contact")))

    claim("test3.pf_mp_collides", "test3: PF-MP collides", "collided", [(3, "pf_mp")], KEEP,
          lambda v: bool(v.get("collided")))
    for pl in ("pfr", "mb_mp"):
        claim(f"test3.{pl}_keeps_2m", f"test3: {LABELS[pl]} keeps more than 2 m", keep_c,
              [(3, pl)], KEEP, _keeps)
    claim("test3.all_leave_envelope", "test3: every planner leaves the envelope",
          "max_rho > 1 for every planner", [(3, pl) for pl in all3], ENV,
          lambda *vs: all(rho(v) is not None and rho(v) > 1.0 for v in vs))
    claim("test3.pfr_least_max_rho", "test3: PFR-BPPS leaves the envelope least (max rho)",
          "max_rho(pfr) < max_rho of PF-MP and MB-MP", [(3, pl) for pl in all3], ENV,
          lambda a, b, c: all(_lt(rho(a), rho(x)) for x in (b, c)))
    claim("test3.pfr_least_time_outside", "test3: PFR-BPPS leaves the envelope least (time outside)",
          "time outside(pfr) < that of PF-MP and MB-MP", [(3, pl) for pl in all3], ENV,
          lambda a, b, c: all(_lt(outside(a), outside(x)) for x in (b, c)))
    claim("test3.pfr_u_s_exceeds_u_v", "test3: U_s exceeds U_v (PFR-BPPS, peaks)",
          "peak_u_s > peak_u_v", [(3, "pfr")],
          ("peak_u_v_before_contact", "peak_u_s_before_contact"),
          lambda v: _lt(_metric(v, "peak_u_v_before_contact"), _metric(v, "peak_u_s_before_contact")))
    return claims


# ---- running the pairs ----------------------------------------------------------------------
def _run_pair(path: str, planner: str, out: str, overrides: tuple[str, ...]) -> dict:
    """Worker: one run; returns its verdict, the field metrics and the small series to plot."""
    from .sim.runner import run_scenario

    t0 = time.perf_counter()
    try:
        res = run_scenario(path, planner=planner, out=Path(out), overrides=overrides,
                           record=True, progress=False)
    except Exception as exc:  # noqa: BLE001 - a crashed pair is reported, the others go on
        return {"verdict": None, "error": f"{type(exc).__name__}: {exc}",
                "io_error": isinstance(exc, OSError), "elapsed_s": time.perf_counter() - t0}
    verdict, series = dict(res.verdict), None
    if res.trace is not None:
        tr = res.trace.freeze()
        series = {"samples": {k: np.asarray(tr.samples[k]) for k in SAMPLE_SERIES},
                  "planner": {k: np.asarray(tr.planner[k]) for k in PLANNER_SERIES},
                  "detection_time_s": verdict.get("detection_time_s")}
        rho_limit = (verdict.get("scenario_params") or {}).get("checks", {}).get("rho_limit", 1.0)
        verdict["compare_metrics"] = run_metrics(tr.samples, tr.planner,
                                                 verdict.get("detection_time_s"),
                                                 rho_limit=rho_limit)
    return {"verdict": verdict, "series": series, "error": None,
            "elapsed_s": time.perf_counter() - t0}


def _progress(done: int, total: int, text: str) -> None:
    width = 24
    fill = int(round(width * done / total))
    print(f"compare [{'#' * fill}{'.' * (width - fill)}] {done}/{total} {text}", file=sys.stderr,
          flush=True)


def run_compare(scenarios: Sequence[str | Path], *, planners: Sequence[str] = DEFAULT_PLANNERS,
                out: str | Path, jobs: int | None = None, overrides: Sequence[str] = (),
                progress: bool = True) -> tuple[dict, int]:
    """Run every (scenario, planner) pair and write the report; see the module docstring.

    Args:
        scenarios: scenario files (distinct file stems: they name the output directories).
        planners: planner names (see :data:`~pfr_mujoco.planning.pfr.PLANNERS`).
        out: output directory.
        jobs: worker processes (default and upper bound ``os.cpu_count()``, at most one per pair).
        overrides: scenario overrides applied to every scenario (``KEY=VALUE``).
        progress: print a progress bar line per finished pair on stderr.

    Returns:
        (the report dict as written to ``report.json``, the exit code).
    """
    from .planning.pfr import PLANNERS
    from .sim.runner import prepare_out_dir, write_json_atomic

    paths = [Path(s) for s in scenarios]
    stems = [p.stem for p in paths]
    if len(set(stems)) != len(stems):
        raise ValueError(f"scenario file names must be distinct, got {stems}")
    bad = [p for p in planners if p not in PLANNERS]
    if bad or not planners:
        raise ValueError(f"planners must be among {', '.join(PLANNERS)}, got {list(planners)}")
    out = prepare_out_dir(Path(out))
    pairs = [(p, pl) for p in paths for pl in planners]
    n_cpu = os.cpu_count() or 1
    workers = max(1, min(jobs or n_cpu, n_cpu, len(pairs)))
    results: dict[str, dict[str, dict]] = {s: {} for s in stems}
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
        futures = {pool.submit(_run_pair, str(p), pl, str(out / p.stem / pl), tuple(overrides)):
                   (p.stem, pl) for p, pl in pairs}
        try:
            for k, fut in enumerate(as_completed(futures), start=1):
                stem, pl = futures[fut]
                r = results[stem][pl] = fut.result()
                status = r["verdict"]["status"] if r["verdict"] else f"ERROR {r['error']}"
                if progress:
                    _progress(k, len(pairs), f"{stem} [{pl}]: {status} ({r['elapsed_s']:.1f} s)")
        except KeyboardInterrupt:
            pool.shutdown(wait=False, cancel_futures=True)
            raise
    verdicts = {s: {pl: results[s][pl]["verdict"] for pl in planners} for s in stems}
    errors = [{"scenario": s, "planner": pl, "error": r["error"]}
              for s in stems for pl, r in results[s].items() if r["error"]]
    claims = evaluate_claims(verdicts)
    figures = {}
    for p in paths:
        series = {pl: results[p.stem][pl].get("series") for pl in planners}
        figures[p.stem] = write_figures(out / p.stem, p, series, overrides=overrides)
    report = {
        "schema": 1, "generated_by": "pfr-mujoco compare", "scenarios": stems,
        "scenario_files": [str(p) for p in paths], "planners": list(planners),
        "overrides": list(overrides), "workers": workers,
        "wall_time_s": time.perf_counter() - t0, "verdicts": verdicts, "errors": errors,
        "claims": claims,
        "claims_summary": {"reproduced": sum(c["reproduced"] is True for c in claims),
                           "not_reproduced": sum(c["reproduced"] is False for c in claims),
                           "undetermined": sum(c["reproduced"] is None for c in claims)},
        "figures": figures,
    }
    write_json_atomic(out / "report.json", report)
    (out / "report.md").write_text(report_markdown(report))
    statuses = [v["status"] for d in verdicts.values() for v in d.values() if v]
    if any(e.get("error") for e in errors):
        code = EXIT_IO if any(results[e["scenario"]][e["planner"]].get("io_error")
                              for e in errors) else EXIT_CRASH
    elif "INVALID_SCENARIO" in statuses:
        code = EXIT_INVALID
    else:
        code = EXIT_OK
    return report, code


# ---- figures --------------------------------------------------------------------------------
def write_figures(out: Path, scenario_path: Path, series: Mapping[str, dict | None], *,
                  overrides: Sequence[str] = ()) -> dict[str, str]:
    """The paper's figures of one scenario for all planners; returns {name: path relative to
    the report}. Runs without a trace (invalid, crashed) are left out."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .config import load_scenario
    from .envelope import Envelope

    runs = {pl: _until_contact(s) for pl, s in series.items()
             if s is not None and len(s["samples"]["t"])}
    if not runs:
        return {}
    sc = load_scenario(scenario_path, tuple(overrides))
    out.mkdir(parents=True, exist_ok=True)
    colors = dict(zip(DEFAULT_PLANNERS, ("tab:red", "tab:blue", "tab:green"), strict=True))
    t_det = next((s["detection_time_s"] for s in runs.values()
                  if s.get("detection_time_s") is not None), None)
    files = {}

    def save(fig, name):
        fig.tight_layout()
        fig.savefig(out / f"{name}.png", dpi=110)
        plt.close(fig)
        files[name] = f"{out.name}/{name}.png"

    def mark_detection(ax):
        if t_det is not None:
            ax.axvline(t_det, color="0.5", ls=":", lw=1, label="detection")

    fig, ax = plt.subplots(figsize=(7, 3.6))
    for pl, s in runs.items():
        ax.plot(s["samples"]["t"], s["samples"]["distance"], color=colors.get(pl), label=LABELS.get(pl, pl))
    ax.axhline(sc.checks.safe_distance, color="k", ls="--", lw=1, label="safe distance")
    mark_detection(ax)
    for pl, s in runs.items():
        if s["contact"] is not None:
            ax.plot(s["samples"]["t"][-1], s["samples"]["distance"][-1], "x", color=colors.get(pl),
                    ms=9, mew=2, label=f"{LABELS.get(pl, pl)} contact")
    for pl, s in runs.items():
        if s["contact"] is not None:
            ax.plot(s["samples"]["t"][-1], s["samples"]["distance"][-1], "x", color=colors.get(pl),
                    ms=9, mew=2, label=f"{LABELS.get(pl, pl)} contact")
    ax.set(xlabel="t [s]", ylabel="centre distance to the obstacle [m]", title=f"{sc.name}: distance",
           ylim=(0, 40))
    ax.legend(fontsize=8)
    save(fig, "distance")

    fig, ax = plt.subplots(figsize=(10, 3.6))
    ref = next(iter(runs.values()))["samples"]
    t_from = t_det if t_det is not None else float(ref["t"][0])
    marks = np.arange(math.ceil(t_from), float(ref["t"][-1]) + 1e-9, 1.0)
    for j, (pl, s) in enumerate(runs.items()):
        sm = s["samples"]
        sel = sm["t"] >= t_from - 1.0
        ax.plot(sm["x"][sel], sm["y"][sel], color=colors.get(pl), label=LABELS.get(pl, pl))
        for tm in marks:
            if tm <= sm["t"][-1]:
                i = int(np.argmin(np.abs(sm["t"] - tm)))
                ax.plot(sm["x"][i], sm["y"][i], "o", color=colors.get(pl), ms=4)
                if j == 0:  # one label per time keeps the plot readable
                    ax.annotate(f"{tm:.0f}", (sm["x"][i], sm["y"][i]), textcoords="offset points",
                                xytext=(0, 6), ha="center", fontsize=7, color=colors.get(pl))
    sm = ref
    sel = (sm["t"] >= t_from - 1.0) & np.isfinite(sm["obs_x"])
    ax.plot(sm["obs_x"][sel], sm["obs_y"][sel], color="k", lw=2, alpha=0.5, label="obstacle")
    for tm in marks:
        i = int(np.argmin(np.abs(sm["t"] - tm)))
        if np.isfinite(sm["obs_x"][i]):
            ax.plot(sm["obs_x"][i], sm["obs_y"][i], "ks", ms=4)
            ax.annotate(f"{tm:.0f} s", (sm["obs_x"][i], sm["obs_y"][i]), textcoords="offset points",
                        xytext=(0, -12), ha="center", fontsize=7)
    road = sc.road
    for k in range(road.n_lanes + 1):
        y = road.y_right + k * road.lane_width
        ax.axhline(y, color="0.3", lw=1 if k in (0, road.n_lanes) else 0.6,
                   ls="-" if k in (0, road.n_lanes) else "--")
    for pl, s in runs.items():
        if s["contact"] is not None:
            ax.plot(s["samples"]["x"][-1], s["samples"]["y"][-1], "x", color=colors.get(pl), ms=9,
                    mew=2)
    ys = np.concatenate([s["samples"]["y"] for s in runs.values()])
    ax.set_ylim(max(np.nanmin(ys), road.y_right - 5.0) - 0.5,
                min(np.nanmax(ys), road.y_left + 5.0) + 0.5)
    ax.set(xlabel="X [m]", ylabel="Y [m]", title=f"{sc.name}: tracks (marks every 1 s at the same "
           "times on AV and obstacle, labelled in s)")
    ax.legend(fontsize=8, loc="upper left")
    save(fig, "tracks")

    fig, axs = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    for pl, s in runs.items():
        pt = s["planner"]
        axs[0].plot(pt["t"], pt["u_v"], color=colors.get(pl), label=LABELS.get(pl, pl))
        axs[1].plot(pt["t"], pt["u_s"], color=colors.get(pl), label=LABELS.get(pl, pl))
    for ax, name in zip(axs, ("U_v", "U_s"), strict=True):
        mark_detection(ax)
        ax.set_ylabel(f"{name} [-]")
        ax.legend(fontsize=8)
    axs[1].set_yscale("symlog", linthresh=0.1)  # U_s spans 0.01 (a lane change) to 1e3 (a slide)
    axs[1].set_ylim(bottom=0.0)
    axs[1].set_xlabel("t [s]")
    axs[0].set_title(f"{sc.name}: U_v, U_s at the current state (PF-MP, MB-MP: diagnostic)",
                     fontsize=10)
    save(fig, "fields")

    fig, ax = plt.subplots(figsize=(6, 5))
    env = Envelope.from_vehicle(sc.vehicle, mu=sc.mu)
    poly = env.polygon(sc.ego.speed)
    ax.plot(poly[:, 0], poly[:, 1], "k-", lw=1.5, label=f"envelope at v_x = {sc.ego.speed:g} m/s")
    data = np.array([[np.nanmax(np.abs(s["samples"]["yaw_rate"])), np.nanmax(np.abs(s["samples"]["vy"]))]
                     for s in runs.values()]).max(axis=0)
    box = np.max(np.abs(poly), axis=0)
    lim = np.clip(1.1 * data, 1.3 * box, 3.0 * box)  # a spin would flatten the envelope otherwise
    for pl, s in runs.items():
        sm = s["samples"]
        ax.plot(sm["yaw_rate"], sm["vy"], color=colors.get(pl), lw=1, label=LABELS.get(pl, pl))
    ax.set(xlabel="yaw rate r [rad/s]", ylabel="lateral speed v_y [m/s]",
           title=f"{sc.name}: (r, v_y) phase plane", xlim=(-lim[0], lim[0]), ylim=(-lim[1], lim[1]))
    ax.legend(fontsize=8)
    save(fig, "phase")
    return files


def _until_contact(series: dict) -> dict:
    """The series up to the first contact (x marks it in the tracks): after it the kinematic
    obstacle flings the car, and its path would dwarf the manoeuvre."""
    sm, pt = series["samples"], series["planner"]
    hit = np.asarray(sm["collided"]) > 0
    if not hit.any():
        return {**series, "contact": None}
    k = int(np.argmax(hit))
    t_c = float(sm["t"][k])
    return {**series, "contact": t_c,
            "samples": {c: np.asarray(v)[:k + 1] for c, v in sm.items()},
            "planner": {c: np.asarray(v)[np.asarray(pt["t"]) <= t_c] for c, v in pt.items()}}


# ---- report.md ------------------------------------------------------------------------------
def _fmt(x, fmt=".2f") -> str:
    return "n/a" if x is None else format(x, fmt)


def report_markdown(report: dict) -> str:
    """The human report: the comparison table, the claims and the figures."""
    lines = ["# Comparison: PFR-BPPS, PF-MP, MB-MP", ""]
    if report["overrides"]:
        lines += [f"Overrides applied to every scenario: `{' '.join(report['overrides'])}`.", ""]
    lines += ["| scenario | planner | status | min distance [m] | min clearance [m] | max rho | "
              "time outside [s] | avoidance onset [s] | peak U_v | peak U_s | planner median [ms] |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in report["scenarios"]:
        for pl in report["planners"]:
            v = report["verdicts"][s][pl]
            if not v:
                lines.append(f"| {s} | {LABELS.get(pl, pl)} | crashed | | | | | | | | |")
                continue
            env = v.get("envelope") or {}
            lines.append(
                f"| {s} | {LABELS.get(pl, pl)} | {v['status']} | {_fmt(v.get('min_distance_m'))} | "
                f"{_fmt(v.get('min_clearance_m'))} | {_fmt(env.get('max_rho'), '.3g')} | "
                f"{_fmt(env.get('time_outside_s'))} | {_fmt(v.get('avoidance_onset_s'))} | "
                f"{_fmt(v.get('peak_u_v'), '.3g')} | {_fmt(v.get('peak_u_s'), '.3g')} | "
                f"{_fmt((v.get('planner_ms') or {}).get('median'))} |")
    contact = [(s, pl, v) for s in report["scenarios"] for pl in report["planners"]
               if (v := report["verdicts"][s][pl]) and (v.get("compare_metrics") or {}).get(
                   "first_contact_s") is not None]
    if contact:
        lines += ["", "After a contact the kinematic obstacle kicks the car, so max rho and peak U_s "
                  "above include the impact. The claims read the values before the first contact:", "",
                  "| scenario | planner | first contact [s] | max rho before | time outside before [s] "
                  "| peak U_v before | peak U_s before |", "|---|---|---|---|---|---|---|"]
        for s, pl, v in contact:
            m = v["compare_metrics"]
            lines.append(f"| {s} | {LABELS.get(pl, pl)} | {_fmt(m['first_contact_s'])} | "
                         f"{_fmt(m['max_rho_before_contact'], '.3g')} | "
                         f"{_fmt(m['time_outside_before_contact_s'])} | "
                         f"{_fmt(m['peak_u_v_before_contact'], '.3g')} | "
                         f"{_fmt(m['peak_u_s_before_contact'], '.3g')} |")
    summ = report["claims_summary"]
    lines += ["", f"## Claims of the paper (method.md section 9): {summ['reproduced']} reproduced, "
              f"{summ['not_reproduced']} not reproduced, {summ['undetermined']} undetermined", "",
              "Computed from the verdicts by `pfr_mujoco.compare.evaluate_claims`; see "
              "`report.json` for every number.", ""]
    mark = {True: "yes", False: "**no**", None: "n/a (runs missing)"}
    for c in report["claims"]:
        nums = "; ".join(f"{k}: " + ", ".join(f"{n} {_fmt(x, '.3g') if isinstance(x, float) else x}"
                                              for n, x in m.items())
                         for k, m in c["measured"].items())
        lines.append(f"- {mark[c['reproduced']]}: {c['claim']} ({c['criterion']}). {nums}")
    if report["errors"]:
        lines += ["", "## Crashed runs", ""]
        lines += [f"- {e['scenario']} [{e['planner']}]: {e['error']}" for e in report["errors"]]
    lines += ["", "## Figures", ""]
    for s, files in report["figures"].items():
        lines += [f"### {s}", ""] + [f"![{s} {n}]({p})" for n, p in files.items()] + [""]
    return "\n".join(lines) + "\n"


# ---- command line ---------------------------------------------------------------------------
def _cmd_compare(args) -> int:
    from .sim.runner import OutputError

    planners = [p.strip() for p in args.planners.split(",") if p.strip()]
    if args.jobs is not None and args.jobs < 1:
        print(f"pfr-mujoco: invalid input: --jobs must be >= 1, got {args.jobs}", file=sys.stderr)
        return EXIT_INVALID
    try:
        report, code = run_compare(args.scenarios, planners=planners, out=args.out, jobs=args.jobs,
                                   overrides=tuple(args.set or ()))
    except ValueError as exc:
        print(f"pfr-mujoco: invalid input: {exc}", file=sys.stderr)
        return EXIT_INVALID
    except OutputError as exc:
        print(f"pfr-mujoco: I/O error: {exc}", file=sys.stderr)
        return EXIT_IO
    s = report["claims_summary"]
    print(f"claims: {s['reproduced']} reproduced, {s['not_reproduced']} not reproduced, "
          f"{s['undetermined']} undetermined")
    print(f"report: {Path(args.out) / 'report.md'}")
    return code


def register(subparsers) -> None:
    """Add the ``compare`` subcommand to the CLI's subparsers."""
    c = subparsers.add_parser("compare", help="run scenarios x planners and report the paper's claims")
    c.add_argument("scenarios", nargs="+", help="scenario TOML files")
    c.add_argument("--planners", default=",".join(DEFAULT_PLANNERS),
                   help="comma-separated planners (default pfr,pf_mp,mb_mp)")
    c.add_argument("--out", required=True, help="output directory")
    c.add_argument("--jobs", type=int, default=None,
                   help="worker processes (default and maximum: the CPU count)")
    c.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a key of every scenario (repeatable)")
    c.set_defaults(func=_cmd_compare)
