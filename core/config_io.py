"""Generic config loading for nested dataclasses: defaults <- YAML file <- ``a.b=value`` overrides.

Values are checked against the field annotations (bool, int, float, str, ``X | None``, ``list[T]``,
``tuple[...]``, ``dict[str, T]``, ``Literal[...]``, nested dataclasses) and against the :class:`Domain` a
numeric field declares (``doc(64, "width", domain=AT_LEAST_1)``); every problem is reported as a one-line
:class:`ConfigError` naming the offending key by its dotted path.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import hashlib
import json
import math
import os
import types
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, Literal, TypeVar, Union, get_args, get_origin, get_type_hints

import yaml

from core.cli import UserError

__all__ = [
    "AT_LEAST_1",
    "ConfigError",
    "Domain",
    "FINITE",
    "NON_NEGATIVE",
    "POSITIVE",
    "SEED",
    "UNIT",
    "config_hash",
    "doc",
    "dump_yaml",
    "field_help",
    "from_dict",
    "load_config",
    "to_dict",
]

T = TypeVar("T")

_NONE = type(None)


class ConfigError(UserError):
    """A user-facing configuration problem; the message names the offending dotted key."""


@dataclasses.dataclass(frozen=True)
class Domain:
    """Where a number may lie: ``lo`` and ``hi`` (None: unbounded), each included unless ``*_open``. A field's
    domain is declared with ``doc(..., domain=...)`` and checked on every value loaded (each item of a tuple);
    command-line parsers use the same objects (``Domain.arg``)."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False

    def __str__(self) -> str:
        def num(x: float) -> str:
            return str(int(x)) if math.isfinite(x) and float(x).is_integer() else f"{x:g}"

        if self.lo is not None and self.hi is not None:
            return f"in {'(' if self.lo_open else '['}{num(self.lo)}, {num(self.hi)}{')' if self.hi_open else ']'}"
        if self.lo is not None:
            return f"{'>' if self.lo_open else '>='} {num(self.lo)}"
        return f"{'<' if self.hi_open else '<='} {num(self.hi)}"

    def contains(self, value: float) -> bool:
        """Written as `not (inside)`-proof comparisons, so that NaN is never inside."""
        if self.lo is not None and not (value > self.lo if self.lo_open else value >= self.lo):
            return False
        return self.hi is None or bool(value < self.hi if self.hi_open else value <= self.hi)

    def problem(self, value: float) -> str | None:
        """``must be > 0, got -1`` for a value outside, None inside."""
        return None if self.contains(value) else f"must be {self}, got {_show(value)}"

    def arg(self, kind: type = int) -> Callable[[str], Any]:
        """An argparse ``type=`` that parses ``kind`` and refuses values outside (argparse names the option)."""
        import argparse

        def parse(text: str):
            try:
                value = kind(text)
            except ValueError:
                raise argparse.ArgumentTypeError(f"expected {kind.__name__}, got {text!r}") from None
            if not self.contains(value):
                raise argparse.ArgumentTypeError(f"must be {self}, got {text}")
            return value

        parse.__name__ = kind.__name__
        return parse


POSITIVE = Domain(lo=0, lo_open=True)
NON_NEGATIVE = Domain(lo=0)
AT_LEAST_1 = Domain(lo=1)
UNIT = Domain(lo=0, hi=1)
SEED = Domain(lo=0, hi=2**32 - 1)  # numpy's seeds are 32-bit
FINITE = Domain(lo=-math.inf, hi=math.inf, lo_open=True, hi_open=True)  # any number but NaN and the infinities


def doc(
    default: Any = dataclasses.MISSING,
    help: str = "",
    *,
    factory: Any = dataclasses.MISSING,
    domain: Domain | None = None,
    **kw: Any,
) -> Any:
    """``dataclasses.field`` with help text and, for numbers, a domain: ``doc(1e-5, "peak lr", domain=POSITIVE)``
    or ``doc(factory=list, help=...)``."""
    metadata = {**kw.pop("metadata", {}), "help": help}
    if domain is not None:
        metadata["domain"] = domain
    return dataclasses.field(default=default, default_factory=factory, metadata=metadata, **kw)


def field_domain(f: dataclasses.Field) -> Domain | None:
    return f.metadata.get("domain")


def _check_domain(f: dataclasses.Field, value: Any, where: str) -> None:
    domain = field_domain(f)
    if domain is None or value is None:
        return
    items = value if isinstance(value, (list, tuple)) else [value]
    for i, item in enumerate(items):
        problem = domain.problem(item)
        if problem:
            raise ConfigError(f"{where}{f'[{i}]' if isinstance(value, (list, tuple)) else ''}: {problem}")


# --------------------------------------------------------------------------- type checking


def _join(path: str, key: object) -> str:
    return f"{path}.{key}" if path else str(key)


def _show(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _type_name(tp: Any, *, top: bool = True) -> str:
    if tp is _NONE:
        return "None"
    origin, args = get_origin(tp), get_args(tp)
    if origin in (Union, types.UnionType):
        return " | ".join(_type_name(a, top=False) for a in args)
    if origin is Literal:
        values = ", ".join(repr(a) for a in args)
        return f"one of {values}" if top else f"Literal[{values}]"
    if origin is not None and args:
        inner = ", ".join("..." if a is Ellipsis else _type_name(a, top=False) for a in args)
        return f"{origin.__name__}[{inner}]"
    return getattr(tp, "__name__", repr(tp))


def _strip_optional(tp: Any) -> Any:
    """``X | None`` -> ``X``; anything else unchanged."""
    if get_origin(tp) in (Union, types.UnionType):
        arms = [a for a in get_args(tp) if a is not _NONE]
        if len(arms) == 1:
            return arms[0]
    return tp


def _init_fields(cls: type) -> dict[str, dataclasses.Field]:
    return {f.name: f for f in dataclasses.fields(cls) if f.init}


def _field_default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def _unknown_key(cls: type, key: object, path: str) -> ConfigError:
    known = list(_init_fields(cls))
    close = difflib.get_close_matches(str(key), known, n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    return ConfigError(f"{_join(path, key)}: unknown key (known: {', '.join(known)}){hint}")


class _Mismatch(ConfigError):
    """``value`` at ``where`` does not have the annotated type."""

    def __init__(self, message: str, where: str) -> None:
        super().__init__(message)
        self.where = where


def _mismatch(tp: Any, value: Any, where: str) -> _Mismatch:
    return _Mismatch(f"{where}: expected {_type_name(tp)}, got {_show(value)}", where)


def _coerce(tp: Any, value: Any, path: str, base: Any = None) -> Any:
    """Check ``value`` against annotation ``tp`` and return it converted (e.g. int -> float, list -> tuple).

    One branch per kind of annotation the schemas use, read top to bottom like a table; kept as one function
    (about 70 lines) so that the whole dispatch is in one place."""
    where = path or "<root>"
    origin, args = get_origin(tp), get_args(tp)
    if tp is Any:
        return value
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, path=path, base=base if isinstance(base, tp) else None)
    if origin in (Union, types.UnionType):
        if value is None and _NONE in args:
            return None
        detailed = []  # failures below this path (or not plain type mismatches) say more than the union
        for arm in (a for a in args if a is not _NONE):
            try:
                return _coerce(arm, value, path, base)
            except ConfigError as e:
                if not (isinstance(e, _Mismatch) and e.where == where):
                    detailed.append(e)
        if len(detailed) == 1:
            raise detailed[0]
        raise _mismatch(tp, value, where)
    if origin is Literal:
        for allowed in args:
            if value == allowed and type(value) is type(allowed):
                return allowed
        raise _mismatch(tp, value, where)
    if tp is _NONE:
        if value is None:
            return None
        raise _mismatch(tp, value, where)
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise _mismatch(tp, value, where)
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise _mismatch(tp, value, where)
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):  # PyYAML (YAML 1.1) reads ``1e-5`` as a string
            try:
                return float(value)
            except ValueError:
                pass
        raise _mismatch(tp, value, where)
    if tp is str:
        if isinstance(value, str):
            return value
        raise _mismatch(tp, value, where)
    if tp in (list, tuple) or origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise _mismatch(tp, value, where)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(f"{where}: expected {len(args)} items, got {len(value)}")
            item_types = list(args)
        else:
            item_types = [args[0] if args else Any] * len(value)
        items = [_coerce(t, v, f"{path}[{i}]") for i, (t, v) in enumerate(zip(item_types, value))]
        return tuple(items) if (origin or tp) is tuple else items
    if tp is dict or origin is dict:
        if not isinstance(value, Mapping):
            raise _mismatch(tp, value, where)
        key_tp, val_tp = args if args else (Any, Any)
        return {
            _coerce(key_tp, k, f"{where} (key {k!r})"): _coerce(val_tp, v, _join(path, k))
            for k, v in value.items()
        }
    raise TypeError(f"{where}: unsupported annotation {tp!r}")


def from_dict(cls: type[T], d: Any, *, path: str = "", base: T | None = None) -> T:
    """Build dataclass ``cls`` from mapping ``d``, checking types; absent keys come from ``base`` or field defaults.

    ``path`` is the dotted location of ``d`` (for error messages). ``__post_init__`` ValueErrors become
    ConfigErrors prefixed with ``path``.
    """
    if not isinstance(d, Mapping):
        raise ConfigError(f"{path or '<root>'}: expected a mapping for {cls.__name__}, got {_show(d)}")
    fields = _init_fields(cls)
    hints = get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for key, value in d.items():
        if key not in fields:
            raise _unknown_key(cls, key, path)
        default = getattr(base, key) if base is not None else _field_default(fields[key])
        kwargs[key] = _coerce(hints[key], value, _join(path, key), default)
    for name, f in fields.items():
        if name in kwargs:
            continue
        if base is not None:
            kwargs[name] = copy.deepcopy(getattr(base, name))
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"{_join(path, name)}: missing required value")
    for name, f in fields.items():
        _check_domain(f, kwargs.get(name, _field_default(f)), _join(path, name))
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except ValueError as e:
        message = str(e)
        named = not path or message.startswith((f"{path}.", f"{path}:"))
        raise ConfigError(message if named else f"{path}: {message}") from e


# --------------------------------------------------------------------------- loading


BASE_KEY = "base"


def _merge(base: dict, over: dict) -> dict:
    """``over`` on top of ``base``: mappings merge key by key, anything else replaces."""
    out = dict(base)
    for key, value in over.items():
        out[key] = _merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def _read_config_file(path: str, seen: tuple[str, ...] = ()) -> dict:
    """A YAML config with its ``base:`` chain resolved (a path relative to the file that names it)."""
    data = _read_yaml(path)
    if BASE_KEY not in data:
        return data
    base = data.pop(BASE_KEY)
    if not isinstance(base, str) or not base:
        raise ConfigError(f"--config {path}: {BASE_KEY}: expected a path to a YAML file, got {_show(base)}")
    base_path = os.path.normpath(os.path.join(os.path.dirname(path), base))
    chain = seen + (os.path.realpath(path),)
    if os.path.realpath(base_path) in chain:
        raise ConfigError(f"--config {path}: {BASE_KEY}: {base} makes a cycle")
    return _merge(_read_config_file(base_path, chain), data)


def _read_yaml(path: str) -> dict:
    where = f"--config {path}"
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{where}: file not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{where}: is a directory, expected a YAML file") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{where}: not a UTF-8 text file") from None
    except OSError as e:
        raise ConfigError(f"{where}: cannot read ({e.strerror})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise ConfigError(f"{where}: invalid YAML{at}: {problem}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: top level must be a mapping of keys, got {type(data).__name__}")
    return data


def _parse_argv(argv: Iterable[str]) -> tuple[str | None, list[tuple[str, str]]]:
    """Split argv into the ``--config`` file (or None) and ``(dotted_key, raw_value)`` overrides."""
    args = list(argv)
    config: str | None = None
    overrides: list[tuple[str, str]] = []
    i = 0
    while i < len(args):
        arg = args[i]
        if arg == "--config" or arg.startswith("--config="):
            if config is not None:
                raise ConfigError("--config: given more than once")
            if arg == "--config":
                if i + 1 >= len(args):
                    raise ConfigError("--config: missing file argument")
                i += 1
                config = args[i]
            else:
                config = arg.split("=", 1)[1]
            if not config:
                raise ConfigError("--config: missing file argument")
        else:
            key, sep, raw = arg.partition("=")
            parts = key.split(".")
            if not sep or key.startswith("-") or any(not p or p != p.strip() for p in parts):
                raise ConfigError(
                    f"{arg}: expected a key=value override (e.g. optim.lr=1e-4) or --config FILE"
                )
            overrides.append((key, raw))
        i += 1
    return config, overrides


def _parse_value(key: str, raw: str, target: Any) -> Any:
    """YAML-parse an override; for text fields an unquoted scalar stays text (``name=2024``, ``mode=on``)."""
    try:
        value = yaml.safe_load(raw)
    except yaml.YAMLError as e:
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise ConfigError(f"{key}: cannot parse value {raw!r} ({problem})") from None
    inner = _strip_optional(target)
    text = inner is str or (get_origin(inner) is Literal and all(isinstance(a, str) for a in get_args(inner)))
    if text and isinstance(value, (bool, int, float)):
        return raw
    if target is str and value is None:  # a plain str field cannot be null: ``name=null`` is the text
        return raw
    return value


def _apply_override(cls: type, tree: dict, key: str, raw: str) -> None:
    """Set dotted ``key`` in the raw config ``tree``, creating parents, validating the path against ``cls``.

    A ``dict`` field that the tree does not mention yet starts from its default, so ``weights.x=1``
    adds to the default entries instead of replacing them.
    """
    parts = key.split(".")
    node, tp, base = tree, cls, None
    for i, name in enumerate(parts):
        path = ".".join(parts[: i + 1])
        if dataclasses.is_dataclass(tp):
            fields = _init_fields(tp)
            if name not in fields:
                raise _unknown_key(tp, name, ".".join(parts[:i]))
            child_tp = get_type_hints(tp)[name]
            child_base = getattr(base, name) if base is not None else _field_default(fields[name])
        else:  # dict[K, V]: the node was seeded with its defaults already
            args = get_args(tp)
            child_tp, child_base = (args[1] if args else Any), None
        if i == len(parts) - 1:
            node[name] = _parse_value(key, raw, child_tp)
            return
        inner = _strip_optional(child_tp)
        if dataclasses.is_dataclass(inner):
            seed = {}
            child_base = child_base if isinstance(child_base, inner) else None
        elif inner is dict or get_origin(inner) is dict:
            seed = to_dict(child_base) if isinstance(child_base, dict) else {}
        else:
            raise ConfigError(f"{path}: is {_type_name(child_tp)}, has no sub-key to set in {key}")
        child = node.get(name)
        if child is None:
            child = node[name] = seed
        elif not isinstance(child, dict):
            raise ConfigError(f"{path}: cannot set {key}, current value {_show(child)} is not a mapping")
        node, tp, base = child, inner, child_base


def load_config(cls: type[T], argv: Iterable[str]) -> T:
    """Build ``cls`` from ``["--config", FILE, "a.b=1", ...]``: defaults <- YAML file <- overrides."""
    config, overrides = _parse_argv(argv)
    tree = _read_config_file(config) if config is not None else {}
    for key, raw in overrides:
        _apply_override(cls, tree, key, raw)
    return from_dict(cls, tree)


# --------------------------------------------------------------------------- output


def to_dict(cfg: Any) -> Any:
    """Plain nested dicts/lists of a config (tuples become lists; only ``init`` fields are kept)."""
    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        return {name: to_dict(getattr(cfg, name)) for name in _init_fields(type(cfg))}
    if isinstance(cfg, (list, tuple)):
        return [to_dict(v) for v in cfg]
    if isinstance(cfg, Mapping):
        return {k: to_dict(v) for k, v in cfg.items()}
    return cfg


def yaml_text(cfg: Any) -> str:
    """The resolved config as YAML text (loadable again with ``load_config``)."""
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)


def dump_yaml(cfg: Any, path: str | Path) -> None:
    """Write the resolved config as YAML (loadable again with ``load_config``); creates parent dirs."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml_text(cfg), encoding="utf-8")


def config_hash(cfg: Any, *, exclude: Iterable[str] = ()) -> str:
    """Short stable hex digest of the config, ignoring the dotted paths in ``exclude`` (absent ones are skipped)."""
    if isinstance(exclude, str):
        raise TypeError("exclude must be a collection of dotted paths, not a single string")
    d = to_dict(cfg)
    for dotted in exclude:
        *parents, leaf = dotted.split(".")
        node = d
        for p in parents:
            node = node.get(p) if isinstance(node, dict) else None
        if isinstance(node, dict):
            node.pop(leaf, None)
    canonical = json.dumps(d, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canonical.encode()).hexdigest()[:16]


def field_help(cls: type, *, defaults: bool = False) -> dict[str, str]:
    """Dotted path -> ``metadata["help"]`` ("" when absent) for every field, nested dataclasses included; with
    ``defaults``, each leaf's text ends with ``(default: VALUE)``, the value as YAML would write it."""
    out: dict[str, str] = {}

    def walk(tp: type, prefix: str) -> None:
        hints = get_type_hints(tp)
        for name, f in _init_fields(tp).items():
            path = _join(prefix, name)
            text = f.metadata.get("help", "")
            inner = _strip_optional(hints[name])
            nested = dataclasses.is_dataclass(inner)
            if defaults and not nested:
                value = _field_default(f)
                shown = yaml.safe_dump(_plain(value), default_flow_style=True, width=10**6).strip()
                shown = shown.removesuffix("\n...").strip()
                text = f"{text} (default: {shown})" if text else f"(default: {shown})"
            out[path] = text
            if nested:
                walk(inner, path)

    walk(cls, "")
    return out


def _plain(value: Any) -> Any:
    """A default as plain YAML data (tuples as lists)."""
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value
