"""Typed experiment configs: YAML in, a validated dataclass out.

An experiment declares its settings as a ``@dataclass Config`` with typed fields and defaults.
`from_dict()` checks a plain mapping (parsed YAML) against it: an unknown key, a value of the
wrong type or a missing required field raises `ConfigError` (a ``ValueError``) whose
message names the key as a dotted path (``net.width``, ``seeds[2]``) and the expected type.

Supported annotations: ``int``, ``float`` (an int is accepted and converted), ``bool``, ``str``,
``None``, ``Optional[X]`` / ``X | None`` and other unions, ``list[X]``, ``tuple[X, ...]``,
``tuple[X, Y]``, ``dict[K, V]``, ``Literal[...]``, ``Any`` and nested dataclasses (given as
mappings). ``bool`` is never accepted where a number is expected, nor a number where a string is.

Command-line overrides ``key=value`` (dotted keys for nested configs, the value parsed as YAML)
are applied to the mapping before validation by `apply_overrides()`.

YAML is read with `load_yaml()` / `parse_yaml()`: PyYAML's safe loader, except that a
repeated key is an error and ``1e-3`` is a float (plain YAML 1.1 reads it as a string).
"""

from __future__ import annotations

import dataclasses
import difflib
import os
import re
import types
import typing
from collections.abc import Mapping, Sequence
from typing import Any, Literal, TypeVar, Union

import yaml

__all__ = [
    "ConfigError",
    "apply_overrides",
    "diff_dicts",
    "dump_yaml",
    "from_dict",
    "load_yaml",
    "parse_overrides",
    "parse_yaml",
    "to_dict",
]

T = TypeVar("T")


class ConfigError(ValueError):
    """A config or override does not match the experiment's Config dataclass."""


class _Loader(yaml.SafeLoader):
    """Safe loader that rejects repeated keys and reads ``1e-3`` as a float."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
        seen: set = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            if key in seen:
                line = key_node.start_mark.line + 1
                raise ConfigError(f"repeated key {key!r} in YAML at line {line}")
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


_FLOAT_RE = re.compile(
    r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
    |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
    |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
    |[-+]?\.(?:inf|Inf|INF)
    |\.(?:nan|NaN|NAN))$""",
    re.X,
)
_Loader.yaml_implicit_resolvers = {
    key: [(tag, regexp) for tag, regexp in resolvers if tag != "tag:yaml.org,2002:float"]
    for key, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
_Loader.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT_RE, list("-+0123456789."))


class _Dumper(yaml.SafeDumper):
    """Safe dumper with the loader's resolvers, so a str like ``"1e-3"`` is written quoted."""


_Dumper.yaml_implicit_resolvers = _Loader.yaml_implicit_resolvers


def parse_yaml(text: str) -> Any:
    """Parses YAML text with the strict loader of this module.

    Args:
        text: YAML source.

    Returns:
        The parsed object (``None`` for empty text).

    Raises:
        ConfigError: on a YAML syntax error or a repeated key.
    """
    try:
        return yaml.load(text, Loader=_Loader)  # noqa: S506 - _Loader derives from SafeLoader
    except yaml.YAMLError as e:
        raise ConfigError(f"invalid YAML: {e}") from e


def load_yaml(path: str | os.PathLike) -> dict[str, Any]:
    """Reads a YAML file whose top level is a mapping.

    Args:
        path: file to read.

    Returns:
        The mapping (empty for an empty file).

    Raises:
        ConfigError: if the path is a directory, the file is not UTF-8 text or not valid YAML,
            or its top level is not a mapping.
        FileNotFoundError: if there is no such file.
    """
    if os.path.isdir(path):
        raise ConfigError(f"{os.fspath(path)}: is a directory, not a YAML file")
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except UnicodeDecodeError as e:
        raise ConfigError(f"{os.fspath(path)}: not UTF-8 text ({e})") from e
    try:
        data = parse_yaml(text)
    except ConfigError as e:
        raise ConfigError(f"{os.fspath(path)}: {e}") from e
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(
            f"{os.fspath(path)}: top level must be a mapping of keys to values, "
            f"got {type(data).__name__}"
        )
    return data


def dump_yaml(data: Mapping[str, Any]) -> str:
    """Writes a plain mapping as YAML, keeping the key order.

    Args:
        data: mapping of YAML-safe values (see `to_dict()`).

    Returns:
        The YAML text.
    """
    return yaml.dump(
        dict(data), Dumper=_Dumper, sort_keys=False, default_flow_style=None, allow_unicode=True
    )


def type_name(tp: Any) -> str:
    """Readable name of a type annotation, e.g. ``list[int]`` or ``float | None``."""
    if tp is type(None) or tp is None:
        return "None"
    if tp is Any:
        return "Any"
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if origin in (Union, types.UnionType):
        return " | ".join(type_name(a) for a in args)
    if origin is not None:
        base = getattr(origin, "__name__", str(origin))
        if not args:
            return base
        inner = ", ".join("..." if a is Ellipsis else type_name(a) for a in args)
        return f"{base}[{inner}]"
    return getattr(tp, "__name__", str(tp).replace("typing.", ""))


def _show(value: Any) -> str:
    text = repr(value)
    if len(text) > 60:
        text = text[:57] + "..."
    return f"{type(value).__name__} {text}"


def _where(path: str) -> str:
    return f"config key {path!r}" if path else "config"


def _check(value: Any, tp: Any, path: str) -> Any:
    """Validates ``value`` against annotation ``tp``; returns it converted (floats, tuples)."""
    if tp is Any or tp is object:
        return value
    if tp is None or tp is type(None):
        if value is None:
            return None
        raise ConfigError(f"{_where(path)}: expected None, got {_show(value)}")
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if isinstance(value, tp):
            return value
        if isinstance(value, Mapping):
            return from_dict(tp, value, path=path)
        raise ConfigError(
            f"{_where(path)}: expected a mapping for {tp.__name__} "
            f"(keys: {', '.join(_field_names(tp))}), got {_show(value)}"
        )
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is Literal:
        for allowed in args:
            if type(value) is type(allowed) and value == allowed:
                return value
        raise ConfigError(f"{_where(path)}: expected {type_name(tp)}, got {_show(value)}")
    if origin in (Union, types.UnionType):
        options = [a for a in args if a is not type(None)]
        if value is None and len(options) < len(args):
            return None
        if len(options) == 1:
            inner = options[0]
            if dataclasses.is_dataclass(inner) or typing.get_origin(inner) is not None:
                return _check(value, inner, path)  # its errors name the nested key
            try:
                return _check(value, inner, path)
            except ConfigError:
                raise ConfigError(
                    f"{_where(path)}: expected {type_name(tp)}, got {_show(value)}"
                ) from None
        for option in options:
            try:
                return _check(value, option, path)
            except ConfigError:
                continue
        raise ConfigError(f"{_where(path)}: expected {type_name(tp)}, got {_show(value)}")
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{_where(path)}: expected bool, got {_show(value)}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ConfigError(f"{_where(path)}: expected int, got {_show(value)}")
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise ConfigError(f"{_where(path)}: expected float, got {_show(value)}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise ConfigError(
            f"{_where(path)}: expected str, got {_show(value)} (quote it in YAML to make it a str)"
        )
    if tp is list or origin is list or origin is Sequence:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{_where(path)}: expected {type_name(tp)}, got {_show(value)}")
        item = args[0] if args else Any
        return [_check(v, item, f"{path}[{i}]") for i, v in enumerate(value)]
    if tp is tuple or origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{_where(path)}: expected {type_name(tp)}, got {_show(value)}")
        if not args:
            return tuple(value)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_check(v, args[0], f"{path}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(
                f"{_where(path)}: expected {type_name(tp)} with {len(args)} items, "
                f"got {len(value)} items"
            )
        return tuple(
            _check(v, a, f"{path}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True))
        )
    if tp is dict or origin is dict or origin is Mapping:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{_where(path)}: expected {type_name(tp)}, got {_show(value)}")
        key_tp, val_tp = args if args else (Any, Any)
        out = {}
        for k, v in value.items():
            sub = f"{path}.{k}" if path else str(k)
            _check(k, key_tp, f"{sub} (the key)")
            out[k] = _check(v, val_tp, sub)
        return out
    raise TypeError(
        f"{_where(path)}: unsupported annotation {tp!r}; use int, float, bool, str, Optional, "
        "list, tuple, dict, Literal or a dataclass"
    )


def _field_names(cls: type) -> list[str]:
    return [f.name for f in dataclasses.fields(cls) if f.init]


def from_dict(cls: type[T], data: Mapping[str, Any], *, path: str = "") -> T:
    """Builds a Config dataclass from a mapping, checking every key and type.

    Args:
        cls: the dataclass (its annotations may be strings, as with
            ``from __future__ import annotations``).
        data: the mapping, e.g. parsed YAML. Keys that are missing take the field's default.
        path: dotted prefix used in error messages (for nested configs).

    Returns:
        An instance of ``cls`` with ints converted to floats for float fields and lists to tuples
        for tuple fields.

    Raises:
        ConfigError: for an unknown key, a wrong type, a missing required field, or a
            ``ValueError`` raised by the dataclass's ``__post_init__`` (re-raised naming ``path``).
    """
    if not (dataclasses.is_dataclass(cls) and isinstance(cls, type)):
        raise TypeError(f"from_dict needs a dataclass type, got {cls!r}")
    if not isinstance(data, Mapping):
        raise ConfigError(
            f"{_where(path)}: expected a mapping for {cls.__name__}, got {_show(data)}"
        )
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for key in data:
        if key not in fields:
            dotted = f"{path}.{key}" if path else str(key)
            close = difflib.get_close_matches(str(key), list(fields), n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ConfigError(
                f"unknown config key {dotted!r}{hint} ({cls.__name__} has: {', '.join(fields)})"
            )
    kwargs = {}
    for name, f in fields.items():
        dotted = f"{path}.{name}" if path else name
        if name in data:
            kwargs[name] = _check(data[name], hints[name], dotted)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(
                f"missing required config key {dotted!r} (expected {type_name(hints[name])})"
            )
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except ValueError as e:
        raise ConfigError(f"config key {path!r}: {e}" if path else str(e)) from e


def to_dict(cfg: Any) -> dict[str, Any]:
    """Turns a Config dataclass into plain YAML-safe data (tuples become lists).

    Args:
        cfg: a dataclass instance.

    Returns:
        A mapping with one entry per field, in field order; ``from_dict(type(cfg), to_dict(cfg))``
        equals ``cfg``.
    """

    def plain(v: Any) -> Any:
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        return v

    if not dataclasses.is_dataclass(cfg) or isinstance(cfg, type):
        raise TypeError(f"to_dict needs a dataclass instance, got {cfg!r}")
    return plain(dataclasses.asdict(cfg))


def parse_overrides(overrides: Sequence[str]) -> list[tuple[str, Any]]:
    """Parses ``key=value`` strings; values are read as YAML (``3``, ``[1, 2]``, ``a``).

    Args:
        overrides: strings such as ``"net.width=64"``, ``"seeds=[0,1,2]"``, ``"name=run a"``.
            An empty value (``"key="``) is ``None``.

    Returns:
        ``(dotted_key, value)`` pairs in order.

    Raises:
        ConfigError: if an item has no ``=`` or an empty key, or its value is not valid YAML.
    """
    pairs = []
    for item in overrides:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(
                f"override {item!r} is not key=value (e.g. seeds=[0,1] or net.width=64)"
            )
        try:
            value = parse_yaml(text)
        except ConfigError as e:
            raise ConfigError(f"override {key!r}: value {text!r} is not valid YAML ({e})") from e
        pairs.append((key, value))
    return pairs


def _dataclass_of(tp: Any) -> type | None:
    """The dataclass inside ``tp`` (itself, or the one member of ``Optional[...]``), else None."""
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return tp
    if typing.get_origin(tp) in (Union, types.UnionType):
        found = [a for a in typing.get_args(tp) if dataclasses.is_dataclass(a)]
        if len(found) == 1:
            return found[0]
    return None


def _is_mapping_type(tp: Any) -> bool:
    return tp is dict or typing.get_origin(tp) in (dict, Mapping)


def apply_overrides(data: Mapping[str, Any], overrides: Sequence[str], cls: type) -> dict[str, Any]:
    """Applies ``key=value`` overrides to a raw config mapping (before `from_dict()`).

    A dotted key walks into nested dataclass fields (creating the nested mapping if the YAML had
    none or ``null``) or into ``dict`` fields, where it sets one entry. The types of the values
    are checked afterwards by `from_dict()`, which names the same dotted key.

    Args:
        data: the mapping from the YAML file (not modified).
        overrides: ``key=value`` strings, see `parse_overrides()`.
        cls: the experiment's Config dataclass, used to check the keys.

    Returns:
        A new mapping with the overrides applied.

    Raises:
        ConfigError: for a malformed override, a key that is no field of ``cls`` (or of the nested
            dataclass), or a dotted key that walks into a field that is neither a dataclass nor
            a dict.
    """
    result = _deepcopy(data)
    for key, value in parse_overrides(overrides):
        parts = key.split(".")
        if any(not p for p in parts):
            raise ConfigError(f"override key {key!r} has an empty part")
        node: dict = result
        node_cls: type | None = cls
        for depth, part in enumerate(parts):
            last = depth == len(parts) - 1
            done = ".".join(parts[: depth + 1])
            child_tp: Any = Any
            if node_cls is not None:
                hints = typing.get_type_hints(node_cls)
                names = _field_names(node_cls)
                if part not in names:
                    close = difflib.get_close_matches(part, names, n=1)
                    hint = f"; did you mean {close[0]!r}?" if close else ""
                    where = "" if done == key else f": {done!r} is not a field"
                    raise ConfigError(
                        f"unknown override key {key!r}{where}{hint} "
                        f"({node_cls.__name__} has: {', '.join(names)})"
                    )
                child_tp = hints[part]
            if last:
                node[part] = value
                break
            child_cls = _dataclass_of(child_tp) if node_cls is not None else None
            if node_cls is not None and child_cls is None and not _is_mapping_type(child_tp):
                raise ConfigError(
                    f"override key {key!r}: {done!r} is {type_name(child_tp)}, not a nested config;"
                    f" set it whole, e.g. {done}=..."
                )
            child = node.get(part)
            if child is None:
                child = node[part] = {}
            elif not isinstance(child, dict):
                raise ConfigError(
                    f"override key {key!r}: {done!r} holds {_show(child)}, not a mapping"
                )
            node, node_cls = child, child_cls
    return result


def _deepcopy(v: Any) -> Any:
    if isinstance(v, Mapping):
        return {k: _deepcopy(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_deepcopy(x) for x in v]
    return v


def diff_dicts(old: Any, new: Any, path: str = "") -> list[str]:
    """Dotted keys at which two plain data trees differ.

    Args:
        old: first tree (mappings, lists, scalars).
        new: second tree.
        path: prefix for the returned keys.

    Returns:
        Sorted dotted keys (``""`` for the root) whose values differ, e.g.
        ``["n_iters", "net.width"]``.
    """
    if isinstance(old, Mapping) and isinstance(new, Mapping):
        out: list[str] = []
        for k in sorted(set(old) | set(new), key=str):
            sub = f"{path}.{k}" if path else str(k)
            if k not in old or k not in new:
                out.append(sub)
            else:
                out.extend(diff_dicts(old[k], new[k], sub))
        return out
    numbers = (int, float)
    both_numbers = all(isinstance(v, numbers) and not isinstance(v, bool) for v in (old, new))
    if type(old) is not type(new) and not both_numbers:
        return [path]
    return [] if old == new else [path]
