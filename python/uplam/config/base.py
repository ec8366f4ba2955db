"""Base model for configuration: strict fields, YAML in and out, dotted overrides."""

from __future__ import annotations

import reprlib
from collections.abc import Iterable
from pathlib import Path
from types import NoneType
from typing import Annotated, Any, TypeVar, get_args, get_origin

import yaml
from pydantic import BaseModel, ConfigDict, ValidationError, ValidationInfo, field_validator

from uplam.io.atomic import atomic_write_text
from uplam.io.files import read_text_or_pipe

ModelT = TypeVar("ModelT", bound="ConfigModel")
# a configuration is a few kB of YAML: a larger file is no configuration (or a sparse file)
CONFIG_MAX_BYTES = 16 * 2**20


class ConfigError(ValueError):
    """A configuration file or override is malformed or fails validation."""


def _short_repr(value: Any) -> str:
    """repr cut to a few items and levels: YAML aliases share one object however often a
    document names it, and a full repr of 400 bytes of nested aliases runs to gigabytes."""
    short = reprlib.Repr()
    short.maxlevel, short.maxstring, short.maxother = 3, 80, 80
    short.maxlist = short.maxtuple = short.maxdict = short.maxset = 8
    text = short.repr(value)
    return text if len(text) <= 200 else text[:200] + "..."


def describe_validation_error(exc: ValidationError) -> str:
    """One line per failed field: ``section.key: message (got value)``."""
    lines = []
    for err in exc.errors(include_url=False):
        where = ".".join(str(part) for part in err["loc"]) or "(top level)"
        # at the top level the input is the whole document: not worth repeating
        shown = err["type"] != "missing" and bool(err["loc"])
        got = f" (got {_short_repr(err['input'])})" if shown else ""
        lines.append(f"{where}: {err['msg']}{got}")
    return "; ".join(lines)


class _UniqueKeyLoader(yaml.SafeLoader):
    """yaml.SafeLoader that refuses a key given twice in one mapping (YAML would keep the
    last one silently)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: set[Any] = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if not isinstance(key, str | int | float | bool | None):
                text = f"a key must be a name, got a {type(key).__name__}"
                raise yaml.constructor.ConstructorError(None, None, text, key_node.start_mark)
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f"key {key!r} is given twice", key_node.start_mark
                )
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


def _is_number_field(annotation: Any) -> bool:
    """int, float, or either of them or None."""
    numbers = ({int}, {float}, {int, NoneType}, {float, NoneType})
    return {annotation} in numbers or set(get_args(annotation)) in numbers


def _is_number_sequence(annotation: Any) -> bool:
    """A list or tuple of ints or floats (e.g. ``list[NonNegativeInt]``, ``tuple[float, ...]``)."""
    if get_origin(annotation) not in (list, tuple):
        return False
    items = [a for a in get_args(annotation) if a is not Ellipsis]
    plain = [get_args(a)[0] if get_origin(a) is Annotated else a for a in items]
    return bool(plain) and all(a in (int, float) for a in plain)


class ConfigModel(BaseModel):
    """Unknown keys are errors (a typo must not silently fall back to a default); numbers
    must be finite, and true / false are not numbers."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)

    @field_validator("*", mode="before")
    @classmethod
    def _no_booleans_as_numbers(cls, value: Any, info: ValidationInfo) -> Any:
        field = cls.model_fields.get(info.field_name or "")
        if field is None:
            return value
        if isinstance(value, bool) and _is_number_field(field.annotation):
            raise ValueError("expected a number, not a boolean")
        if (
            isinstance(value, list | tuple)
            and any(isinstance(v, bool) for v in value)
            and _is_number_sequence(field.annotation)
        ):
            raise ValueError("expected numbers, not booleans")
        return value

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False)

    def save_yaml(self, path: str | Path) -> None:
        atomic_write_text(Path(path), self.to_yaml())

    @classmethod
    def from_yaml(cls: type[ModelT], path: str | Path) -> ModelT:
        """The configuration in the YAML file ``path``: a regular file (symbolic links
        followed) or a pipe (``--config <(...)``) of at most :data:`CONFIG_MAX_BYTES`
        (16 MiB); a device, a folder or a larger file raises :class:`ConfigError` naming
        it."""
        p = Path(path)
        try:
            text = read_text_or_pipe(p, CONFIG_MAX_BYTES, "config file", ConfigError)
            data = yaml.load(text, Loader=_UniqueKeyLoader)
        except ConfigError:
            raise  # a FIFO, a device, too large (else taken for a ValueError below)
        except FileNotFoundError:
            raise ConfigError(f"config file not found: {p}") from None
        except IsADirectoryError:
            raise ConfigError(f"{p}: is a folder, expected a YAML file") from None
        except UnicodeDecodeError as exc:
            raise ConfigError(f"{p}: not a UTF-8 text file ({exc.reason})") from None
        except OSError as exc:
            raise ConfigError(f"{p}: cannot read ({exc.strerror or exc})") from None
        except yaml.YAMLError as exc:
            raise ConfigError(f"{p}: not valid YAML ({exc})") from exc
        except (ValueError, RecursionError) as exc:
            # e.g. an integer of more than 4300 digits, or brackets nested thousands deep
            reason = f"{type(exc).__name__}: {exc}"
            raise ConfigError(f"{p}: not a usable YAML file ({reason})") from None
        # an empty file (or one of comments only) is the defaults; any other non-mapping is refused
        return cls.from_data({} if data is None else data, source=str(p))

    @classmethod
    def from_data(cls: type[ModelT], data: Any, source: str = "config") -> ModelT:
        if not isinstance(data, dict):
            raise ConfigError(
                f"{source}: expected a mapping at the top level, got {type(data).__name__}"
            )
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            raise ConfigError(f"{source}: {describe_validation_error(exc)}") from exc

    def with_overrides(self: ModelT, overrides: Iterable[str]) -> ModelT:
        """A copy with ``section.key=value`` overrides applied (values parsed as YAML)."""
        data = self.model_dump(mode="json")
        for item in overrides:
            key, sep, raw = item.partition("=")
            if not sep or not key.strip():
                raise ConfigError(f"override {item!r}: expected section.key=value")
            parts = key.strip().split(".")
            node: Any = data
            for part in parts[:-1]:
                if not isinstance(node, dict) or part not in node:
                    raise ConfigError(f"override {item!r}: unknown section {part!r}")
                node = node[part]
            if not isinstance(node, dict) or parts[-1] not in node:
                raise ConfigError(f"override {item!r}: unknown key {key.strip()!r}")
            try:
                value = yaml.safe_load(raw)
            except yaml.YAMLError as exc:
                raise ConfigError(f"override {item!r}: value is not valid YAML ({exc})") from exc
            if isinstance(node[parts[-1]], str) and isinstance(value, int | float | bool):
                value = raw.strip()  # a text field: 123 or yes is the text, not a number
            node[parts[-1]] = value
        return type(self).from_data(data, source="overrides")
