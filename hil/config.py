"""One typed loader for every TOML file of the project: scenarios, fault plans, layouts, sweep specs.

`read_toml(path, what)` reads a file as strict UTF-8 and parses it; a missing file, bytes
that are not UTF-8 (the message gives the byte offset) or invalid TOML (line and column)
raise `ConfigError` naming the file. `build(cls, table, path)` turns a TOML table into the
frozen dataclass `cls`, checking every key against the annotations: an unknown key is
refused naming its dotted path (`faults.rule[0].brust`) and the valid keys; `bool`, `int`,
`float` (finite only), `str`, `Literal[...]`, `X | None`, `tuple[X, ...]` and nested
dataclasses are checked and converted (`Any` is taken as it is). A field's `metadata` may bound it (`bounds(ge=0)`,
`le`, `gt`, `lt`), checked before the dataclass's own `__post_init__` runs, and a field
with `metadata={"derived": "message"}` is refused from files, and one with
`metadata={"loader": f}` is built by `f(table, dotted_path)` (a fault plan's own format). Errors are `ConfigError`,
one line each, naming the field and what to do.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal, TypeVar

from hil.errors import ConfigError

T = TypeVar("T")


def bounds(*, ge: float | None = None, gt: float | None = None, le: float | None = None,
           lt: float | None = None, why: str = "") -> dict[str, Any]:
    """Field metadata: numeric bounds checked by `build` (`why` explains the bound)."""
    return {"bounds": (ge, gt, le, lt, why)}


def read_toml(path: str | Path, what: str) -> dict[str, Any]:
    """Read and parse a TOML file; every failure is a one-line `ConfigError`."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"{what} {p}: no such file") from None
    except OSError as exc:
        raise ConfigError(f"{what} {p}: cannot read it ({exc.strerror or exc})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{what} {p}: not UTF-8 text (byte offset {exc.start}: "
                          f"0x{raw[exc.start]:02X}); save the file as UTF-8") from None
    return parse_toml(text, f"{what} {p}")


def parse_toml(text: str, where: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where}: not valid TOML: {exc}") from None


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _check_bounds(path: str, value: Any, meta: Mapping[str, Any]) -> None:
    b = meta.get("bounds")
    if b is None or value is None:
        return
    ge, gt, le, lt, why = b
    vals = value if isinstance(value, tuple) else (value,)
    for v in vals:
        if not isinstance(v, int | float) or isinstance(v, bool):
            continue
        bad = ((ge is not None and not v >= ge) or (gt is not None and not v > gt)
               or (le is not None and not v <= le) or (lt is not None and not v < lt))
        if bad:
            parts = [s for s, x in ((">= ", ge), ("> ", gt), ("<= ", le), ("< ", lt))
                     if x is not None]
            rng = " and ".join(f"{s}{x:g}" for s, x in
                               zip(parts, [x for x in (ge, gt, le, lt) if x is not None],
                                   strict=True))
            raise ConfigError(f"{path} = {value!r}: must be {rng}{f' ({why})' if why else ''}")


def convert(path: str, value: Any, tp: Any, default: Any = None,
            scalar_fill: int | None = None) -> Any:
    """Check one TOML value against the annotation `tp`; return it in the field's type."""
    origin = typing.get_origin(tp)
    if tp is Any:  # a field of any TOML value (a sweep parameter's `values`)
        return value
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{path} must be a table, got {type(value).__name__} {value!r}")
        return build(typing.cast(Any, tp), value, path)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return convert(path, value, args[0], default, scalar_fill)
        raise ConfigError(f"{path}: unsupported schema type {tp}")
    if origin is Literal:
        choices = typing.get_args(tp)
        if value not in choices:
            raise ConfigError(f"{path} = {value!r}: choose one of {list(choices)}")
        return value
    if origin is tuple:
        targs = typing.get_args(tp)
        item_tp = targs[0]
        if len(targs) == 2 and targs[1] is not Ellipsis:  # a fixed pair, e.g. (can_id, mask)
            if not isinstance(value, list | tuple) or len(value) != len(targs):
                raise ConfigError(f"{path} must be a list of {len(targs)} values, got {value!r}")
            return tuple(convert(f"{path}[{i}]", v, t) for i, (v, t) in
                         enumerate(zip(value, targs, strict=True)))
        if isinstance(value, int | float) and not isinstance(value, bool):
            if scalar_fill is not None and item_tp in (float, int):
                value = [value] * scalar_fill  # a scalar gain means "the same on every axis"
            elif item_tp is float:
                value = [value] * 6
        if not isinstance(value, list | tuple):
            name = "values" if item_tp is Any else getattr(item_tp, "__name__", str(item_tp))
            raise ConfigError(f"{path} must be a list of {name}, got {value!r}")
        return tuple(convert(f"{path}[{i}]", v, item_tp) for i, v in enumerate(value))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path} must be true or false, got {value!r}")
        return value
    if tp is int:
        if not _is_int(value):
            raise ConfigError(f"{path} must be an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{path} must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{path} must be finite, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path} must be a string, got {value!r}")
        return value
    raise ConfigError(f"{path}: unsupported schema type {tp}")


def build(cls: type[T], data: Mapping[str, Any], path: str = "") -> T:
    """The dataclass `cls` from a TOML table (see the module docstring); `path` is the
    table's dotted name in the file ("" for the top level)."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{path or 'file'} must be a table, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(typing.cast(Any, cls)) if f.init}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        full = f"{path}.{key}" if path else key
        if key not in fields or key.startswith("_"):
            valid = sorted(k for k, f in fields.items() if not k.startswith("_") and "derived" not in f.metadata)
            raise ConfigError(f"unknown key {full!r}; valid keys here: {valid}")
        f = fields[key]
        if "derived" in f.metadata:
            raise ConfigError(f"{full} is derived: {f.metadata['derived']}")
        if "loader" in f.metadata:  # a table with its own format (a fault plan)
            kwargs[key] = f.metadata["loader"](value, full)
            continue
        default = f.default if f.default is not dataclasses.MISSING else None
        fill = f.metadata.get("scalar_fill")
        if fill is None and isinstance(default, tuple) and default:
            fill = len(default)
        kwargs[key] = convert(full, value, hints[key], default, fill)
        _check_bounds(full, kwargs[key], f.metadata)
    missing = [k for k, f in fields.items() if k not in kwargs and not k.startswith("_")
               and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    if missing:
        where = f"{path}.{missing[0]}" if path else missing[0]
        raise ConfigError(f"{where}: missing (a required key)")
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError, OverflowError, ZeroDivisionError) as exc:
        raise ConfigError(f"{path or cls.__name__}: {exc}") from exc
