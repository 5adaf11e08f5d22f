"""The config base every dexvla config dataclass derives from: JSON round trip, dotted overrides and
field-read tracking.

- ``to_dict(cfg)`` / ``from_dict(Class, data, where)``: nested dataclasses <-> plain JSON; an unknown or
  ill-typed key is an error naming its dotted path.
- ``apply_override(cfg, "trainer.lr=1e-4")``: set one field from the command line; the value is parsed
  as JSON when it can be (numbers, true/false, null, lists), else taken as a string, then checked
  against the field's type.
- ``track_reads()``: records every config field the code reads while the context is open, so a test can
  prove that no field is dead (declared but never consulted).
- ``field_docs(Class)`` / ``describe(cfg)``: each field's one-line doc, from the ``Args:`` block of its class's
  docstring (or of the nearest base class documenting it); ``format_fields(cfg)`` lists every field with its
  value and doc (``--print-config``, an Exp script's ``--help``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import inspect
import json
import re
import types
import typing
from typing import Any, Iterator, TypeVar, Union, get_args, get_origin, get_type_hints

T = TypeVar("T")
_READS: set[tuple[str, str]] | None = None


class Config:
    """Mixin for config dataclasses: reads of dataclass fields are recorded while tracking is on."""

    def __getattribute__(self, name: str) -> Any:
        if _READS is not None and not name.startswith("_"):
            cls = object.__getattribute__(self, "__class__")
            if name in getattr(cls, "__dataclass_fields__", ()):
                _READS.add((_owner(cls, name), name))
        return object.__getattribute__(self, name)


def _owner(cls: type, name: str) -> str:
    """The class in the MRO that declares field ``name`` last (where its default lives)."""
    for klass in cls.__mro__:
        if name in klass.__dict__.get("__annotations__", {}):
            return klass.__qualname__
    return cls.__qualname__


@contextlib.contextmanager
def track_reads() -> Iterator[set[tuple[str, str]]]:
    """Collect (declaring class, field) of every config field read inside the block."""
    global _READS
    outer, _READS = _READS, set()
    try:
        yield _READS
    finally:
        outer_reads, _READS = _READS, outer
        if outer is not None:
            outer.update(outer_reads)


@contextlib.contextmanager
def _untracked() -> Iterator[None]:
    global _READS
    saved, _READS = _READS, None
    try:
        yield
    finally:
        _READS = saved


def all_fields(cls: type, prefix: str = "") -> list[tuple[str, str, str]]:
    """(dotted path, declaring class, field name) of every leaf field of a config class, recursively
    through fields whose default is a config dataclass."""
    out = []
    hints = get_type_hints(cls)
    for f in dataclasses.fields(cls):
        kind = _dataclass_type(hints[f.name], f)
        path = f"{prefix}{f.name}"
        if kind is not None:
            out += all_fields(kind, path + ".")
        else:
            out.append((path, _owner(cls, f.name), f.name))
    return out


def _dataclass_type(hint: Any, f: dataclasses.Field) -> type | None:
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        if f.default_factory is not dataclasses.MISSING:  # the default instance may be a subclass
            with _untracked():
                return type(f.default_factory())
        return hint
    return None


def to_dict(cfg: Any) -> Any:
    """A config (nested dataclasses, lists, dicts, scalars) as plain JSON-able values."""
    with _untracked():
        return _to_plain(cfg)


def _to_plain(x: Any) -> Any:
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {f.name: _to_plain(getattr(x, f.name)) for f in dataclasses.fields(x)}
    if isinstance(x, (list, tuple)):
        return [_to_plain(v) for v in x]
    if isinstance(x, dict):
        return {str(k): _to_plain(v) for k, v in x.items()}
    return x


def from_dict(cls: type[T], data: Any, where: str = "config", base: T | None = None) -> T:
    """Build ``cls`` from ``data`` (as ``to_dict`` wrote it); fields absent from ``data`` keep ``base``'s
    values (or the class defaults). Unknown keys and wrong types raise ValueError naming the path."""
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected an object, got {type(data).__name__}")
    with _untracked():
        obj = base if base is not None else cls()
        hints = get_type_hints(type(obj))
        names = {f.name: f for f in dataclasses.fields(obj)}
        for key, val in data.items():
            path = f"{where}.{key}"
            if key not in names:
                raise ValueError(f"{path}: unknown field (known: {', '.join(sorted(names))})")
            current = getattr(obj, key)
            if dataclasses.is_dataclass(current):
                setattr(obj, key, from_dict(type(current), val, path, base=current))
            else:
                setattr(obj, key, coerce(hints[key], val, path))
        if hasattr(obj, "__post_init__"):
            obj.__post_init__()
    return obj


def coerce(hint: Any, val: Any, path: str) -> Any:
    """``val`` checked (and converted where lossless: int -> float, list -> tuple) against type ``hint``."""
    origin, args = get_origin(hint), get_args(hint)
    if hint is Any:
        return val
    if origin in (Union, types.UnionType):
        if val is None and type(None) in args:
            return None
        errors = []
        for arg in (a for a in args if a is not type(None)):
            try:
                return coerce(arg, val, path)
            except ValueError as e:
                errors.append(str(e))
        raise ValueError(errors[0] if errors else f"{path}: cannot be {val!r}")
    if origin is typing.Literal:
        if val not in args:
            raise ValueError(f"{path}: must be one of {list(args)}, got {val!r}")
        return val
    if origin in (list, tuple):
        if not isinstance(val, (list, tuple)):
            raise ValueError(f"{path}: expected a list, got {val!r}")
        item = args[0] if args else Any
        out = [coerce(item, v, f"{path}[{i}]") for i, v in enumerate(val)]
        return out if origin is list else tuple(out)
    if origin is dict:
        if not isinstance(val, dict):
            raise ValueError(f"{path}: expected an object, got {val!r}")
        return dict(val)
    if hint is bool:
        if not isinstance(val, bool):
            raise ValueError(f"{path}: expected true or false, got {val!r}")
        return val
    if hint is int:
        if isinstance(val, bool) or not isinstance(val, int):
            raise ValueError(f"{path}: expected an integer, got {val!r}")
        return val
    if hint is float:
        if isinstance(val, bool) or not isinstance(val, (int, float)):
            raise ValueError(f"{path}: expected a number, got {val!r}")
        return float(val)
    if hint is str:
        if not isinstance(val, str):
            raise ValueError(f"{path}: expected a string, got {val!r}")
        return val
    raise ValueError(f"{path}: unsupported field type {hint!r}")


def parse_value(text: str) -> Any:
    """A command-line value: JSON when it parses (1e-4, true, null, [1,2], "x"), else the raw string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def apply_override(cfg: Any, assignment: str) -> None:
    """Apply ``dotted.path=value`` to ``cfg`` in place; errors name the path and what it accepts."""
    if "=" not in assignment:
        raise ValueError(f"--set {assignment!r}: expected dotted.path=value")
    path, text = assignment.split("=", 1)
    parts = path.strip().split(".")
    obj = cfg
    with _untracked():
        for i, part in enumerate(parts[:-1]):
            obj = getattr(obj, part, None) if part in {f.name for f in dataclasses.fields(obj)} else None
            if not dataclasses.is_dataclass(obj):
                raise ValueError(f"--set {path}: {'.'.join(parts[:i + 1])} is not a config section")
        leaf = parts[-1]
        names = {f.name for f in dataclasses.fields(obj)} if dataclasses.is_dataclass(obj) else set()
        if leaf not in names:
            raise ValueError(f"--set {path}: unknown field {leaf!r} (known: {', '.join(sorted(names))})")
        if dataclasses.is_dataclass(getattr(obj, leaf)):
            raise ValueError(f"--set {path}: is a section; set one of its fields")
        value = parse_value(text)
        hint = get_type_hints(type(obj))[leaf]
        if hint is str and not isinstance(value, str):  # "--set x.name=123" means the string
            value = text
        setattr(obj, leaf, coerce(hint, value, f"--set {path}"))
        if hasattr(obj, "__post_init__"):
            obj.__post_init__()


_ARG_LINE = re.compile(r"(\w+)(?: \([^)]*\))?: (.*)")


def _args_block(doc: str | None) -> dict[str, str]:
    """name -> text of each entry of a Google-style ``Args:`` block (continuation lines joined)."""
    lines = inspect.cleandoc(doc or "").splitlines()
    if "Args:" not in [ln.strip() for ln in lines]:
        return {}
    out: dict[str, str] = {}
    indent, name = None, None
    for line in lines[[ln.strip() for ln in lines].index("Args:") + 1:]:
        if not line.strip():
            if name is not None:
                break
            continue
        depth = len(line) - len(line.lstrip())
        indent = depth if indent is None else indent
        if depth < indent:
            break
        m = _ARG_LINE.fullmatch(line.strip())
        if depth == indent and m:
            name = m.group(1)
            out[name] = m.group(2).strip()
        elif name is not None:
            out[name] += " " + line.strip()
    return out


def field_docs(cls: type) -> dict[str, str]:
    """field name -> its doc, for every field of dataclass ``cls`` that has one: its entry in the ``Args:`` block
    of the docstring of ``cls`` or of the nearest base class documenting it."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        docs.update(_args_block(klass.__dict__.get("__doc__")))
    return {f.name: docs[f.name] for f in dataclasses.fields(cls) if docs.get(f.name)}


def doc_summary(cls: type) -> str:
    """The first line of the docstring of ``cls`` or of its nearest base class with one (the signature that
    ``dataclass`` writes for a class without a docstring does not count)."""
    for klass in cls.__mro__:
        doc = klass.__dict__.get("__doc__")
        if doc and not doc.startswith(klass.__name__ + "("):
            return inspect.cleandoc(doc).splitlines()[0]
    return ""


def describe(cfg: Any, prefix: str = "") -> list[tuple[str, Any, str]]:
    """(dotted path, value as plain JSON, doc) of every leaf field of config ``cfg``, through its config sections
    (reading them is not tracked)."""
    out = []
    with _untracked():
        docs = field_docs(type(cfg))
        for f in dataclasses.fields(cfg):
            value = getattr(cfg, f.name)
            if dataclasses.is_dataclass(value):
                out += describe(value, f"{prefix}{f.name}.")
            else:
                out.append((f"{prefix}{f.name}", _to_plain(value), docs.get(f.name, "")))
    return out


def format_fields(cfg: Any, column: int = 44) -> str:
    """One line per leaf field of ``cfg``: ``path = value`` (JSON, as ``--set path=value`` takes it) and ``# doc``
    from ``column`` on."""
    lines = []
    for path, value, doc in describe(cfg):
        head = f"{path} = {json.dumps(value)}"
        lines.append(f"{head:<{column}}  # {doc}" if doc else head)
    return "\n".join(lines)
