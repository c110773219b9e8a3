"""Settings as data: one way to build a config dataclass from a dict, to apply ``--set`` overrides
and to read a named JSON config.

Every stage's config (DogmConfig, LssConfig, ForecastConfig and its sections, the baselines') is a
frozen dataclass of defaults owned by its stage; this module only loads them. An unknown key is an
error that names the key and the config it was given to, so a typo never silently keeps a default.
"""

from __future__ import annotations

import dataclasses
import json
import os
import types
import typing
from collections.abc import Iterable
from typing import Any, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A config (file, dict or ``--set``) names an unknown key or holds a value of the wrong kind."""


def field_names(cls: type) -> list[str]:
    return [f.name for f in dataclasses.fields(cls)]


def check_keys(d: dict, known: Iterable[str], where: str) -> None:
    """Raise :class:`ConfigError` naming the first unknown key of ``d`` and ``where`` it was given."""
    known = set(known)
    unknown = sorted(set(d) - known)
    if unknown:
        raise ConfigError(
            f"unknown key {unknown[0]!r} in {where}"
            + (f" (and {unknown[1:]})" if len(unknown) > 1 else "")
            + f"; known keys: {', '.join(sorted(known))}"
        )


def _is_tuple_field(cls: type, name: str) -> bool:
    try:
        hint = typing.get_type_hints(cls).get(name)
    except Exception:  # an annotation that cannot be evaluated: fall back to the default's type
        hint = None
    if hint is not None:
        return typing.get_origin(hint) is tuple or hint is tuple
    default = next(f.default for f in dataclasses.fields(cls) if f.name == name)
    return isinstance(default, tuple)


def from_dict(cls: type[T], d: dict[str, Any], where: str | None = None, ignore: Iterable[str] = ()) -> T:
    """``cls(**d)`` for a flat config dataclass, after checking the keys.

    JSON lists become tuples where the field is a tuple (JSON has no tuples).

    :param where: names the config in the error message (default: the class name).
    :param ignore: keys that may appear and are dropped (derived values a saved config also holds).
    """
    if not isinstance(d, dict):
        raise ConfigError(f"{where or cls.__name__} must be a JSON object, got {type(d).__name__}")
    ignore = set(ignore)
    check_keys(d, set(field_names(cls)) | ignore, where or cls.__name__)
    kw = {
        k: tuple(v) if isinstance(v, list) and _is_tuple_field(cls, k) else v
        for k, v in d.items()
        if k not in ignore
    }
    hints = _type_hints(cls)
    for key, value in kw.items():
        if key in hints and not _fits(value, hints[key]):
            raise ConfigError(
                f"{key!r} in {where or cls.__name__} must be {_describe(hints[key])}, got {value!r}"
            )
    try:
        return cls(**kw)
    except TypeError as exc:
        raise ConfigError(f"{where or cls.__name__}: {exc}") from exc


def _type_hints(cls: type) -> dict[str, Any]:
    try:
        return typing.get_type_hints(cls)
    except Exception:  # an annotation that cannot be evaluated here: no type check
        return {}


def _fits(value: Any, hint: Any) -> bool:
    """Whether a JSON value can be a field of type ``hint``: an integer is a float too, a bool is
    neither; a type this does not know (a dataclass, a dict of anything) is not checked here."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is Any:
        return True
    if origin in (typing.Union, types.UnionType):
        return any(_fits(value, a) for a in args)
    if hint is type(None):
        return value is None
    if origin is typing.Literal:
        return value in args
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if hint is str:
        return isinstance(value, str)
    if hint is tuple or origin is tuple:
        if not isinstance(value, tuple | list):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_fits(v, args[0]) for v in value)
        return not args or (len(args) == len(value) and all(_fits(v, a) for v, a in zip(value, args)))
    if hint is dict or origin is dict:
        return isinstance(value, dict)
    return True


def _describe(hint: Any) -> str:
    names = {bool: "true or false", int: "an integer", float: "a number", str: "a string", type(None): "null"}
    if hint in names:
        return names[hint]
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in typing.get_args(hint))
    return str(hint).replace("typing.", "")


def parse_value(text: str) -> Any:
    """A ``--set`` value: JSON (numbers, true/false, null, lists, objects), else the bare string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def parse_sets(items: Iterable[str] | None) -> dict[str, Any]:
    """``["a.b=1", "c=[2,3]"]`` -> ``{"a.b": 1, "c": [2, 3]}``."""
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set wants KEY=VALUE, got {item!r}")
        out[key.strip()] = parse_value(value)
    return out


def strip_prefix(overrides: dict[str, Any], prefix: str) -> dict[str, Any]:
    """Allow ``--set dogm.n_particles=..`` as well as ``--set n_particles=..`` on a DOGM stage."""
    p = prefix + "."
    return {k[len(p) :] if k.startswith(p) else k: v for k, v in overrides.items()}


def set_nested(doc: dict, overrides: dict[str, Any], where: str, open_sections: Iterable[str] = ()) -> dict:
    """A copy of the nested dict ``doc`` with every dotted ``key`` of ``overrides`` set.

    Every part of a key must exist in ``doc`` (else :class:`ConfigError` naming the key and
    ``where``), except at or below one of ``open_sections``: free-form dicts that their consumer
    checks (a baseline's own settings, the networks of a run).
    """
    out = json.loads(json.dumps(doc))
    opened = tuple(open_sections)

    def is_open(path: list[str]) -> bool:
        joined = ".".join(path)
        return any(joined == s or joined.startswith(s + ".") for s in opened)

    for key, value in overrides.items():
        parts = key.split(".")
        target = out
        for i, part in enumerate(parts[:-1]):
            if not isinstance(target.get(part), dict):
                if part not in target and is_open(parts[: i + 1]):
                    target[part] = {}
                else:
                    raise ConfigError(
                        f"unknown key {key!r} in {where} (no section {'.'.join(parts[: i + 1])!r})"
                    )
            target = target[part]
        if parts[-1] not in target and not is_open(parts[:-1]):
            raise ConfigError(f"unknown key {key!r} in {where}; known here: {', '.join(sorted(target))}")
        target[parts[-1]] = value
    return out


#: The repository's named configs (``configs/<name>.json``); a path works as well.
CONFIG_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs")


def config_path(name_or_path: str) -> str:
    """``configs/<name>.json`` for a bare name (``demo``, ``tiny``, ``paper``), else the path itself."""
    if os.path.isfile(name_or_path):
        return name_or_path
    named = os.path.join(CONFIG_DIR, f"{name_or_path.removesuffix('.json')}.json")
    if os.path.sep not in name_or_path and os.path.isfile(named):
        return named
    names = os.listdir(CONFIG_DIR) if os.path.isdir(CONFIG_DIR) else []
    known = sorted(n[:-5] for n in names if n.endswith(".json"))
    raise ConfigError(f"config {name_or_path!r} not found (a JSON file, or one of: {', '.join(known)})")


def load_json_config(name_or_path: str) -> dict:
    """The JSON object of a config file or named config; errors name the file."""
    path = config_path(name_or_path)
    try:
        with open(path) as f:
            doc = json.load(f)
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"cannot read config {path}: {exc}") from exc
    if not isinstance(doc, dict):
        raise ConfigError(f"config {path} must hold a JSON object")
    return doc
