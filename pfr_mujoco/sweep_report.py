"""Sweep reports: ``results.csv`` (one row per variant) and PNG safe-operating maps.

Both are made from the variants' verdicts alone, in the spec's order, so they do not depend on
which backend ran the variants or in which order they finished. Wall-clock numbers (solve times,
run times) are left out on purpose: they differ from run to run; they stay in each verdict.json.

A map is drawn for every pair of swept axes that take at least two values: one column per
planner, the min centre distance (top) and max envelope index rho (bottom) per cell, each the worst
case over the other axes and the seeds; a letter marks the worst outcome in the cell.
"""

from __future__ import annotations

import csv
import io
import itertools
import math
import os
import tempfile
import textwrap
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from .sweep_spec import SweepSpec, Variant

__all__ = ["METRIC_COLUMNS", "csv_row", "write_results_csv", "write_maps", "MARKS", "atomic_write"]

METRIC_COLUMNS = ("status", "min_distance_m", "min_clearance_m", "collided", "max_rho",
                  "time_outside_s", "first_exit_s", "min_ttc_s", "max_abs_yaw_rate_radps",
                  "max_abs_sideslip_rad", "detection_time_s", "avoidance_onset_s", "peak_u_v",
                  "peak_u_s", "fallback_steps", "sim_time_s")
"""Verdict fields in results.csv, after the variant's columns (max_rho, time_outside_s and
first_exit_s are the verdict's envelope.*)."""

MARKS = {"CRASHED": "X", "TIMEOUT": "T", "SIM_DIVERGED": "F", "SOLVER_FAILED": "F",
         "IO_ERROR": "F", "COLLISION": "C", "UNSAFE_DISTANCE": "U", "ENVELOPE_VIOLATION": "E",
         "INVALID_SCENARIO": "I", "NOT_RUN": "-", "INTERRUPTED": "-", "PASS": ""}
"""Cell letter of each status; the first in this order present in a cell wins."""

LEGEND = ("C collision, U distance < R, E rho > limit, X crashed, T timeout, F sim/solver fault, "
          "I infeasible/invalid, - not run; hatched red: unsafe (C, U), hatched black: no verdict "
          "(X, T, F). Each cell is the worst case over the other axes and the seeds.")
_FRAMES = {"C": "red", "U": "red", "X": "black", "T": "black", "F": "black"}


def _cell(value: Any) -> str:
    """Deterministic CSV text: repr of floats (round-trips), true/false, empty for None."""
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ""
    return str(value)


def _message(v: Mapping[str, Any]) -> str:
    if v.get("errors"):
        return "; ".join(v["errors"])
    return " ".join(str(v.get("message", "")).split())


def csv_row(variant: Variant, verdict: Mapping[str, Any] | None) -> dict[str, str]:
    """One results.csv row (every value as text); ``verdict`` None means not run."""
    v = dict(verdict or {"status": "NOT_RUN"})
    env = v.get("envelope") or {}
    flat = {**v, **{k: env.get(k) for k in ("max_rho", "time_outside_s", "first_exit_s")}}
    row = {"key": variant.key, "planner": variant.planner, "seed": str(variant.seed)}
    row.update({k: _cell(val) for k, val in variant.axis_values})
    row["overrides"] = " ".join(s for s in variant.override_strings() if not s.startswith("seed="))
    row.update({k: _cell(flat.get(k)) for k in METRIC_COLUMNS})
    row["feasible"] = _cell(variant.feasible)
    row["message"] = _message(v)
    return row


def atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temp file in the same directory, fsync and rename."""
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o644)  # mkstemp makes 0600; these are results to share
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_results_csv(path: Path, spec: SweepSpec,
                      verdicts: Mapping[str, Mapping[str, Any]]) -> None:
    """Write results.csv atomically: one row per variant of ``spec``, in the spec's order."""
    columns = ["key", "planner", "seed", *spec.axes, "overrides", *METRIC_COLUMNS, "feasible",
               "message"]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n")
    w.writeheader()
    for variant in spec.variants:
        w.writerow(csv_row(variant, verdicts.get(variant.key)))
    atomic_write(Path(path), buf.getvalue().encode())


# ---- maps -----------------------------------------------------------------------------------

def _sortable(values: Sequence[Any]) -> list[Any]:
    try:
        return sorted(set(values))
    except TypeError:
        return list(dict.fromkeys(values))


def _worst_mark(statuses: Sequence[str]) -> str:
    for status in MARKS:
        if status in statuses:
            return MARKS[status]
    return "?"


def _grid(spec: SweepSpec, verdicts, planner: str, ax: str, ay: str, xs, ys):
    """Per cell: (min distance, max rho, mark)."""
    dist = [[math.nan] * len(xs) for _ in ys]
    rho = [[math.nan] * len(xs) for _ in ys]
    statuses: list[list[list[str]]] = [[[] for _ in xs] for _ in ys]
    for variant in spec.variants:
        if variant.planner != planner:
            continue
        vals = dict(variant.axis_values)
        i, j = ys.index(vals[ay]), xs.index(vals[ax])
        v = verdicts.get(variant.key) or {"status": "NOT_RUN"}
        statuses[i][j].append(v["status"])
        d = v.get("min_distance_m")
        r = (v.get("envelope") or {}).get("max_rho")
        if d is not None and math.isfinite(d):
            dist[i][j] = d if math.isnan(dist[i][j]) else min(dist[i][j], d)
        if r is not None and math.isfinite(r):
            rho[i][j] = r if math.isnan(rho[i][j]) else max(rho[i][j], r)
    marks = [[_worst_mark(s) if s else "" for s in row] for row in statuses]
    return dist, rho, marks


def _label(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def _panel(fig, axes, data, marks, xs, ys, ax_name, ay_name, *, title, norm, cmap, fmt):
    import numpy as np

    arr = np.ma.masked_invalid(np.asarray(data, dtype=float))
    im = axes.imshow(arr, origin="lower", cmap=cmap.with_extremes(bad="0.8"), norm=norm, aspect="auto")
    axes.set_xticks(range(len(xs)), [_label(x) for x in xs])
    axes.set_yticks(range(len(ys)), [_label(y) for y in ys])
    axes.set_xlabel(ax_name)
    axes.set_ylabel(ay_name)
    axes.set_title(title, fontsize=9)
    from matplotlib.patches import Rectangle

    small = len(xs) * len(ys) <= 144
    for i, j in itertools.product(range(len(ys)), range(len(xs))):
        if marks[i][j] in _FRAMES:
            axes.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, lw=2.5, clip_on=True,
                                     hatch="//", edgecolor=_FRAMES[marks[i][j]]))
        value = data[i][j]
        text = (format(value, fmt) if math.isfinite(value) else "") if small else ""
        if marks[i][j]:
            text = f"{text}\n{marks[i][j]}" if text else marks[i][j]
        if text:
            axes.text(j, i, text, ha="center", va="center", fontsize=8 if small else 6,
                      bbox={"facecolor": "white", "alpha": 0.6, "linewidth": 0, "pad": 1.0})
    fig.colorbar(im, ax=axes, fraction=0.06, pad=0.03)


def write_maps(out_dir: Path, spec: SweepSpec, verdicts: Mapping[str, Mapping[str, Any]]
               ) -> list[Path]:
    """One PNG per pair of swept axes with >= 2 values each; returns the files written."""
    from matplotlib import colormaps
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.colors import TwoSlopeNorm
    from matplotlib.figure import Figure

    values = {a: _sortable([dict(v.axis_values)[a] for v in spec.variants]) for a in spec.axes}
    swept = [a for a in spec.axes if len(values[a]) >= 2]
    out_dir = Path(out_dir)
    written = []
    if len(swept) < 2:
        return written
    out_dir.mkdir(parents=True, exist_ok=True)
    finite = [v.get("min_distance_m") for v in verdicts.values()]
    finite = [d for d in finite if isinstance(d, float) and math.isfinite(d)]
    r_safe = spec.safe_distance
    d_norm = TwoSlopeNorm(vmin=0.0, vcenter=r_safe, vmax=max([2 * r_safe, *finite]))
    rho_norm = TwoSlopeNorm(vmin=0.0, vcenter=spec.rho_limit, vmax=2 * spec.rho_limit)
    for ax_name, ay_name in itertools.combinations(swept, 2):
        xs, ys = values[ax_name], values[ay_name]
        n = len(spec.planners)
        width = 1.0 + 4.2 * n
        fig = Figure(figsize=(width, 8.0))  # fixed margins: a layout engine triples the cost
        FigureCanvasAgg(fig)
        grid = fig.subplots(2, n, squeeze=False)
        fig.subplots_adjust(left=0.8 / width, right=1 - 0.2 / width, top=0.93, bottom=0.15,
                            hspace=0.32, wspace=0.3)
        for c, planner in enumerate(spec.planners):
            dist, rho, marks = _grid(spec, verdicts, planner, ax_name, ay_name, xs, ys)
            _panel(fig, grid[0][c], dist, marks, xs, ys, ax_name, ay_name,
                   title=f"{planner}: min centre distance [m] (R = {r_safe:g} m)", norm=d_norm,
                   cmap=colormaps["RdYlGn"], fmt=".1f")
            _panel(fig, grid[1][c], rho, marks, xs, ys, ax_name, ay_name,
                   title=f"{planner}: max rho [-] (limit {spec.rho_limit:g})", norm=rho_norm,
                   cmap=colormaps["RdYlGn_r"], fmt=".2f")
        fig.suptitle(f"sweep {spec.name}: {ay_name} over {ax_name}", fontsize=10, y=0.985)
        fig.text(0.5, 0.01, textwrap.fill(LEGEND, int(width * 16)), ha="center", va="bottom",
                 fontsize=7)
        path = out_dir / f"{ax_name}__{ay_name}.png"
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=110)
        atomic_write(path, buf.getvalue())
        written.append(path)
    return written
