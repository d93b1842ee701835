"""The TOML writer: a config as TOML text that reads back to it, optionally with each key's doc."""

from __future__ import annotations

import math

from facejax.config.fields import _fields, _without_recording
from facejax.config.schema import SECTIONS, Config, SweepConfig

# ----------------------------------------------------------------------------- TOML writer


def _toml_str(s: str) -> str:
    out = []
    for c in s:
        o = ord(c)
        if c in '"\\':
            out.append("\\" + c)
        elif o < 32 or o == 127:
            out.append(f"\\u{o:04x}")
        else:
            out.append(c)
    return '"' + "".join(out) + '"'


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return _toml_str(v)
    if isinstance(v, tuple | list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


@_without_recording
def dump_toml(cfg: Config, comments: bool = False, width: int = 96) -> str:
    """``cfg`` as TOML text that :func:`tomllib.loads` and :func:`load_config` read back to it.

    Keys whose value is None are left out (TOML has no null). With ``comments``, each section
    and key carries its doc, unset keys appear as ``# key = <none>`` and values that differ from
    the default say so; lines that would pass ``width`` put the comment on a line of its own.
    """
    lines: list[str] = []
    if comments:
        lines += ["# facejax configuration: every key is optional; the values shown are the "
                  "defaults.", ""]
    for name, cls in SECTIONS.items():
        section = getattr(cfg, name)
        rows = []
        for f, _ in _fields(cls):
            value = getattr(section, f.name)
            if value is None:
                if comments:
                    rows.append((f"# {f.name} = <none>", f))
                continue
            rows.append((f"{f.name} = {_toml_value(value)}", f))
        if comments:
            lines.append(f"# {cls.doc()}")
        lines.append(f"[{name}]")
        col = max((len(r) for r, _ in rows if len(r) <= 44), default=0) + 2
        col = 4 * math.ceil((col + 1) / 4) + 1  # a tidy column, the same for close lengths
        for text, f in rows:
            if not comments:
                lines.append(text)
                continue
            doc = f.metadata["doc"]
            if getattr(section, f.name) != f.default:
                default = "none" if f.default is None else _toml_value(f.default)
                doc = f"{doc} (default {default})"
            line = f"{text.ljust(col - 1)}# {doc}" if len(text) < col - 1 else f"{text}  # {doc}"
            if len(line) > width:
                lines += [f"# {doc}", text]
            else:
                lines.append(line)
        lines.append("")
    lines += _dump_sweep(cfg.sweep, comments)
    return "\n".join(lines)


def _dump_sweep(sweep: SweepConfig, comments: bool) -> list[str]:
    if comments:
        lines = [f"# {SweepConfig.__doc__.strip().splitlines()[0]}",
                 "# Each key is a dotted config key with the list of its values, e.g.",
                 '# "video.fps" = [15, 30]; mode: grid (cartesian product) or zip (in step).']
    else:
        lines = []
    if not sweep.axes and sweep.mode == "grid":
        return [*lines, "# [sweep]", ""] if comments else lines
    lines += ["[sweep]", f"mode = {_toml_str(sweep.mode)}"]
    lines += [f"{_toml_str(k)} = {_toml_value(v)}" for k, v in sweep.axes]
    return [*lines, ""]

