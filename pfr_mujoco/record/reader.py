"""Reading a recording back: ``read_trace(path) -> Trace`` from the lossless ``trace/`` entities."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pyarrow as pa
from rerun.chunk import RrdReader

from ..sim.trace import Trace
from . import schema as S


class RecordingError(ValueError):
    """The file is not a complete pfr-mujoco recording (missing, truncated, foreign, aborted)."""


def _values(col: pa.Array) -> list:
    """One Python value per row of a component column (list per row -> its single item)."""
    out = []
    for row in col.to_pylist():
        out.append(row[0] if isinstance(row, list) and len(row) == 1 else row)
    return out


def _chunks(path: Path) -> dict[str, list]:
    """Record batches of every trace entity, by entity path (without the leading slash)."""
    if not path.is_file():
        raise RecordingError(f"{path}: no such file")
    try:
        with warnings.catch_warnings():  # a footer-less file warns; we report it ourselves
            warnings.simplefilter("ignore")
            reader = RrdReader(path)
        recs = reader.recordings()
        if not recs:
            raise RecordingError(f"{path}: no recording in the file")
        try:  # only a file whose stream was disconnected has its footer (manifest)
            reader.store(store=recs[0])
        except Exception as exc:
            raise RecordingError(f"{path}: truncated or unfinished recording (no footer: {exc})") from exc
        stream = reader.stream(store=recs[0])
        by_path: dict[str, list] = {}
        for ch in stream.filter(content=[f"/{S.TRACE}/**", f"/{S.PROPERTIES_ENTITY}/**"]):
            by_path.setdefault(ch.entity_path.lstrip("/"), []).append(ch.to_record_batch())
    except RecordingError:
        raise
    except Exception as exc:  # the bindings raise ValueError/OSError/RuntimeError on bad files
        raise RecordingError(f"{path}: not a readable Rerun recording ({type(exc).__name__}: "
                             f"{exc})") from exc
    return by_path


def _series(batches: list, value: str, time_col: str = S.SIM_TIME, *,
            unwrap: bool = True) -> tuple[np.ndarray, list]:
    """(index, values) of one entity's rows, sorted by the index (stable)."""
    idx, vals = [], []
    for b in batches:
        if value not in b.schema.names:
            continue
        tc = b.column(time_col)
        raw = tc.cast(pa.int64()) if pa.types.is_duration(tc.type) else tc
        idx.extend(raw.to_pylist())
        vals.extend(_values(b.column(value)) if unwrap else b.column(value).to_pylist())
    order = np.argsort(np.asarray(idx, dtype=np.int64), kind="stable")
    return np.asarray(idx, dtype=np.int64)[order], [vals[k] for k in order]


def read_meta(path) -> dict:
    """trace.meta of a recording (plus ``run_status``, the live run's status)."""
    return _meta(_chunks(Path(path)), Path(path))


def _meta(by_path: dict, path: Path) -> dict:
    if f"{S.TRACE_META}/complete" not in by_path:
        raise RecordingError(f"{path}: incomplete recording (the run did not finish writing it)")
    batches = by_path.get(S.TRACE_META, [])
    for b in batches:
        if "TextDocument:text" in b.schema.names:
            return json.loads(_values(b.column("TextDocument:text"))[0])
    raise RecordingError(f"{path}: no {S.TRACE_META} in the recording")


def read_trace(path) -> Trace:
    """Rebuild the Trace of a run from its recording (columns bit-exact, float64).

    Raises:
        RecordingError: the file is missing, unreadable, truncated or not a complete recording.
    """
    return read_run(path)[0]


def read_run(path) -> tuple[Trace, str | None]:
    """(Trace, the live run's status) of a recording; see :func:`read_trace`."""
    path = Path(path)
    by_path = _chunks(path)
    meta = _meta(by_path, path)
    run_status = meta.pop("run_status", None)
    trace = Trace(meta=meta)
    for table, (prefix, cols) in S.TABLES.items():
        data = getattr(trace, table)
        n = None
        for c in cols:
            _, v = _series(by_path.get(f"{prefix}/{c}", []), "Scalars:scalars")
            arr = np.asarray([np.nan if x is None else x for x in v], dtype=float)
            if n is not None and arr.size != n:
                raise RecordingError(f"{path}: {prefix}/{c} has {arr.size} rows, expected {n}")
            n = arr.size
            data[c] = arr
    plans = by_path.get(S.TRACE_PLANS, [])
    if plans:
        _, xs = _series(plans, "x", S.STEP, unwrap=False)
        _, ys = _series(plans, "y", S.STEP, unwrap=False)
        _, src = _series(plans, "source", S.STEP)
        _, status = _series(plans, "status", S.STEP)
        trace.plan_xy = [np.stack([np.asarray(x, float), np.asarray(y, float)], axis=1)
                         for x, y in zip(xs, ys, strict=True)]
        trace.plan_source, trace.plan_status = list(src), list(status)
    ev = by_path.get(S.TRACE_EVENTS, [])
    if ev:
        cols = [_series(ev, k)[1] for k in ("i", "t", "kind", "message")]
        rows = sorted(zip(*cols, strict=True), key=lambda r: r[0])
        trace.events = [(float(t), str(k), str(m)) for _, t, k, m in rows]
    return trace.freeze(), run_status
