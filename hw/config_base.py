"""What every configuration shares: the strict pydantic base model and the YAML loader.

``StrictConfig``: unknown keys are errors, a config is frozen, and every float must be finite (``None`` is how a
config says "off"; the one field that gives infinity a meaning says so with ``Field(allow_inf_nan=True)``).
``load_yaml``: ``yaml.safe_load`` that refuses a key given twice in one mapping (plain PyYAML keeps the last value
silently: two ``rig:`` blocks would fly the second rig without a word).
"""

from __future__ import annotations

import yaml
from pydantic import BaseModel, ConfigDict, model_validator

from hw.errors import ConfigError

__all__ = ["StrictConfig", "load_yaml", "require_config"]


class StrictConfig(BaseModel):
    """Base of the configuration models: extra keys forbidden, frozen, floats finite.

    A section given as a mapping fills in over its field's default, not over its class's: where the two differ
    (``RigConfig.body_from_cam``, a rotated mounting; the live supervisor's ``startup_grace_s``) a partial section
    keeps the rest of the documented default instead of silently falling back to the class's."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    @model_validator(mode="before")
    @classmethod
    def _partial_sections_over_field_defaults(cls, data):
        if not isinstance(data, dict):
            return data
        out = None
        for name, field in cls.model_fields.items():
            value = data.get(name)
            if not isinstance(value, dict):
                continue
            default = field.get_default(call_default_factory=True)
            if isinstance(default, BaseModel) and default.model_fields_set:
                out = dict(data) if out is None else out
                out[name] = _over(default, value)
        return data if out is None else out

    @model_validator(mode="before")
    @classmethod
    def _no_booleans_for_numbers(cls, data):
        # pydantic's lax mode reads a YAML boolean as a number (min_range_m: no -> 0.0, rate_hz: yes -> 1.0): a
        # wrong type taken without a word. Refused here, field by field, into lists, tuples and mappings.
        if not isinstance(data, dict):
            return data
        for name, field in cls.model_fields.items():
            found = _boolean_for_number(field.annotation, data.get(field.alias or name), name)
            if found is not None:
                raise ValueError(f"{found[0]}: expected a number, got a boolean ({str(found[1]).lower()})")
        return data


def _boolean_for_number(annotation, value, where: str) -> tuple[str, bool] | None:
    """(where, value) of the first boolean in ``value`` at a place ``annotation`` wants an int or float, else None."""
    import types
    import typing

    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin is typing.Annotated:
        return _boolean_for_number(args[0], value, where)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in args if a is not type(None)]
        if isinstance(value, bool):  # a boolean is wrong only when every option is a number
            return (where, value) if options and all(a in (int, float) for a in options) else None
        containers = [a for a in options if isinstance(value, list | tuple) and typing.get_origin(a) in (list, tuple)
                      or isinstance(value, dict) and typing.get_origin(a) is dict]
        return _boolean_for_number(containers[0], value, where) if containers else None
    if isinstance(value, bool):
        return (where, value) if annotation in (int, float) else None
    if isinstance(value, list | tuple) and origin in (list, tuple):
        each = args if origin is tuple and Ellipsis not in args else [args[0] if args else None] * len(value)
        return next((w for i, (a, v) in enumerate(zip(each, value, strict=False))
                     if (w := _boolean_for_number(a, v, f"{where}[{i}]"))), None)
    if isinstance(value, dict) and origin is dict and len(args) == 2:
        return next((w for k, v in value.items() if (w := _boolean_for_number(args[1], v, f"{where}.{k}"))), None)
    return None


def _over(default: BaseModel, value: dict) -> dict:
    """``value`` (a partial mapping) over the fields ``default`` sets explicitly, recursively into sub-sections."""
    out = {k: getattr(default, k) for k in default.model_fields_set}
    for k, v in value.items():
        d = out.get(k)
        out[k] = _over(d, v) if isinstance(d, BaseModel) and isinstance(v, dict) else v
    return out


def require_config(where: str, value, cls: type[BaseModel]):
    """``value`` when it is a ``cls``, ``cls()`` (the defaults) when it is None; else :class:`ConfigError` naming the
    argument (another section or the whole tree failed later with an AttributeError, and ``{}`` meant the defaults)."""
    if value is None:
        return cls()
    if isinstance(value, cls):
        return value
    section = None
    if isinstance(value, BaseModel):  # the whole tree handed over: say which section to pass
        section = next((n for n in type(value).model_fields if isinstance(getattr(value, n, None), cls)), None)
    hint = f" (a whole configuration tree? pass its .{section})" if section else ""
    raise ConfigError(f"{where}: expected a {cls.__name__} or None, got {type(value).__name__}{hint}")


class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader whose mappings refuse a duplicate key (merge keys ``<<`` may still be overridden, as YAML says)."""

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            first: dict = {}
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue
                key = self.construct_object(key_node, deep=True)
                try:
                    hash(key)
                except TypeError:
                    continue  # the base class reports an unhashable key
                if key in first:
                    raise yaml.constructor.ConstructorError(
                        "while constructing a mapping", node.start_mark,
                        f"duplicate key {key!r} (first at line {first[key].line + 1})", key_node.start_mark,
                    )
                first[key] = key_node.start_mark
        return super().construct_mapping(node, deep=deep)


def load_yaml(text: str):
    """``yaml.safe_load(text)``, except that a key given twice in one mapping raises a ``yaml.MarkedYAMLError``
    whose mark is the second occurrence."""
    return yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 - a SafeLoader subclass
