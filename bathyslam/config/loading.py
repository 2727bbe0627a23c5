"""Configs from YAML and `--set` overrides, validated into one `BathySlamConfig` with
one-line errors naming the file, the dotted key and the problem; and back to YAML."""

from __future__ import annotations

import copy
import difflib
import reprlib
import typing
from pathlib import Path
from typing import Any, Sequence

import yaml
from pydantic import BaseModel, ValidationError

from bathyslam.config.fields import StrictModel
from bathyslam.config.stages import BathySlamConfig, keyframes_per_pass, search_caps
from bathyslam.errors import ConfigError


def _parse_override(item: str) -> tuple[list[str], Any]:
    if "=" not in item:
        raise ConfigError(f"--set {item!r}: expected section.key=value")
    key, raw = item.split("=", 1)
    parts = [p for p in key.strip().split(".") if p]
    if not parts:
        raise ConfigError(f"--set {item!r}: empty key")
    try:
        value = yaml.safe_load(raw) if raw.strip() else None
    except yaml.YAMLError:
        value = raw
    except (ValueError, RecursionError):  # a 5,000-digit number, a value nested too deep
        raise ConfigError(f"--set {_short(item)}: not a value a config can hold") from None
    return parts, value


def apply_overrides(data: dict, overrides: Sequence[str]) -> dict:
    """Return a copy of `data` with each `a.b.c=value` (value parsed as YAML) set."""
    data = copy.deepcopy(data)
    for item in overrides:
        parts, value = _parse_override(item)
        node = data
        for part in parts[:-1]:
            child = node.get(part)
            if child is None:
                child = node[part] = {}
            if not isinstance(child, dict):
                raise ConfigError(f"--set {item!r}: {part} is not a section")
            node = child
        node[parts[-1]] = value
    return data


def config_keys(model: type[BaseModel] = None, prefix: str = "") -> list[str]:
    """Every dotted key of the config tree (`pcss.score_threshold`, ...)."""
    keys = []
    for name, field in (model or BathySlamConfig).model_fields.items():
        keys.append(prefix + name)
        for sub in (field.annotation, *typing.get_args(field.annotation)):
            if isinstance(sub, type) and issubclass(sub, StrictModel):
                keys += config_keys(sub, f"{prefix}{name}.")
    return keys


def suggest_key(key: str) -> str | None:
    """The valid key nearest to an unknown dotted `key`: a close spelling in the same section,
    else the same name in another section, else the closest key anywhere."""
    keys = config_keys()
    section, _, name = key.rpartition(".")
    leaves = {k: k.rpartition(".")[2] for k in keys}
    siblings = {leaf: k for k, leaf in leaves.items() if k.rpartition(".")[0] == section}
    close = difflib.get_close_matches(name, list(siblings), n=1, cutoff=0.7)
    if close:
        return siblings[close[0]]
    elsewhere = [k for k, leaf in leaves.items() if leaf == name]
    if elsewhere:
        return elsewhere[0]
    close = difflib.get_close_matches(key, keys, n=1, cutoff=0.8)
    return close[0] if close else None


_SHORT = reprlib.Repr()
_SHORT.maxlevel, _SHORT.maxlist, _SHORT.maxdict, _SHORT.maxstring = 2, 4, 4, 60


def _short(value: Any) -> str:
    """A value's repr cut short, without building it whole (a YAML alias bomb expands to
    hundreds of megabytes)."""
    return _SHORT.repr(value)


# keys an earlier release had, and what took their place
REPLACED = {"verification.voxel_frac": "verification.voxel_schedule (a voxel / d per ICP round)",
            "verification.max_iterations": "verification.iteration_schedule (one per ICP round)",
            "verification.coarse_overlap_slack": "verification.overlap_slack (before every ICP "
                                                 "round)",
            "graph.odometry_scale": "graph.calibration (the DVL's scale error and "
                                    "misalignment, the swath's scale)",
            "graph.compass_north": "graph.heading_model (the heading error as states; none: "
                                   "keyframe 0's heading held)"}


def _format_error(source: str, err: ValidationError) -> str:
    first = err.errors()[0]
    key = ".".join(str(p) for p in first["loc"]) or "(root)"
    if first["type"] == "extra_forbidden" and key in REPLACED:
        problem = f"replaced by {REPLACED[key]}"
    elif first["type"] == "extra_forbidden":
        nearest = suggest_key(key)
        problem = f"unknown key (did you mean {nearest}?)" if nearest else "unknown key"
    elif first["type"] == "missing":
        problem = "required key is missing"
    else:
        problem = f"{first['msg']} (got {_short(first.get('input'))})"
    more = len(err.errors()) - 1
    tail = f" (and {more} more problem{'s' if more > 1 else ''})" if more else ""
    return f"{source}: {key}: {problem}{tail}"


def config_from_dict(data: dict, source: str = "<config>") -> BathySlamConfig:
    """Validate a plain dict into a config, raising a one-line ConfigError."""
    try:
        return BathySlamConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_error(source, err)) from None


def load_config(path: str | Path, overrides: Sequence[str] = ()) -> BathySlamConfig:
    """Load a YAML config, apply `section.key=value` overrides and validate it."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except OSError as err:
        raise ConfigError(f"{path}: cannot read config ({err.strerror})") from None
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path}: not UTF-8 text (byte {err.start})") from None
    try:
        data = yaml.safe_load(text) or {}
    except (ValueError, RecursionError):  # Python's 4,300-digit int limit, deep nesting
        raise ConfigError(f"{path}: holds a number too long or nesting too deep for a "
                          "config") from None
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark else ""
        raise ConfigError(f"{path}: not valid YAML{where}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping of sections")
    config = config_from_dict(apply_overrides(data, overrides), str(path))
    config._source = path
    return config


def dump_config(config: BathySlamConfig) -> str:
    """The effective config as YAML (what a run used, every default filled in), and in a
    closing comment the numbers its "auto" caps stand for."""
    text = yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)
    if "auto" in (config.submaps.crop_half_size_m, config.submaps.keyframe_spacing_m):
        return text + "# auto scales are set from the survey when it is read (scales.py)\n"
    top_k, per_query = search_caps(config)
    return (text
            + f"# caps per keyframe ({keyframes_per_pass(config.submaps)} keyframes a pass): "
            f"pcss.retrieval_top_k {config.pcss.retrieval_top_k} = {top_k}, "
            f"verification.max_per_query {config.verification.max_per_query} = {per_query}"
            " (0: no cap)\n")
