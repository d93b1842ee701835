"""Config files and dict forms: read (TOML, YAML, JSON), validate, override, and back to plain
data."""

from __future__ import annotations

import re
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from facejax.config.fields import ConfigError, _name, _plain, _show, _suggest, _without_recording
from facejax.config.schema import SECTIONS, Config, SweepConfig, _fields, _unknown_section
from facejax.errors import FacejaxError
from facejax.jsonfile import parse_json

SUFFIXES = (".toml", ".yaml", ".yml", ".json")


# ----------------------------------------------------------------------------- dict form


def config_from_dict(data: Any, source: str = "<dict>") -> Config:
    """Validate a nested ``{section: {key: value}}`` mapping into a :class:`Config`.

    Missing sections and keys take their defaults. ``source`` names the origin in errors.

    Raises:
      FacejaxError (a :class:`ConfigError` for bad values): ``SOURCE:section.key: expected X,
        got Y``.
    """
    if not isinstance(data, Mapping):
        raise FacejaxError(f"{source}: expected a table of sections, got {_show(data)}")
    sections = {}
    for name, table in data.items():
        if name == "sweep":
            try:
                sections[name] = SweepConfig.from_table(table)
            except ConfigError as err:
                raise err.at(source) from None
            continue
        if name not in SECTIONS:
            raise _unknown_section(source, name, name)
        cls = SECTIONS[name]
        if not isinstance(table, Mapping):
            raise ConfigError(name, f"a table of [{name}] keys", _show(table), source)
        known = [f.name for f, _ in _fields(cls)]
        for key in table:
            if key not in known:
                raise ConfigError(
                    f"{name}.{_name(key)}",
                    f"a key of [{name}] ({', '.join(known)})",
                    f"unknown key {_show(key)}{_suggest(key, known)}", source)
        try:
            sections[name] = cls(**table)
        except ConfigError as err:
            raise err.at(source) from None
    return Config(**sections)


@_without_recording
def config_to_dict(cfg: Config) -> dict:
    """``{section: {key: value}}`` of plain types (lists for tuples, None for unset keys), and
    ``"sweep": {"mode": ..., "section.key": [values], ...}``."""
    data = {name: {f.name: _plain(getattr(getattr(cfg, name), f.name))
                   for f, _ in _fields(SECTIONS[name])}
            for name in SECTIONS}
    data["sweep"] = cfg.sweep.as_table()
    return data


# ----------------------------------------------------------------------------- files


def _yaml_loader():
    class Loader(yaml.SafeLoader):
        """Safe YAML that also reads ``1e-6`` as a number (YAML 1.1 wants ``1.0e-6``)."""

    Loader.add_implicit_resolver(
        "tag:yaml.org,2002:float",
        re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                    |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
                    |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
                    |[-+]?\.(?:inf|Inf|INF)
                    |\.(?:nan|NaN|NAN))$""", re.X),
        list("-+0123456789."))
    return Loader


def _squash(text: str, limit: int = 200) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def read_config_file(path: str | Path) -> Any:
    """The raw data of a ``.toml``, ``.yaml``/``.yml`` or ``.json`` file (not yet validated)."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in SUFFIXES:
        raise FacejaxError(f"{path}: expected a .toml, .yaml, .yml or .json config file")
    if not p.exists():
        raise FacejaxError(f"{path}: no such config file")
    if not p.is_file():
        raise FacejaxError(f"{path}: is not a file")
    try:
        text = p.read_bytes().decode("utf-8")
    except OSError as err:
        raise FacejaxError(f"{path}: cannot read ({err.strerror})") from None
    except UnicodeDecodeError:
        raise FacejaxError(f"{path}: is not UTF-8 text") from None
    if suffix == ".toml":
        try:
            return tomllib.loads(text)
        except (ValueError, RecursionError) as err:  # TOMLDecodeError is a ValueError
            raise FacejaxError(f"{path}: invalid TOML ({_squash(err)})") from None
    if suffix == ".json":
        return parse_json(text, str(path))

    try:
        data = yaml.load(text, Loader=_yaml_loader())  # a SafeLoader subclass
    except Exception as err:  # YAMLError, and ValueError etc. from its constructors
        raise FacejaxError(f"{path}: invalid YAML ({_squash(err)})") from None
    return {} if data is None else data


def load_config(path: str | Path | None = None, overrides: Mapping | None = None,
                overrides_source: str = "<overrides>") -> Config:
    """The config of a file (defaults when ``path`` is None), then ``overrides`` applied.

    Args:
      path: a ``.toml``, ``.yaml``/``.yml`` or ``.json`` file.
      overrides: dotted keys to values, ``{"fit.solver": "bfgs"}`` (see :func:`apply_overrides`).
      overrides_source: how errors in ``overrides`` name their origin.
    """
    cfg = Config() if path is None else config_from_dict(read_config_file(path), str(path))
    return apply_overrides(cfg, overrides, overrides_source) if overrides else cfg


# ----------------------------------------------------------------------------- overrides


@_without_recording
def apply_overrides(cfg: Config, overrides: Mapping, source: str = "<overrides>") -> Config:
    """``cfg`` with dotted keys replaced: ``{"fit.solver": "bfgs", "neck.target": [5, 0, 0]}``.

    A bare section name with a mapping value sets several keys of it; ``None`` unsets a key
    whose default is none. The result is validated as a whole (errors name ``source``).
    """
    if not isinstance(overrides, Mapping):
        raise FacejaxError(f"{source}: expected a mapping of dotted keys, got {_show(overrides)}")
    data = config_to_dict(cfg)
    for key, value in overrides.items():
        if not isinstance(key, str):
            raise FacejaxError(f"{source}:{_name(key)}: expected a dotted key such as "
                               f"'fit.solver', got {_show(key)}")
        section, dot, name = key.partition(".")
        if section == "sweep":  # "sweep.mode", "sweep.video.fps" or a whole "sweep" table
            if dot:
                data["sweep"][name] = value
            elif isinstance(value, Mapping):
                data["sweep"] = dict(value)
            else:
                raise ConfigError("sweep", "a table of dotted keys and lists", _show(value),
                                  source)
            continue
        if section not in SECTIONS:
            raise _unknown_section(source, key, section)
        if not dot:
            if not isinstance(value, Mapping):
                raise ConfigError(section, f"a table of [{section}] keys", _show(value), source)
            data[section].update(value)
        else:
            data[section][name] = value
    return config_from_dict(data, source)


_NONE_WORDS = ("none", "null")


def parse_override(text: str) -> tuple[str, Any]:
    """``"KEY=VALUE"`` → ``(KEY, value)``: VALUE is read as a TOML value (``0.5``, ``true``,
    ``[1, 2]``, ``"text"``), ``none``/``null`` is None, anything else is a bare string."""
    key, eq, raw = text.partition("=")
    key, raw = key.strip(), raw.strip()
    if not eq or not key:
        raise FacejaxError(f"--set {text!r}: expected KEY=VALUE, e.g. fit.solver=bfgs")
    if raw.lower() in _NONE_WORDS:
        return key, None
    try:
        parsed = tomllib.loads(f"v = {raw}")
    except (ValueError, RecursionError):
        return key, raw
    return (key, parsed["v"]) if list(parsed) == ["v"] else (key, raw)


