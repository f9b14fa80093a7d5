"""Loading the pipeline configuration from YAML, with command-line overrides.

An invalid value raises a ConfigError that names the field (``partition.overlap: Input should be less than 1``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError

from microinspect.errors import ConfigError, closest_name
from microinspect.interfaces.config import PipelineConfig


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _dotted(overrides: dict[str, Any]) -> dict:
    """``{"partition.overlap": 0.2}`` -> ``{"partition": {"overlap": 0.2}}``."""
    tree: dict = {}
    for key, value in overrides.items():
        node = tree
        parts = key.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = value
    return tree


def validated(model, data: dict | None, overrides: dict[str, Any] | None = None, source: str = "config"):
    """``model`` (a pydantic model class) validated from a mapping plus dotted overrides; the one ConfigError of
    every configuration tree names the source, the field and what is wrong with it."""
    doc = _merge(data or {}, _dotted(overrides or {}))
    try:
        return model.model_validate(doc)
    except ValidationError as e:
        # a typo'd key also makes the field it was meant for missing: the unknown key is the one to name
        errs = e.errors()
        first = next((x for x in errs if x["type"] == "extra_forbidden"), errs[0])
        where = ".".join(str(x) for x in first["loc"]) or "(root)"
        msg = first["msg"].removeprefix("Value error, ")
        if first["type"] == "extra_forbidden":  # a typo'd key: say so, and which name was meant
            msg = _unknown_field(model, first["loc"])
            inner = doc.get(first["loc"][0]) if len(first["loc"]) == 1 else None
            if isinstance(inner, dict) and inner and set(inner) <= set(model.model_fields):
                # a section of another configuration (a drone or node file's pipeline:) given whole
                msg = (f"unknown field, but what it holds ({', '.join(map(str, inner))}) are fields of this "
                       f"configuration's top level: write them there, without '{where}:'")
        others = [x for x in errs if x is not first]
        more = ""
        if others:  # the next one named too: a user fixing one at a time should not have to rerun to learn it
            nxt = others[0]
            what = f"{'.'.join(str(x) for x in nxt['loc']) or '(root)'}: {nxt['msg'].removeprefix('Value error, ')}"
            more = f" (and {len(others)} more: {what}{', ...' if len(others) > 1 else ''})"
        raise ConfigError(f"{source}: {where}: {msg}{more}") from None


def _unknown_field(model, loc: tuple) -> str:
    """The message for an unknown key at ``loc``: the closest known name at that level, else the known names."""
    from typing import get_args

    from pydantic import BaseModel

    names = None
    node = model
    for part in loc[:-1]:  # down the nested models to the mapping that holds the key
        field = getattr(node, "model_fields", {}).get(part)
        kinds = () if field is None else (field.annotation, *get_args(field.annotation))
        node = next((k for k in kinds if isinstance(k, type) and issubclass(k, BaseModel)), None)
        if node is None:
            break
    else:
        names = list(node.model_fields)
    msg = "unknown field"
    if names:
        close = closest_name(loc[-1], names)
        msg += (f" (did you mean '{close}'?)" if close else
                f" (the fields here: {', '.join(names)})" if len(names) <= 12 else "")
    return msg + "; correct its name or remove it"


def build_config(data: dict | None = None, overrides: dict[str, Any] | None = None, source: str = "config") -> PipelineConfig:
    """A validated configuration from a mapping plus dotted overrides."""
    return validated(PipelineConfig, data, overrides, source)


def load_config(path=None, overrides: dict[str, Any] | None = None) -> PipelineConfig:
    """Load a YAML configuration file (or the defaults when ``path`` is None) and apply dotted overrides."""
    data: dict = {}
    source = "defaults"
    if path is not None:
        source = str(path)
        data = read_yaml_mapping(path, "config file")
    return build_config(data, overrides, source)


def read_yaml_mapping(path, what: str = "config file", *, error: type[Exception] = ConfigError,
                      missing_hint: str = "", empty_hint: str | None = None) -> dict:
    """The mapping a YAML file holds: the one YAML reader of configuration, calibration and camera_info files.

    Raises:
        ``error`` (one line naming the file): a missing file (with ``missing_hint``), text that is not UTF-8,
        invalid YAML, an empty document (with ``empty_hint``, else the configuration's advice) or one that is not
        a mapping.
    """
    from microinspect.io.text import read_text

    p = Path(path)
    if not p.is_file():
        raise error(f"{what} not found: {p}{missing_hint}")
    text = read_text(p, what, error)
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise error(f"{p}: {yaml_error_text(e)}") from None
    if data is None:
        raise error(f"{p}: the {what} is empty; " + (empty_hint or "write the fields to change (print the defaults "
                    "with microinspect.io.config.dump_config()) or leave the option out to use the defaults"))
    if not isinstance(data, dict):
        raise error(f"{p}: expected a YAML mapping of the {what}'s fields, got {type(data).__name__}")
    return data


def yaml_error_text(e: Exception) -> str:
    """What a YAML parser's error says, as the rest of one line after the file's path: where (line and column,
    1-based), what the parser found and the fix (``not valid YAML at line 3, column 1: ...; check ...``)."""
    ctx, ctx_mark = getattr(e, "context", None), getattr(e, "context_mark", None)
    problem, mark = getattr(e, "problem", None), getattr(e, "problem_mark", None)
    at = ctx_mark if ctx_mark is not None else mark  # the construct left open is where the mistake is
    if at is None:
        first = (str(e).splitlines() or [type(e).__name__])[0]
        return f"not valid YAML ({first}); check the file's indentation and quoting"
    line, col = at.line + 1, at.column + 1
    what = ", ".join(x for x in (ctx, problem) if x) or type(e).__name__
    if ctx_mark is not None and mark is not None and (mark.line, mark.column) != (ctx_mark.line, ctx_mark.column):
        what += f" (at line {mark.line + 1}, column {mark.column + 1})"
    hint = ("indent with spaces, not tabs" if problem and "\\t" in problem else
            "close the '[' or '{' opened there" if ctx and "flow" in ctx else
            "close the quote opened there" if ctx and "quoted" in ctx else
            "a 'key: value' needs ': ', a value holding ': ' or ' #' needs quotes")
    return f"not valid YAML at line {line}, column {col}: {what}; check the indentation and quoting at line {line}: {hint}"


def dump_config(cfg: PipelineConfig | None = None) -> str:
    """``cfg`` (default: the defaults) as the YAML a ``--config`` file holds; ``print(dump_config())`` shows the
    defaults to start a configuration from.

    >>> load_config_text = yaml.safe_load(dump_config())
    >>> load_config_text["feedback"]
    True
    """
    return yaml.safe_dump((cfg or PipelineConfig()).model_dump(mode="json"), sort_keys=False)
