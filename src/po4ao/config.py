"""Typed configuration: dataclasses, validation, TOML files and ``--set`` overrides.

Every configuration object in po4ao is a (nested) dataclass.  This module holds the
generic machinery shared by the simulator scenarios (:mod:`po4ao.sim.scenarios`) and
the PO4AO hyper-parameters (:mod:`po4ao.learning.config`):

* :func:`from_dict` builds a dataclass from a plain mapping, rejecting unknown keys and
  wrong types with a :class:`ConfigError` that names the dotted key;
* :func:`apply_overrides` applies ``section.key=value`` strings (the CLI's ``--set``), through
  :func:`apply_values`, which also applies the values of a preset file;
* :func:`to_toml` / :func:`load_toml` write and read the resolved configuration;
* :func:`validate` calls each dataclass's ``validate()`` hook recursively.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from collections.abc import Iterable
from pathlib import Path
from typing import Any

__all__ = [
    "ConfigError",
    "from_dict",
    "to_dict",
    "apply_overrides",
    "apply_values",
    "to_toml",
    "load_toml",
    "validate",
    "check",
    "as_int",
    "device_problem",
]


class ConfigError(ValueError):
    """Invalid configuration value or key.  ``key`` is the dotted path of the field."""

    def __init__(self, key: str, message: str):
        self.key = key
        self.message = message
        super().__init__(f"{key}: {message}" if key else message)


def as_int(value, key: str, message: str) -> int:
    """``value`` as an int (anything with ``__index__``, not a bool) or :class:`ConfigError` ``message`` for ``key``."""
    import operator

    if isinstance(value, bool):
        raise ConfigError(key, message)
    try:
        return operator.index(value)
    except TypeError:
        raise ConfigError(key, message) from None


def check(condition: bool, key: str, message: str) -> None:
    """Raise :class:`ConfigError` for ``key`` unless ``condition`` holds."""
    if not condition:
        raise ConfigError(key, message)


def _resolve_hints(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Convert a TOML/JSON value to the annotated type ``tp`` or raise ConfigError."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, key)
            except ConfigError as e:  # try the next alternative
                errors.append(str(e))
        raise ConfigError(key, f"value {value!r} does not match {tp}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(key, f"must be one of {list(args)}, got {value!r}")
        return value
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(key, f"expected a table for {tp.__name__}, got {type(value).__name__}")
        return from_dict(tp, value, prefix=key)
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(key, f"expected a list, got {type(value).__name__} {value!r}")
        if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{key}[{i}]") for i, v in enumerate(value))
        if origin is list:
            return [_coerce(v, args[0], f"{key}[{i}]") for i, v in enumerate(value)]
        if len(value) != len(args):
            raise ConfigError(key, f"expected {len(args)} items, got {len(value)}")
        return tuple(_coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(key, f"expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(key, f"expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(key, f"expected a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(key, f"must be finite, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(key, f"expected a string, got {value!r}")
        return value
    return value


def from_dict(cls, data: dict, prefix: str = ""):
    """Build dataclass ``cls`` from ``data``; missing keys keep their defaults.

    Raises
    ------
    ConfigError
        For an unknown key or a value of the wrong type; the message names the dotted key.
    """
    hints = _resolve_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    kwargs = {}
    for k, v in data.items():
        key = f"{prefix}.{k}" if prefix else k
        if k not in names:
            raise ConfigError(key, f"unknown key (valid keys: {', '.join(sorted(names))})")
        kwargs[k] = _coerce(v, hints[k], key)
    return cls(**kwargs)


def to_dict(obj) -> dict:
    """Dataclass -> plain dict of TOML-compatible values (tuples become lists)."""

    def conv(v):
        if dataclasses.is_dataclass(v):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (tuple, list)):
            return [conv(x) for x in v]
        return v

    return conv(obj)


def _parse_literal(text: str) -> Any:
    """Parse an override value as a TOML literal; fall back to a bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(cfg, overrides: list[str] | None):
    """Return a copy of ``cfg`` with ``section.key=value`` overrides applied.

    Values are parsed as TOML literals (``16``, ``0.5``, ``true``, ``[1, 2]``, ``"cpu"``);
    anything that is not a valid literal is taken as a string.
    """
    if not overrides:
        return cfg
    # a generator: each item is checked in turn, so the first bad item is the one named
    return apply_values(cfg, (_split_override(item) for item in overrides))


def _split_override(item: str) -> tuple[str, Any]:
    if "=" not in item:
        raise ConfigError(item, "override must look like section.key=value")
    path, text = item.split("=", 1)
    path = path.strip()
    if not path:
        raise ConfigError(
            "", f"--set {item!r}: the key before '=' is empty (expected section.key=value, e.g. rl.episodes=5)"
        )
    if any(not part.strip() for part in path.split(".")):
        raise ConfigError(path, f"--set {item!r}: the key has an empty part (expected section.key=value)")
    return path, _parse_literal(text.strip())


def apply_values(cfg, items: Iterable[tuple[str, Any]]):
    """Return a copy of ``cfg`` with ``(dotted key, value)`` pairs applied, then validated.

    The path every override takes: :func:`apply_overrides` (``--set``) parses its strings
    into such pairs, a preset file (:func:`po4ao.learning.config.get_preset`) supplies its
    TOML values as they are.

    Raises
    ------
    ConfigError
        For an unknown section or key, a value of the wrong type or a value its section's
        ``validate()`` refuses; the message names the dotted key.
    """
    data = to_dict(cfg)
    for path, value in items:
        parts = path.split(".")
        node = data
        for i, p in enumerate(parts[:-1]):
            where = ".".join(parts[: i + 1])
            if isinstance(node, dict) and p in node and node[p] is None:
                raise ConfigError(
                    where, f"this configuration has no {p!r} section (it is not set), so it has no keys to override"
                )
            if not isinstance(node, dict) or p not in node or not isinstance(node[p], dict):
                known = (
                    sorted(k for k, v in node.items() if isinstance(v, dict) or v is None)
                    if isinstance(node, dict)
                    else []
                )
                raise ConfigError(
                    where,
                    "unknown section"
                    + (
                        f" (valid sections: {', '.join(known)})"
                        if known
                        else f" ({'.'.join(parts[:i]) or 'it'} has no sections)"
                    ),
                )
            node = node[p]
        if parts[-1] not in node:
            raise ConfigError(path, f"unknown key (valid keys: {', '.join(sorted(node))})")
        node[parts[-1]] = value
    new = from_dict(type(cfg), data)
    validate(new)
    return new


def validate(cfg, prefix: str = "") -> None:
    """Call ``validate(prefix)`` on ``cfg`` and every nested dataclass that defines it."""
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            validate(v, f"{prefix}.{f.name}" if prefix else f.name)
    hook = getattr(cfg, "validate", None)
    if callable(hook):
        hook(prefix)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if v is None:
        raise TypeError("TOML has no null")
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def to_toml(obj, header: str | None = None) -> str:
    """Serialise a (nested) dataclass to TOML text.  ``None`` fields are omitted."""
    data = to_dict(obj)
    lines: list[str] = [f"# {line}" for line in (header or "").splitlines()]

    def emit(table: dict, name: str):
        scalars = {k: v for k, v in table.items() if not isinstance(v, dict) and v is not None}
        subs = {k: v for k, v in table.items() if isinstance(v, dict)}
        if name and scalars:
            lines.append(f"\n[{name}]")
        for k, v in scalars.items():
            lines.append(f"{k} = {_toml_value(v)}")
        for k, v in subs.items():
            emit(v, f"{name}.{k}" if name else k)

    emit(data, "")
    return "\n".join(lines).strip() + "\n"


def load_toml(cls, path: str | Path):
    """Read a TOML file into dataclass ``cls`` and validate it.

    Raises
    ------
    ConfigError
        If the file is missing, not valid TOML, or has unknown/invalid keys; the
        message names the file and the key.
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(str(path), "config file not found") from None
    except IsADirectoryError:
        raise ConfigError(str(path), "is a directory, not a config file") from None
    except UnicodeDecodeError as e:
        raise ConfigError(str(path), f"not UTF-8 text ({e})") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(str(path), f"invalid TOML: {e}") from None
    try:
        cfg = from_dict(cls, data)
        validate(cfg)
    except ConfigError as e:
        raise ConfigError(e.key, f"{e.message} (in {path})") from None
    return cfg


def device_problem(dev: str) -> str | None:
    """What is wrong with torch device ``dev`` on this machine, or None (``cpu``, ``cuda``, ``cuda:N``, ``mps``)."""
    import torch

    if not isinstance(dev, str) or not (
        dev in ("cpu", "cuda", "mps") or (dev.startswith("cuda:") and dev[5:].isdigit())
    ):
        return f"{dev!r} is not a device: expected 'cpu', 'cuda', 'cuda:N' or 'mps'"
    if dev.startswith("cuda") and not torch.cuda.is_available():
        return f"{dev!r} requested but CUDA is not available on this machine (torch {torch.__version__}); use cpu"
    if dev.startswith("cuda:") and int(dev.split(":")[1]) >= torch.cuda.device_count():
        return f"{dev!r} requested but only {torch.cuda.device_count()} CUDA device(s) exist"
    if dev == "mps" and not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
        return "'mps' requested but MPS is not available on this machine"
    return None
