"""Sweep specs: a base scenario, overrides over dotted scenario keys, planners and seeds -> variants.

A sweep spec is a TOML file, loaded strictly like a scenario (unknown keys, wrong types and values
the scenario format refuses are errors naming the field; every problem is reported together)::

    format_version = 1
    name = "ci_small"
    scenario = "../paper_test1.toml"   # the base scenario, relative to this file
    planners = ["pfr"]
    seed = 0                           # root of the numpy SeedSequence of the variant seeds
    seeds = 2                          # 2 seeds spawned from `seed`, or a list [0, 7]; absent:
                                       # the scenario's own seed
    timeout = 60.0                     # wall-clock limit of one variant [s]

    [set]                              # fixed overrides of every variant
    "sim.duration" = 3.0

    [grid]                             # every combination of these values
    "ego.speed" = [15.0, 20.0]
    mu = [0.85, 0.4]

    [[cases]]                          # listed points, each combined with the whole grid
    "perception.trigger_distance" = 30.0

Dotted keys may be written quoted (``"ego.speed" = 15.0``) or as TOML dotted keys / sub-tables
(``ego.speed = 15.0``): both mean the scenario key ``ego.speed``.

Variants are enumerated cases x grid (in file order) x planners x seeds, and that order is the
order of ``results.csv``. A variant's key is a stable hash of the base scenario's name, its
overrides (as typed scenario values, so ``15`` and ``15.0`` are the same variant), its planner and
its seed. Seeds from a count are ``SeedSequence(seed).spawn(count)``, shared by every grid point
(common random numbers: two points of a map differ by their parameters, not by their noise draws).
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .config import Scenario, apply_overrides, feasibility
from .config_schema import FieldError, ScenarioError, from_dict, param, parse_toml, toml_value

__all__ = ["SweepSpec", "SweepSpecError", "Variant", "TestHook", "load_sweep_spec",
           "loads_sweep_spec", "variant_key", "TEST_HOOKS_ENV", "SPEC_FORMAT_VERSION"]

SPEC_FORMAT_VERSION = 1
"""The sweep-spec format this code reads."""

TEST_HOOKS_ENV = "PFR_MUJOCO_TEST_HOOKS"
"""Environment variable that must be "1" for a spec to contain ``[[_test_hook]]`` (tests only)."""

HOOK_ACTIONS = ("exit", "kill", "raise", "hang")
"""Test-only hook actions: os._exit(3), SIGKILL itself, raise RuntimeError, sleep forever."""

_RESERVED = {"seed": "use the spec's `seeds` (and `seed`) instead",
             "format_version": "is the scenario file's own", "name": "is the scenario file's own"}
_MAX_VARIANT_ERRORS = 10


class SweepSpecError(ScenarioError):
    """Invalid sweep spec; ``errors`` lists every problem, each naming its field path."""


@dataclass(frozen=True)
class _Header:
    """The fixed keys of a spec (the tables [set], [grid], [[cases]] and `seeds` are free-form)."""

    format_version: int = param(SPEC_FORMAT_VERSION, choices=(SPEC_FORMAT_VERSION,), required=True)
    """Version of the sweep-spec format; must be 1 and must be present [-]."""
    name: str = param("unnamed", required=True)
    """Short name of the sweep [-]."""
    description: str = ""
    """Free text [-]."""
    scenario: str = param("", required=True)
    """Base scenario file, relative to the spec file [-]."""
    planners: tuple[str, ...] = ("pfr",)
    """Planners to run every point with [-]."""
    seed: int = param(0, ge=0, lt=2**63)
    """Root entropy of the SeedSequence that spawns the variant seeds [-]."""
    timeout: float = param(600.0, gt=0)
    """Wall-clock limit of one variant; past it the variant is TIMEOUT [s]."""

    def validate(self) -> None:
        from .planning.pfr import PLANNERS

        errors = []
        if not self.planners:
            errors.append(FieldError("planners", "must name at least one planner"))
        for i, p in enumerate(self.planners):
            if p not in PLANNERS:
                errors.append(FieldError(f"planners[{i}]", f"must be one of "
                                         f"{', '.join(map(repr, PLANNERS))}, got {p!r}"))
            elif p in self.planners[:i]:
                errors.append(FieldError(f"planners[{i}]", f"{p!r} is listed twice"))
        if not self.scenario:
            errors.append(FieldError("scenario", "must name the base scenario file"))
        if errors:
            raise ScenarioError(errors)


@dataclass(frozen=True)
class TestHook:
    """Test-only fault injection: the variant's worker process does ``action`` before running.

    Accepted in a spec only when the environment has ``PFR_MUJOCO_TEST_HOOKS=1``; not a feature.
    """

    __test__ = False  # not a pytest test class

    action: str
    """One of :data:`HOOK_ACTIONS`."""
    where: tuple[tuple[str, Any], ...]
    """Override values the variant must have (all of them) for the hook to fire."""

    def matches(self, overrides: Mapping[str, Any]) -> bool:
        return all(k in overrides and overrides[k] == v for k, v in self.where)


@dataclass(frozen=True)
class Variant:
    """One run of a sweep: the base scenario with overrides, a planner and a seed."""

    index: int
    """Position in the spec's enumeration (the row order of results.csv) [-]."""
    key: str
    """Stable hash of (scenario name, overrides, planner, seed): the directory name [-]."""
    overrides: tuple[tuple[str, Any], ...]
    """Every scenario override (set, case and grid), as typed values, sorted by key."""
    planner: str
    seed: int
    feasible: bool
    """False if ``config.feasibility`` says no planner can avoid the obstacle."""
    axis_values: tuple[tuple[str, Any], ...] = ()
    """The value of every swept axis in this variant (the base value where a case omits it)."""
    hook: str | None = None
    """Test-only hook action, or None."""

    def override_strings(self) -> tuple[str, ...]:
        """``key=value`` strings for ``run_scenario`` (values as TOML, round-tripping exactly)."""
        return tuple(f"{k}={toml_value(v)}" for k, v in self.overrides) + (f"seed={self.seed}",)


@dataclass(frozen=True)
class SweepSpec:
    """A loaded sweep spec and its variants."""

    name: str
    description: str
    scenario_path: Path
    """The base scenario file (absolute)."""
    scenario_name: str
    planners: tuple[str, ...]
    timeout: float
    """Per-variant wall-clock limit [s]."""
    fixed: tuple[tuple[str, Any], ...]
    """The [set] overrides."""
    axes: tuple[str, ...]
    """Swept scenario keys (grid then case keys, in file order)."""
    seeds: tuple[int, ...]
    variants: tuple[Variant, ...]
    source: str = ""
    safe_distance: float = 2.0
    """checks.safe_distance of the base scenario with [set] (the maps' colour scale) [m]."""
    rho_limit: float = 1.0
    """checks.rho_limit of the base scenario with [set] [-]."""
    scenario_text: str = ""
    """The base scenario file's text (sent to the workers)."""

    def to_dict(self) -> dict:
        """JSON-ready summary (written as DIR/sweep.json)."""
        return {"name": self.name, "description": self.description, "source": self.source,
                "scenario": str(self.scenario_path), "scenario_name": self.scenario_name,
                "planners": list(self.planners), "timeout_s": self.timeout,
                "set": dict(self.fixed), "axes": list(self.axes), "seeds": list(self.seeds),
                "variants": [{"key": v.key, "planner": v.planner, "seed": v.seed,
                              "overrides": dict(v.overrides), "feasible": v.feasible}
                             for v in self.variants]}


def variant_key(scenario_name: str, overrides: Mapping[str, Any], planner: str, seed: int) -> str:
    """16 hex digits of SHA-256 over the canonical JSON of the variant."""
    doc = {"scenario": scenario_name, "overrides": dict(sorted(overrides.items())),
           "planner": planner, "seed": int(seed)}
    text = json.dumps(doc, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def spawn_seeds(root: int, count: int) -> tuple[int, ...]:
    """``count`` 63-bit seeds from ``SeedSequence(root).spawn(count)`` (deterministic)."""
    children = np.random.SeedSequence(root).spawn(count)
    return tuple(int(c.generate_state(1, np.uint64)[0] >> np.uint64(1)) for c in children)


# ---- parsing the free-form tables -------------------------------------------------------------

def _flatten(table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """{"ego": {"speed": 1}} and {"ego.speed": 1} -> {"ego.speed": 1}."""
    out: dict[str, Any] = {}
    for k, v in table.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, Mapping):
            out.update(_flatten(v, key))
        else:
            out[key] = v
    return out


def _scalar(v: Any) -> bool:
    return isinstance(v, bool | int | float | str)


def _get(obj: Any, dotted: str) -> Any:
    for part in dotted.split("."):
        obj = getattr(obj, part)
    return obj


class _Parser:
    def __init__(self, base_raw: dict, errors: list[FieldError]) -> None:
        self.base_raw = base_raw
        self.errors = errors

    def key_ok(self, key: str, where: str) -> bool:
        """A dotted key the scenario format has (checked through the scenario's override rules)."""
        if key in _RESERVED:
            self.errors.append(FieldError(where, f"{key} cannot be swept: {_RESERVED[key]}"))
            return False
        if self.base_raw is None:
            return True
        try:
            apply_overrides(self.base_raw, [f"{key}=0"])
        except ScenarioError as exc:
            self.errors.extend(FieldError(where, e.message) for e in exc.errors)
            return False
        return True

    def value_ok(self, key: str, value: Any, where: str, fixed: Mapping[str, Any]) -> bool:
        """The base scenario with ``fixed`` and ``key = value`` loads (errors at ``key`` only)."""
        if not _scalar(value):
            self.errors.append(FieldError(where, "expected a number, boolean or string"))
            return False
        if self.base_raw is None:
            return True
        try:
            _load(self.base_raw, {**fixed, key: value})
        except ScenarioError as exc:
            mine = [e for e in exc.errors if e.path == key or e.path.startswith(key + "[")]
            self.errors.extend(FieldError(where, e.message) for e in mine)
            return not mine
        return True

    def table(self, raw: Any, where: str) -> dict[str, Any] | None:
        if not isinstance(raw, Mapping):
            self.errors.append(FieldError(where, "expected a table of dotted scenario keys"))
            return None
        return _flatten(raw)


def _load(base_raw: dict, overrides: Mapping[str, Any]) -> Scenario:
    raw = apply_overrides(base_raw, [f"{k}={toml_value(v)}" for k, v in overrides.items()])
    return from_dict(Scenario, raw)


def _parse_seeds(raw: Any, root: int, errors: list[FieldError]) -> tuple[int, ...] | None:
    if raw is None:
        return None
    if isinstance(raw, int) and not isinstance(raw, bool):
        if raw < 1:
            errors.append(FieldError("seeds", f"a count must be >= 1, got {raw}"))
            return ()
        return spawn_seeds(root, raw)
    if isinstance(raw, list):
        bad = [i for i, s in enumerate(raw) if not (isinstance(s, int) and not isinstance(s, bool)
                                                     and 0 <= s < 2**63)]
        for i in bad:
            errors.append(FieldError(f"seeds[{i}]", f"expected an integer in [0, 2^63), got "
                                                     f"{raw[i]!r}"))
        if not raw:
            errors.append(FieldError("seeds", "must list at least one seed"))
        if len(set(map(repr, raw))) != len(raw):
            errors.append(FieldError("seeds", "lists a seed twice"))
        return tuple(raw) if not bad else ()
    errors.append(FieldError("seeds", f"expected a count or a list of seeds, got {raw!r}"))
    return ()


def _parse_hooks(raw: Any, parser: _Parser) -> tuple[TestHook, ...]:
    errors = parser.errors
    if os.environ.get(TEST_HOOKS_ENV) != "1":
        errors.append(FieldError("_test_hook", f"unknown key (test-only; needs {TEST_HOOKS_ENV}=1)"))
        return ()
    if not isinstance(raw, list) or not all(isinstance(h, Mapping) for h in raw):
        errors.append(FieldError("_test_hook", "expected an array of tables ([[_test_hook]])"))
        return ()
    hooks = []
    for i, h in enumerate(raw):
        where = f"_test_hook[{i}]"
        extra = set(h) - {"action", "where"}
        if extra:
            errors.append(FieldError(where, f"unknown keys {sorted(extra)}"))
        action = h.get("action")
        if action not in HOOK_ACTIONS:
            errors.append(FieldError(f"{where}.action", f"must be one of {HOOK_ACTIONS}"))
            continue
        cond = parser.table(h.get("where", {}), f"{where}.where") or {}
        hooks.append(TestHook(action, tuple(sorted(cond.items()))))
    return tuple(hooks)


# ---- loading ----------------------------------------------------------------------------------

def loads_sweep_spec(text: str, *, base_dir: str | Path = ".", source: str = "<string>") -> SweepSpec:
    """Parse and validate sweep-spec TOML text; the scenario path is relative to ``base_dir``.

    Raises:
        SweepSpecError: Every problem found, each naming its field path (``grid.mu[2]``, ...).
    """
    raw = parse_toml(text, source=source)
    errors: list[FieldError] = []
    free = {k: raw.pop(k) for k in ("set", "grid", "cases", "seeds", "_test_hook") if k in raw}
    try:
        header = from_dict(_Header, raw, source=source)
    except ScenarioError as exc:
        errors.extend(exc.errors)
        header = None

    base_raw, scenario_path = None, None
    scenario_rel = header.scenario if header is not None else raw.get("scenario")
    if isinstance(scenario_rel, str) and scenario_rel:
        scenario_path = (Path(base_dir) / scenario_rel).resolve()
        try:
            base_raw = parse_toml(scenario_path.read_bytes().decode("utf-8"),
                                  source=str(scenario_path))
            from_dict(Scenario, base_raw, source=str(scenario_path))
        except OSError as exc:
            errors.append(FieldError("scenario", f"cannot read {scenario_path}: "
                                                 f"{exc.strerror or exc}"))
            base_raw = None
        except (ScenarioError, UnicodeDecodeError) as exc:
            errors.append(FieldError("scenario", f"{scenario_path} is not a valid scenario: "
                                                 f"{str(exc).splitlines()[0]}"))
            base_raw = None
    parser = _Parser(base_raw, errors)

    fixed: dict[str, Any] = {}
    for k, v in (parser.table(free.get("set", {}), "set") or {}).items():
        if parser.key_ok(k, f"set.{k}") and parser.value_ok(k, v, f"set.{k}", {}):
            fixed[k] = v

    grid: dict[str, list] = {}
    for k, vals in (parser.table(free.get("grid", {}), "grid") or {}).items():
        where = f"grid.{k}"
        if not parser.key_ok(k, where):
            continue
        if k in fixed:
            errors.append(FieldError(where, f"{k} is also in [set]"))
            continue
        if not isinstance(vals, list) or not vals:
            errors.append(FieldError(where, "expected a non-empty array of values"))
            continue
        oks = [parser.value_ok(k, v, f"{where}[{i}]", fixed) for i, v in enumerate(vals)]
        if len({repr(v) for v in vals}) != len(vals):
            errors.append(FieldError(where, "lists a value twice"))
        if all(oks):
            grid[k] = vals

    cases: list[dict[str, Any]] = []
    raw_cases = free.get("cases", [])
    if not isinstance(raw_cases, list) or not all(isinstance(c, Mapping) for c in raw_cases):
        errors.append(FieldError("cases", "expected an array of tables ([[cases]])"))
        raw_cases = []
    for i, c in enumerate(raw_cases):
        case = {}
        for k, v in (parser.table(c, f"cases[{i}]") or {}).items():
            where = f"cases[{i}].{k}"
            if not parser.key_ok(k, where):
                continue
            if k in fixed or k in grid:
                errors.append(FieldError(where, f"{k} is also in [{'set' if k in fixed else 'grid'}]"))
                continue
            if parser.value_ok(k, v, where, fixed):
                case[k] = v
        cases.append(case)

    seeds = _parse_seeds(free.get("seeds"), header.seed if header else 0, errors)
    hooks = _parse_hooks(free["_test_hook"], parser) if "_test_hook" in free else ()
    if errors or header is None or base_raw is None:
        raise SweepSpecError(errors, source=source)

    base = _load(base_raw, fixed)
    seeds = seeds if seeds is not None else (base.seed,)
    axes = tuple(grid) + tuple(dict.fromkeys(k for c in cases for k in c))
    variants: list[Variant] = []
    variant_errors: list[FieldError] = []
    n_bad = 0
    for case in cases or [{}]:
        for combo in itertools.product(*grid.values()):
            point = {**fixed, **case, **dict(zip(grid, combo, strict=True))}
            try:
                sc = _load(base_raw, point)
            except ScenarioError as exc:
                n_bad += 1
                if len(variant_errors) < _MAX_VARIANT_ERRORS:
                    desc = ", ".join(f"{k}={toml_value(v)}" for k, v in point.items()
                                     if k not in fixed)
                    variant_errors.extend(FieldError(f"variant ({desc})", str(e))
                                          for e in exc.errors)
                continue
            typed = {k: _get(sc, k) for k in sorted(point)}
            feasible = not feasibility(sc)
            for planner in header.planners:
                for seed in seeds:
                    hook = next((h.action for h in hooks if h.matches(typed)), None)
                    variants.append(Variant(
                        index=len(variants),
                        key=variant_key(sc.name, typed, planner, seed),
                        overrides=tuple(typed.items()), planner=planner, seed=int(seed),
                        feasible=feasible, hook=hook,
                        axis_values=tuple((a, _get(sc, a)) for a in axes)))
    if variant_errors:
        if n_bad > _MAX_VARIANT_ERRORS:
            variant_errors.append(FieldError("", f"... {n_bad} invalid variants in all"))
        raise SweepSpecError(variant_errors, source=source)
    keys = [v.key for v in variants]
    if len(set(keys)) != len(keys):  # e.g. two cases that are the same point
        raise SweepSpecError([FieldError("cases", "two variants are the same point "
                                                  "(a case repeats another or a grid point)")],
                             source=source)
    return SweepSpec(name=header.name, description=header.description,
                     scenario_path=scenario_path, scenario_name=base.name,
                     planners=header.planners, timeout=header.timeout,
                     fixed=tuple(sorted(fixed.items())), axes=axes, seeds=tuple(seeds),
                     variants=tuple(variants), source=source,
                     safe_distance=base.checks.safe_distance, rho_limit=base.checks.rho_limit,
                     scenario_text=scenario_path.read_text(encoding="utf-8"))


def load_sweep_spec(path: str | Path) -> SweepSpec:
    """Read and validate a sweep-spec file (see the module docstring for the format).

    Raises:
        SweepSpecError: The file cannot be read, or every problem found in it.
    """
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as exc:
        raise SweepSpecError([FieldError(str(path), f"cannot read: {exc.strerror or exc}")],
                             source=str(path)) from None
    except UnicodeDecodeError as exc:
        raise SweepSpecError([FieldError(str(path), f"not UTF-8 ({exc.reason})")],
                             source=str(path)) from None
    return loads_sweep_spec(text, base_dir=path.parent, source=str(path))


def replace_timeout(spec: SweepSpec, timeout: float | None) -> SweepSpec:
    """The spec with another per-variant timeout (the command line's --timeout)."""
    if timeout is None:
        return spec
    if not timeout > 0:
        raise SweepSpecError([FieldError("--timeout", f"must be > 0, got {timeout!r}")])
    return dataclasses.replace(spec, timeout=float(timeout))
