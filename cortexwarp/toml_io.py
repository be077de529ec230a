"""TOML files: the reader of scene, fit and sweep files, and the writer of a resolved scene's text.

:func:`read_toml` gives a file's table or one problem line naming the file;
:func:`toml_text` writes a nested dict of plain values (tables of scalars and
lists) as TOML that :mod:`tomllib` reads back to the same dict.
"""

from __future__ import annotations

import math
import numbers
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .errors import SceneError

__all__ = ["read_toml", "toml_text"]


def read_toml(path: Path, kind: str) -> dict:
    """The TOML table of the file at ``path`` (a ``kind`` file: "scene", "fit", "sweep").

    Raises :class:`SceneError` with one line naming the file where it is missing, a folder,
    unreadable, not UTF-8 or not TOML. A byte-order mark (some Windows editors write one) is
    not TOML, but it is not an error of the file either.
    """
    label = str(path)
    try:
        return tomllib.loads(Path(path).read_bytes().removeprefix(b"\xef\xbb\xbf").decode("utf-8"))
    except FileNotFoundError:
        problem = f"{kind} file not found"
    except IsADirectoryError:
        problem = f"is a folder, not a {kind} file"
    except OSError as e:
        problem = f"cannot read: {e.strerror}"
    except UnicodeDecodeError as e:
        problem = f"not UTF-8 text (byte {e.start}); a TOML file is UTF-8"
    except tomllib.TOMLDecodeError as e:
        problem = f"invalid TOML: {e}"
    raise SceneError([f"{label}: {problem}"])


def _toml_string(text: str) -> str:
    out = []
    for ch in text:
        if ch in '"\\':
            out.append("\\" + ch)
        elif ch in "\b\t\n\f\r":
            out.append({"\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f", "\r": "\\r"}[ch])
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_value(value: Any) -> str:
    """One value as TOML; TypeError for what TOML cannot hold."""
    if isinstance(value, (bool, np.bool_)):
        return "true" if value else "false"
    if isinstance(value, numbers.Integral):
        return str(int(value))
    if isinstance(value, numbers.Real):
        x = float(value)
        if math.isnan(x):
            return "nan"
        if math.isinf(x):
            return "inf" if x > 0 else "-inf"
        return repr(x)
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, Mapping):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in value.items()) + " }"
    raise TypeError(f"no TOML form for {type(value).__name__}")


def _toml_key(key: str) -> str:
    """A TOML key: bare where it can be, else quoted (region names may hold spaces)."""
    return key if key and all(ch.isascii() and (ch.isalnum() or ch in "_-") for ch in key) else _toml_string(key)


def _emit(table: Mapping[str, Any], prefix: str, lines: list[str]) -> None:
    scalars = {k: v for k, v in table.items() if not isinstance(v, Mapping) and v is not None}
    if prefix:
        lines.append("")
        lines.append(f"[{prefix}]")
    for key, value in scalars.items():
        lines.append(f"{_toml_key(key)} = {_toml_value(value)}")
    for key, value in table.items():
        if isinstance(value, Mapping):
            _emit(value, f"{prefix}.{_toml_key(key)}" if prefix else key, lines)



def toml_text(table: Mapping[str, Any], comment: str) -> str:
    """``table`` (section -> key -> value, tables nested) as TOML text, after the ``comment`` line."""
    lines = [comment]
    _emit(table, "", lines)
    return "\n".join(lines) + "\n"
