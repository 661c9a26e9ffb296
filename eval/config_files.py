"""Reading a YAML file into a pydantic config for the CLI: one helper, so every command reports a missing file, bad
YAML, a non-mapping or invalid fields the same way, as one line naming the file and the fields.

(:func:`eval.config.load_config` loads the root :class:`eval.config.SaaConfig`; this is for the commands whose
config is one section of their own: ``FlightConfig``, ``PerceptionConfig`` ...)
"""

from __future__ import annotations

from pathlib import Path
from typing import TypeVar

from pydantic import BaseModel, ValidationError

from hw.errors import ConfigError

__all__ = ["one_line", "validation_text", "read_yaml_mapping", "load_model_yaml", "validate_model", "write_model_yaml"]

M = TypeVar("M", bound=BaseModel)


def one_line(text: object) -> str:
    """``text`` with every run of white space (newlines from YAML or pydantic messages) folded into one space."""
    return " ".join(str(text).split())


def validation_text(err: ValidationError) -> str:
    """A pydantic error as ``field.path: message; ...`` on one line (no URLs, no input dumps)."""

    def msg(e) -> str:
        # StrictConfig's finiteness rule; pydantic says "Input should be a finite number"
        if e["type"] == "finite_number":
            return f"must be finite, got {e['input']!r}"
        m = e["msg"]  # a validator's own words, without pydantic's "Value error, " in front
        return m.removeprefix("Value error, ") if e["type"] == "value_error" else m

    return "; ".join(f"{'.'.join(str(x) for x in e['loc']) or '(root)'}: {msg(e)}" for e in err.errors())


def read_yaml_mapping(path: str | Path, what: str = "config") -> dict:
    """The top-level mapping of a YAML file (an empty file is ``{}``); errors name the file and the problem, a key
    given twice in one mapping included (:func:`hw.config_base.load_yaml`)."""
    import yaml

    from hw.config_base import load_yaml

    p = Path(path)
    if p.is_dir():
        raise IsADirectoryError(f"{what} file {p} is a directory, expected a YAML file")
    if not p.is_file():
        raise FileNotFoundError(f"{what} file not found: {p}")
    try:
        data = load_yaml(p.read_text())
    except UnicodeDecodeError as err:
        raise ConfigError(f"{p}: not a text (YAML) file: byte {err.start} is not UTF-8") from err
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(err, "problem", None) or err
        raise ConfigError(f"{p}: not valid YAML{where}: {one_line(problem)}") from err
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: expected a mapping of {what} fields at the top level, got a {type(data).__name__}")
    return data


def validate_model(model: type[M], data: dict, source: str) -> M:
    """``model.model_validate(data)``; a validation error becomes one :class:`ConfigError` line
    ``"{source}: field: message; ..."``."""
    try:
        return model.model_validate(data)
    except ValidationError as err:
        raise ConfigError(f"{source}: {validation_text(err)}") from err


def load_model_yaml(model: type[M], path: str | Path | None, what: str | None = None) -> M:
    """A ``model`` from a YAML file (None: its defaults); errors name the file and the bad fields on one line."""
    if path is None:
        return model()
    what = what or model.__name__
    return validate_model(model, read_yaml_mapping(path, what), f"{path}: invalid {what}")


def write_model_yaml(path: str | Path, model: BaseModel) -> Path:
    """Write ``model`` with every default spelled out as YAML (the run folder's record of the config used)."""
    import yaml

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(yaml.safe_dump(model.model_dump(mode="json"), sort_keys=False))
    return p
