"""Typed, validated dataclass configs that round-trip through JSON.

Every concern has its own dataclass (``PolicyConfig`` in ``robobert.policy.configuration``,
``DataConfig`` in ``robobert.data.config``, ``TrainConfig`` in ``robobert.train.config``, ...).
They all derive from :class:`Config`, which gives them ``to_dict``/``from_dict``/``save``/``load``
with nested dataclasses, tuples and type checks, and calls ``validate()`` after construction.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from pathlib import Path
from typing import Any, ClassVar, TypeVar

T = TypeVar("T", bound="Config")

#: The training stages of the recipe (docs/train.md): the paper's two stages and the one-stage ablation.
STAGES = ("stage1", "stage2", "direct")


class ConfigError(ValueError):
    """A configuration value is missing, of the wrong type or out of range."""


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Convert a JSON value ``value`` into the annotated type ``tp`` (recursively), or raise."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, where)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(f"{where}: {value!r} matches none of {tp}: {errors}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{where}: {value!r} is not one of {list(args)}")
        return value
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping for {tp.__name__}, got {type(value).__name__}")
        return tp.from_dict(value, _where=where) if issubclass(tp, Config) else tp(**value)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {type(value).__name__}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(f"{where}: expected {len(args)} items, got {len(value)}")
            return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        item = args[0] if args else Any
        out = [_coerce(v, item, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {type(value).__name__}")
        kt, vt = args if args else (Any, Any)
        return {_coerce(k, kt, where): _coerce(v, vt, f"{where}.{k}") for k, v in value.items()}
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    return value


def _jsonable(value: Any) -> Any:
    if dataclasses.is_dataclass(value):
        return {f.name: _jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, Path):
        return str(value)
    return value


def _upgrade(data: dict[str, Any], legacy: dict[str, str | None]) -> dict[str, Any]:
    """``data`` with the keys of ``legacy`` (old name -> new name or None) renamed or dropped; a value saved
    under the new name wins over one under the old."""
    if not legacy or not legacy.keys() & data.keys():
        return data
    out = {k: v for k, v in data.items() if k not in legacy}
    for old, new in legacy.items():
        if old in data and new is not None:
            out.setdefault(new, data[old])
    return out


@dataclasses.dataclass
class Config:
    """Base of every config: JSON round trip, type checks and a ``validate()`` hook."""

    #: Keys that files saved by older versions hold and this class no longer has: ``{old: new}``, ``new``
    #: the field's name now, or None where the value now comes from elsewhere (dropped on reading).
    #: :meth:`from_dict` maps them, so an old saved config still loads (and its run still resumes).
    LEGACY_FIELDS: ClassVar[dict[str, str | None]] = {}
    #: Fields added after files were saved, whose default differs from what those older files ran with:
    #: ``{field: value}``, the value :meth:`from_dict` gives a field the saved data does not hold.
    LEGACY_DEFAULTS: ClassVar[dict[str, Any]] = {}

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise :class:`ConfigError` when a value is out of range. Subclasses extend this."""

    def to_dict(self) -> dict[str, Any]:
        return _jsonable(self)

    @classmethod
    def from_dict(cls: type[T], data: dict[str, Any], _where: str | None = None) -> T:
        where = _where or cls.__name__
        if not isinstance(data, dict):
            raise ConfigError(f"{where}: expected a mapping, got {type(data).__name__}")
        data = {**cls.LEGACY_DEFAULTS, **_upgrade(data, cls.LEGACY_FIELDS)}
        hints = typing.get_type_hints(cls)
        names = {f.name for f in dataclasses.fields(cls) if f.init}
        unknown = set(data) - names
        if unknown:
            raise ConfigError(f"{where}: unknown field(s) {sorted(unknown)}; known: {sorted(names)}")
        kwargs = {k: _coerce(v, hints[k], f"{where}.{k}") for k, v in data.items()}
        return cls(**kwargs)

    def replace(self: T, **changes: Any) -> T:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def save(self, path: str | Path) -> None:
        from robobert.files import atomic_write_json

        atomic_write_json(path, self.to_dict())

    @classmethod
    def load(cls: type[T], path: str | Path) -> T:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"config file not found: {path}")
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ConfigError(f"{path} is not valid JSON: {e}") from e
        return cls.from_dict(data, _where=path.name)


def int_list(text: str) -> tuple[int, ...]:
    """An argparse ``type`` for comma-separated integers ("32,64,128" -> (32, 64, 128)); a clear error otherwise."""
    import argparse

    try:
        values = tuple(int(c) for c in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of integers (e.g. 32,64,128)")
    return values


def require(cond: bool, message: str) -> None:
    """Raise :class:`ConfigError` with ``message`` unless ``cond``."""
    if not cond:
        raise ConfigError(message)


def require_image_size(name: str, size: Any) -> None:
    """``size`` must be a camera image size ``(height, width)``, each in [8, 1024]."""
    require(len(size) == 2 and all(8 <= int(v) <= 1024 for v in size),
            f"{name} must be (height, width) in [8, 1024], got {size}")
