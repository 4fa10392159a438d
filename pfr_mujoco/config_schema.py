"""Generic strict loading of nested frozen dataclasses from TOML data, and the way back.

The loader knows nothing about scenarios: it introspects a dataclass's field types and builds it
from a plain nested dict (as ``tomllib`` returns it). Supported field types: ``float``, ``int``,
``bool``, ``str``, ``Literal[...]``, nested dataclasses, ``T | None`` (absent in the file means
``None``: TOML has no null) and ``tuple[T, ...]`` / ``tuple[T1, T2]`` of these.

Rules (house style "configuration is data, checked loudly"):

- unknown keys, wrong types, NaN and inf are errors; an int is accepted for a float, a bool
  never for a number; a missing key takes the dataclass default (a field declared
  ``param(required=True)`` must be present in the file anyway);
- numeric bounds and allowed values declared with :func:`param` are checked field by field;
- every dataclass that has a ``validate()`` method gets it called once it is built without type
  errors; a ``ValueError`` (``ParameterError``) it raises becomes a :class:`FieldError` at the
  path its message starts with ("vehicle.mass must be ...") or else at the section's path, and a
  :class:`ScenarioError` it raises contributes all its errors;
- every problem is collected and raised together in one :class:`ScenarioError`;
- loading never rewrites a value: no clamping, no unit conversion (ints become floats exactly).
"""

from __future__ import annotations

import ast
import dataclasses
import difflib
import functools
import inspect
import math
import re
import textwrap
import types
import typing
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import tomllib

__all__ = [
    "FieldError", "ScenarioError", "param", "from_dict", "to_plain", "to_toml", "toml_value",
    "parse_toml", "apply_overrides", "field_docs", "check_schema",
]


@dataclass(frozen=True)
class FieldError:
    """One problem found in a scenario.

    Attributes:
        path: Dotted path of the offending key ("obstacle.speed"), "" for the document itself, or
            the file name for problems reading or parsing the file.
        message: What is wrong, with the offending value.
    """

    path: str
    message: str

    def __str__(self) -> str:
        return f"{self.path}: {self.message}" if self.path else self.message


class ScenarioError(ValueError):
    """Invalid scenario input; lists every problem found, one ``path: message`` per line.

    Attributes:
        errors: The problems, in the order they were found.
        source: Where the input came from (a file path or "<string>"), if known.
    """

    def __init__(self, errors: Iterable[FieldError], *, source: str | None = None) -> None:
        self.errors: list[FieldError] = list(errors)
        self.source = source
        super().__init__("\n".join(str(e) for e in self.errors))


def param(default: Any = dataclasses.MISSING, *, gt: float | None = None,
          ge: float | None = None, lt: float | None = None, le: float | None = None,
          choices: Sequence[Any] | None = None, required: bool = False) -> Any:
    """A dataclass field with checked bounds, for use as ``x: float = param(1.0, gt=0)``.

    Args:
        default: The default value (a dataclass instance default is copied by a factory).
        gt: Exclusive lower bound.
        ge: Inclusive lower bound.
        lt: Exclusive upper bound.
        le: Inclusive upper bound.
        choices: Allowed values.
        required: The key must be present in a file even though the field has a default.

    Returns:
        A ``dataclasses.field``.
    """
    meta = {"gt": gt, "ge": ge, "lt": lt, "le": le, "choices": choices, "required": required}
    meta = {k: v for k, v in meta.items() if v is not None and v is not False}
    if dataclasses.is_dataclass(default):
        return dataclasses.field(default_factory=lambda: default, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


# ---- type introspection ---------------------------------------------------------------------

@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _fields(cls: type) -> dict[str, dataclasses.Field]:
    return {f.name: f for f in dataclasses.fields(cls) if f.init}


def _unwrap_optional(tp: Any) -> tuple[Any, bool]:
    """``T | None`` -> (T, True); anything else -> (tp, False)."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return args[0], True
    return tp, False


def check_schema(cls: type) -> None:
    """Raise ``TypeError`` if a dataclass tree uses a field type the loader does not support."""

    def check(tp: Any, where: str) -> None:
        tp, _ = _unwrap_optional(tp)
        origin = typing.get_origin(tp)
        if tp in (float, int, bool, str):
            return
        if origin is Literal:
            return
        if origin is tuple:
            for arg in typing.get_args(tp):
                if arg is not Ellipsis:
                    check(arg, where + "[]")
            return
        if isinstance(tp, type) and dataclasses.is_dataclass(tp):
            for name, hint in _hints(tp).items():
                if name in _fields(tp):
                    check(hint, f"{where}.{name}" if where else name)
            return
        raise TypeError(f"{where}: field type {tp!r} is not supported by the scenario loader")

    check(cls, "")


# ---- building -------------------------------------------------------------------------------

_BAD = object()  # a value that could not be built (its error is already recorded)

_PATH_IN_MESSAGE = re.compile(r"([A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*)(?::\s*|\s+)(.*)", re.S)


def _join(path: str, name: str) -> str:
    return f"{path}.{name}" if path else name


def _describe(value: Any) -> str:
    if isinstance(value, bool):
        return f"boolean {str(value).lower()}"
    if isinstance(value, int):
        return f"integer {value}"
    if isinstance(value, float):
        return f"float {value!r}"
    if isinstance(value, str):
        return f"string {value!r}"
    if isinstance(value, Mapping):
        return "a table"
    if isinstance(value, list | tuple):
        return "an array"
    return f"{type(value).__name__} {value!s}"


def _resolve(section_path: str, cls: type, token: str) -> str:
    """Absolute path of a dotted name quoted in a message raised by ``cls.validate()``.

    "gain" or "gain.x" (a field of ``cls``) is relative to the section; "vehicle.mass" whose
    second part is a field of ``cls`` names the section by its own name ("vehicle"), wherever the
    section is mounted; anything else is taken as an absolute path.
    """
    parts = token.split(".")
    fields = _fields(cls)
    if parts[0] in fields:
        return _join(section_path, token)
    if len(parts) > 1 and parts[1] in fields:
        return _join(section_path, ".".join(parts[1:]))
    return token


def _split_message(section_path: str, cls: type, message: str) -> FieldError:
    match = _PATH_IN_MESSAGE.match(message)
    if match:
        token, rest = match.group(1), match.group(2)
        if "." in token or token in _fields(cls):
            return FieldError(_resolve(section_path, cls, token), rest)
    return FieldError(section_path, message)


def _bound_problem(value: Any, meta: Mapping[str, Any]) -> str | None:
    choices = meta.get("choices")
    if choices is not None and not any(type(value) is type(c) and value == c for c in choices):
        return f"must be one of {', '.join(repr(c) for c in choices)}, got {value!r}"
    lo = ("(", meta["gt"]) if "gt" in meta else ("[", meta["ge"]) if "ge" in meta else None
    hi = (")", meta["lt"]) if "lt" in meta else ("]", meta["le"]) if "le" in meta else None
    ok = True
    if lo is not None:
        ok &= value > lo[1] if lo[0] == "(" else value >= lo[1]
    if hi is not None:
        ok &= value < hi[1] if hi[0] == ")" else value <= hi[1]
    if ok:
        return None
    if lo is not None and hi is not None:
        return f"must be in {lo[0]}{_num(lo[1])}, {_num(hi[1])}{hi[0]}, got {value!r}"
    if lo is not None:
        return f"must be {'>' if lo[0] == '(' else '>='} {_num(lo[1])}, got {value!r}"
    return f"must be {'<' if hi[0] == ')' else '<='} {_num(hi[1])}, got {value!r}"


def _num(x: float) -> str:
    return str(x) if isinstance(x, int) else f"{x:g}"


class _Builder:
    def __init__(self) -> None:
        self.errors: list[FieldError] = []

    def error(self, path: str, message: str) -> object:
        self.errors.append(FieldError(path, message))
        return _BAD

    def build(self, tp: Any, value: Any, path: str) -> Any:
        tp, _ = _unwrap_optional(tp)
        origin = typing.get_origin(tp)
        if tp is bool:
            if isinstance(value, bool):
                return value
            return self.error(path, f"expected a boolean, got {_describe(value)}")
        if tp is int:
            if isinstance(value, int) and not isinstance(value, bool):
                return value
            return self.error(path, f"expected an integer, got {_describe(value)}")
        if tp is float:
            if isinstance(value, bool) or not isinstance(value, int | float):
                return self.error(path, f"expected a number, got {_describe(value)}")
            try:
                out = float(value)
            except OverflowError:
                return self.error(path, f"number out of range, got {_describe(value)}")
            if not math.isfinite(out):
                return self.error(path, f"must be finite, got {value!r}")
            return out
        if tp is str:
            if isinstance(value, str):
                return value
            return self.error(path, f"expected a string, got {_describe(value)}")
        if origin is Literal:
            allowed = typing.get_args(tp)
            if any(type(value) is type(a) and value == a for a in allowed):
                return value
            return self.error(
                path, f"must be one of {', '.join(repr(a) for a in allowed)}, got {value!r}")
        if origin is tuple:
            return self.build_tuple(tp, value, path)
        if isinstance(tp, type) and dataclasses.is_dataclass(tp):
            return self.build_dataclass(tp, value, path)
        raise TypeError(f"{path}: unsupported field type {tp!r}")  # a schema bug, not bad input

    def build_tuple(self, tp: Any, value: Any, path: str) -> Any:
        if not isinstance(value, list | tuple):
            return self.error(path, f"expected an array, got {_describe(value)}")
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            item_types = [args[0]] * len(value)
        else:
            item_types = list(args)
            if len(value) != len(item_types):
                return self.error(
                    path, f"expected an array of {len(item_types)} items, got {len(value)}")
        items = [self.build(t, v, f"{path}[{i}]") for i, (t, v) in
                 enumerate(zip(item_types, value, strict=True))]
        return _BAD if any(item is _BAD for item in items) else tuple(items)

    def build_dataclass(self, cls: type, value: Any, path: str) -> Any:
        if not isinstance(value, Mapping):
            return self.error(path or "<document>", f"expected a table, got {_describe(value)}")
        fields = _fields(cls)
        hints = _hints(cls)
        for key in value:
            if key not in fields:
                close = difflib.get_close_matches(str(key), list(fields), n=1)
                hint = f"did you mean {close[0]!r}?" if close else \
                    f"expected one of: {', '.join(fields)}"
                self.error(_join(path, str(key)), f"unknown key ({hint})")
        kwargs: dict[str, Any] = {}
        bad = False
        for name, f in fields.items():
            fpath = _join(path, name)
            if name not in value:
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                    self.error(fpath, "missing")
                    bad = True
                elif f.metadata.get("required"):
                    self.error(fpath, "missing")
                continue
            out = self.build(hints[name], value[name], fpath)
            if out is _BAD:
                bad = True
                continue
            problem = _bound_problem(out, f.metadata)
            if problem:
                self.error(fpath, problem)
            kwargs[name] = out
        if bad:
            return _BAD
        try:
            obj = cls(**kwargs)
        except (ValueError, TypeError, ArithmeticError) as exc:
            self.errors.append(_split_message(path, cls, str(exc)))
            return _BAD
        self.validate(obj, path)
        return obj

    def validate(self, obj: Any, path: str) -> None:
        validate = getattr(obj, "validate", None)
        if not callable(validate):
            return
        try:
            validate()
        except ScenarioError as exc:
            for e in exc.errors:
                self.errors.append(FieldError(_resolve(path, type(obj), e.path) if e.path else path,
                                              e.message))
        except (ValueError, ArithmeticError) as exc:
            self.errors.append(_split_message(path, type(obj), str(exc)))


def from_dict(cls: type, data: Mapping[str, Any], *, path: str = "",
              source: str | None = None) -> Any:
    """Build the dataclass ``cls`` from nested plain data, strictly.

    Args:
        cls: A (frozen) dataclass type whose fields use the supported types.
        data: Nested dicts as returned by ``tomllib``.
        path: Dotted path of ``data`` inside the whole document, for messages.
        source: File name for the error, if any.

    Returns:
        The instance.

    Raises:
        ScenarioError: Listing every problem found.
    """
    builder = _Builder()
    out = builder.build_dataclass(cls, data, path)
    if builder.errors:
        raise ScenarioError(builder.errors, source=source)
    return out


# ---- TOML text and plain data -------------------------------------------------------------

def parse_toml(text: str, *, source: str = "<string>") -> dict[str, Any]:
    """Parse TOML text; a syntax error becomes a :class:`ScenarioError` at path ``source``."""
    try:
        return tomllib.loads(text)
    except (ValueError, RecursionError) as exc:  # TOMLDecodeError is a ValueError
        raise ScenarioError([FieldError(source, f"invalid TOML: {exc}")], source=source) from None


_TOML_ESCAPES = {'"': '\\"', "\\": "\\\\", "\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f",
                 "\r": "\\r"}


def toml_value(value: Any) -> str:
    """TOML text of a scalar, string or array value."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"cannot write non-finite float {value!r}")
        return repr(value)  # shortest round-tripping form; "1e-05" and "1e+16" are valid TOML
    if isinstance(value, str):
        out = []
        for ch in value:
            if ch in _TOML_ESCAPES:
                out.append(_TOML_ESCAPES[ch])
            elif ord(ch) < 0x20 or ord(ch) == 0x7F:
                out.append(f"\\u{ord(ch):04X}")
            else:
                out.append(ch)
        return '"' + "".join(out) + '"'
    if isinstance(value, tuple | list):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} as a TOML value")


def to_toml(obj: Any, *, comments: bool = True) -> str:
    """TOML text of a dataclass tree: scalars first, then one ``[table]`` per nested dataclass
    (``[[table]]`` per item of a tuple of dataclasses).

    ``None`` fields are left out (absent means ``None`` when loading). With ``comments`` each key
    gets its field docstring as a trailing comment.
    """
    lines: list[str] = []

    def emit(o: Any, path: str) -> None:
        docs = field_docs(type(o)) if comments else {}
        tables = []
        for name in _fields(type(o)):
            v = getattr(o, name)
            if v is None:
                continue
            if dataclasses.is_dataclass(v) or (
                    isinstance(v, tuple) and v and all(dataclasses.is_dataclass(x) for x in v)):
                tables.append((name, v))
                continue
            comment = f"  # {docs[name]}" if name in docs else ""
            lines.append(f"{name} = {toml_value(v)}{comment}")
        for name, v in tables:
            sub = _join(path, name)
            for item in v if isinstance(v, tuple) else (v,):
                lines.extend(["", f"[[{sub}]]" if isinstance(v, tuple) else f"[{sub}]"])
                emit(item, sub)

    emit(obj, "")
    return "\n".join(lines).lstrip("\n") + "\n"


def to_plain(obj: Any) -> Any:
    """JSON-ready plain data of a dataclass tree (tuples become lists, ``None`` stays)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple | list):
        return [to_plain(v) for v in obj]
    return obj


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """Each field's attribute docstring (the string literal after ``x: float = 1.0``), one line."""
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError, SyntaxError):
        return {}
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    docs = {}
    for stmt, nxt in zip(body, body[1:], strict=False):
        if (isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name)
                and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)):
            text = " ".join(nxt.value.value.split())
            docs[stmt.target.id] = text
    return docs


# ---- overrides ------------------------------------------------------------------------------

def _parse_override_value(text: str) -> Any:
    """A TOML value (``25`` int, ``0.4`` float, ``true``, ``"abc"``); else the text as a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except (ValueError, RecursionError):
        return text  # an unquoted word (`kind=vehicle`): the shell ate the quotes


def apply_overrides(raw: Mapping[str, Any], overrides: Iterable[str], schema: type) -> dict:
    """A copy of ``raw`` with flat ``dotted.key=value`` overrides applied, before typed loading.

    Args:
        raw: The document as parsed by ``tomllib`` (not modified).
        overrides: Strings like ``"ego.speed=25"``; the value is parsed as a TOML value.
        schema: The dataclass the document describes; keys must name its fields.

    Returns:
        The overridden document (deep-copied along the overridden paths).

    Raises:
        ScenarioError: Naming every malformed override and unknown key.
    """
    out = _copy_tables(raw)
    errors: list[FieldError] = []
    for item in overrides:
        key, sep, text = str(item).partition("=")
        key = key.strip()
        if not sep or not key:
            errors.append(FieldError("<override>", f"{item!r} is not of the form key=value"))
            continue
        parts = key.split(".")
        problem = _check_override_key(schema, parts)
        if problem:
            errors.append(FieldError(key, problem))
            continue
        table = out
        for i, part in enumerate(parts[:-1]):
            nxt = table.setdefault(part, {})
            if not isinstance(nxt, dict):
                errors.append(FieldError(key, f"cannot set: {'.'.join(parts[:i + 1])} "
                                              f"is {_describe(nxt)} in the scenario, not a table"))
                break
            table = nxt
        else:
            table[parts[-1]] = _parse_override_value(text.strip())
    if errors:
        raise ScenarioError(errors, source="<override>")
    return out


def _copy_tables(raw: Mapping[str, Any]) -> dict:
    return {k: _copy_tables(v) if isinstance(v, Mapping) else v for k, v in raw.items()}


def _check_override_key(schema: type, parts: list[str]) -> str | None:
    cls: Any = schema
    for i, part in enumerate(parts):
        if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
            return f"unknown key: {'.'.join(parts[:i])} is not a table"
        if part not in _fields(cls):
            close = difflib.get_close_matches(part, list(_fields(cls)), n=1)
            return "unknown key" + (f" (did you mean {close[0]!r}?)" if close else "")
        cls, _ = _unwrap_optional(_hints(cls)[part])
    return None
