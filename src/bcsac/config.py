"""Typed configuration: frozen dataclasses, loadable from TOML, overridable, hashed into manifests.

Every config class is a frozen dataclass whose fields each carry a docstring (the attribute
docstring right below the field). :func:`load` reads a TOML table into one, :func:`replace_from`
applies ``key=value`` overrides (as the CLI's ``--set`` gives them), :func:`resolve` layers the
sources in the CLI's order (defaults < TOML < ``--set`` < explicit flags), and :func:`config_hash`
is the stable hash that every manifest records. Bad names and values raise
:class:`bcsac.errors.ConfigError`.
"""

from __future__ import annotations

import ast
import contextlib
import dataclasses
import hashlib
import inspect
import json
import sys
from pathlib import Path
from typing import Any, TypeVar

from bcsac.errors import ConfigError, NotFoundError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

C = TypeVar("C")


def to_dict(cfg: Any) -> dict[str, Any]:
    """Plain-JSON view of a (possibly nested) config dataclass."""
    return json.loads(json.dumps(dataclasses.asdict(cfg), sort_keys=True, default=list))


def config_hash(cfg: Any) -> str:
    """SHA-256 (first 16 hex digits) of the canonical JSON of ``cfg`` (a config dataclass, or
    a plain mapping such as one stage's share of a config); stable across runs."""
    data = cfg if isinstance(cfg, dict) else to_dict(cfg)
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), default=list)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


_BOOLS = {"true": True, "1": True, "yes": True, "false": False, "0": False, "no": False}


def _parse_bool(name: str, text: str) -> bool:
    """``--set flag=false`` (TOML's spelling), ``False``, ``0``, ``no``, ... -> a bool."""
    try:
        return _BOOLS[text.strip().lower()]
    except KeyError:
        raise ConfigError(f"{name} must be true or false, not {text!r}") from None


def _default(f: dataclasses.Field[Any]) -> Any:
    """A field's default value (from its default factory when it has one)."""
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return f.default


def _field(cls: type, name: str) -> dataclasses.Field[Any]:
    """Field ``name`` of config ``cls``; ConfigError naming the known fields if it has none."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    if name not in fields:
        known = ", ".join(sorted(fields))
        raise ConfigError(f"{cls.__name__} has no field {name!r}; known fields: {known}")
    return fields[name]


def _coerce(cls: type, name: str, value: Any) -> Any:
    current_default = _default(_field(cls, name))
    if isinstance(current_default, bool) and isinstance(value, str):
        return _parse_bool(name, value)
    if isinstance(value, str) and not isinstance(current_default, str):
        with contextlib.suppress(ValueError, SyntaxError):
            value = ast.literal_eval(value)
    if dataclasses.is_dataclass(current_default) and isinstance(value, dict):
        return from_mapping(type(current_default), value)  # a nested table, or --set f={...}
    if isinstance(current_default, float) and isinstance(value, int):
        value = float(value)
    if isinstance(current_default, tuple) and isinstance(value, list):
        value = tuple(value)
    return value


def from_mapping(cls: type[C], data: dict[str, Any]) -> C:
    """Build ``cls`` from a mapping, checking names and coercing simple types."""
    kwargs = {k: _coerce(cls, k, v) for k, v in data.items()}
    return cls(**kwargs)


def load(cls: type[C], path: Path | None, table: str | None = None) -> C:
    """Read ``cls`` from a TOML file (optionally one ``[table]``); defaults if ``path`` is None.

    A field of ``cls`` that is itself a config starts from the file's top-level table of the
    same name, when there is one, and its nested table (``[table.field]``) wins over that field
    by field: one ``[sim]`` table serves ``bcsac simulate`` and ``bcsac train`` alike."""
    if path is None:
        return cls()
    if not Path(path).is_file():
        raise NotFoundError(f"config file {path} does not exist")
    try:
        doc = tomllib.loads(Path(path).read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path} is not valid TOML: {exc}") from exc
    if table is None:
        return from_mapping(cls, doc)
    data = dict(doc.get(table, {}))
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        shared = doc.get(f.name) if f.name != table else None
        if isinstance(shared, dict) and dataclasses.is_dataclass(_default(f)):
            data[f.name] = {**shared, **data.get(f.name, {})}
    return from_mapping(cls, data)


def replace_from(cfg: C, overrides: list[str] | None) -> C:
    """Apply ``["field=value", ...]`` overrides to a config dataclass, in order. A dotted field
    (``reward.collision_weight=2``, ``network.encoder.d_model=64``) sets a nested config's."""
    for item in overrides or []:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not of the form field=value")
        key, value = (part.strip() for part in item.split("=", 1))
        head, _, rest = key.partition(".")
        if rest:
            _field(type(cfg), head)
            if not dataclasses.is_dataclass(getattr(cfg, head)):
                raise ConfigError(f"{key!r}: {type(cfg).__name__}.{head} has no fields")
            new = replace_from(getattr(cfg, head), [f"{rest}={value}"])
        else:
            new = _coerce(type(cfg), key, value)
        cfg = dataclasses.replace(cfg, **{head: new})  # type: ignore[type-var]
    return cfg


def resolve(
    cls: type[C],
    path: Path | None,
    table: str | None,
    overrides: list[str] | None = None,
    flags: dict[str, Any] | None = None,
) -> C:
    """``cls`` with each source applied over the one before: the defaults, the TOML ``[table]``
    of ``path``, the ``--set`` ``overrides``, then ``flags`` (field -> value). A flag whose value
    is None was not given and leaves the field as the sources before it set it."""
    cfg = replace_from(load(cls, path, table), overrides)
    given = {k: _coerce(cls, k, v) for k, v in (flags or {}).items() if v is not None}
    return dataclasses.replace(cfg, **given) if given else cfg  # type: ignore[type-var]


def field_docs(cls: type) -> dict[str, str]:
    """The attribute docstring of each field of a config dataclass (for ``--help`` and docs)."""
    source = inspect.getsource(cls)
    tree = ast.parse(source.lstrip() if source[0].isspace() else source)
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for prev, node in zip(body, body[1:], strict=False):
        if (
            isinstance(prev, ast.AnnAssign)
            and isinstance(prev.target, ast.Name)
            and isinstance(node, ast.Expr)
            and isinstance(node.value, ast.Constant)
            and isinstance(node.value.value, str)
        ):
            docs[prev.target.id] = inspect.cleandoc(node.value.value)
    return docs
