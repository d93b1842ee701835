"""Reading the JSON files users give us: one-line errors, and duplicate keys refused.

Python's ``json`` keeps the last of two equal keys silently, so ``{"ibug30": 12, "ibug30": 40}``
would place a landmark wherever the file's last line says and the error would surface later,
far from its cause. :func:`read_json` refuses it, naming the file and the key.
"""

from __future__ import annotations

import json
from pathlib import Path

from facejax.errors import FacejaxError


class _Duplicate(ValueError):
    def __init__(self, key: str):
        super().__init__(key)
        self.key = key


def _pairs(pairs: list[tuple[str, object]]) -> dict:
    out = {}
    for key, value in pairs:
        if key in out:
            raise _Duplicate(key)
        out[key] = value
    return out


def parse_json(text: str, where: str):
    """The value of JSON ``text``; ``where`` (a file name) starts the one-line error for
    invalid JSON or a key given twice in one object."""
    try:
        return json.loads(text, object_pairs_hook=_pairs)
    except _Duplicate as dup:
        raise FacejaxError(f"{where}: the key {dup.key!r} appears twice in one JSON object; "
                           "each key may be given once") from None
    except (ValueError, RecursionError) as err:  # JSONDecodeError is a ValueError
        raise FacejaxError(f"{where} is not valid JSON ({err})") from None


def read_json(path: str | Path):
    """The value of the JSON file ``path`` (see :func:`parse_json`)."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise FacejaxError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise FacejaxError(f"{path}: cannot read ({err})") from None
    return parse_json(text, str(path))
