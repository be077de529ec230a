"""Scene checks: each validates one value of a scene key and returns it converted, or raises _Invalid.

A check is the ``metadata["check"]`` of a schema field (:mod:`cortexwarp.scene_schema`):
``describe()`` says what is valid, ``check(value, origin)`` converts a given value
or raises :class:`_Invalid` with the text of the problem line. :class:`_Origin`
says where a value comes from (a scene file, the overrides, Python) and formats
the problem line, ``"<file>: <dotted.key>: <what is wrong; what is valid>"``.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .masks import _affine_problem
from .toml_io import _toml_value

#: ``mesh.source`` value that selects the built-in phantom instead of a file.
_PHANTOM = "phantom"


class _Invalid(Exception):
    """A value that a check rejects; the message says what is valid and what was given."""


@dataclass(frozen=True)
class _Origin:
    """Where values come from: a scene file, the overrides, or a Scene built in Python.

    Attributes:
        label: prefix of a problem line (the file as given, ``"-o"`` or ``"<scene>"``).
        base: folder that relative paths are resolved against.
        base_text: how the base is named in messages.
        library: values come from Python (arrays and paths allowed), not from TOML text.
        index: order of the layer; later layers override earlier ones.
    """

    label: str
    base: Path
    base_text: str
    library: bool
    index: int

    def problem(self, key: str, message: str) -> str:
        """The problem line for ``key``."""
        if self.label == "-o":
            return f"-o {key}: {message}"
        return f"{self.label}: {key}: {message}"


def _show(value: Any) -> str:
    """A given value, as it would be written in TOML where possible."""
    if isinstance(value, Mapping):
        return "a table"
    if isinstance(value, np.ndarray):
        return f"an array of shape {value.shape}"
    try:
        return _toml_value(value)
    except TypeError:
        return repr(value)


def _fmt(x: float) -> str:
    """A range bound in messages: 0, 0.5, 1000."""
    return f"{x:g}"


def _is_real(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def _float(value: Any) -> float:
    """A real number as a float; NaN for an integer too large for one (never in range)."""
    try:
        return float(value)
    except OverflowError:
        return math.nan


def _is_integer(value: Any) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))


@dataclass(frozen=True)
class _Number:
    """A number in a range; ``integer`` asks for an int, ``inf`` also admits +inf,
    ``per_triangle`` also admits (from Python) a 1-D array with one value per triangle."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    integer: bool = False
    inf: bool = False
    per_triangle: bool = False

    def describe(self) -> str:
        kind = "an integer" if self.integer else "a number"
        if self.lo is not None and self.lo == self.hi:
            return _fmt(self.lo)
        if self.lo is not None and self.hi is not None:
            text = f"{kind} in {'(' if self.lo_open else '['}{_fmt(self.lo)}, {_fmt(self.hi)}{')' if self.hi_open else ']'}"
        elif self.lo is not None:
            text = f"{kind} {'>' if self.lo_open else '>='} {_fmt(self.lo)}"
        elif self.hi is not None:
            text = f"{kind} {'<' if self.hi_open else '<='} {_fmt(self.hi)}"
        else:
            text = kind
        return text + (" or inf" if self.inf else "")

    def admits(self, x: Any) -> Any:
        """Whether the float (or each float of the array) ``x`` is in range; NaN never is."""
        x = np.asarray(x, dtype=np.float64)
        finite = np.isfinite(x)
        ok = finite | (x == np.inf) if self.inf else finite
        if self.lo is not None:
            ok &= ~finite | ((x > self.lo) if self.lo_open else (x >= self.lo))
        if self.hi is not None:
            ok &= ~finite | ((x < self.hi) if self.hi_open else (x <= self.hi))
        return ok

    def check(self, value: Any, origin: _Origin) -> Any:
        if self.per_triangle and isinstance(value, Mapping):
            from .fields import FieldError, parse_field

            try:
                return parse_field(value, base=origin.base, rule=self)
            except FieldError as e:
                raise _Invalid(f"{e} (a field: docs/scene-format.md, Fields)") from None
        if self.per_triangle and _is_field(value):
            return value
        if self.per_triangle and isinstance(value, (np.ndarray, list, tuple)):
            if not origin.library:
                raise _Invalid(
                    f"must be {self.describe()}, got {_show(value)} "
                    "(one value per triangle can be given from Python only, as a numpy array)"
                )
            return self._check_array(value)
        ok_type = _is_integer(value) if self.integer else _is_real(value)
        if not ok_type or not self.admits(_float(value)):
            wanted = self.describe()
            if ok_type and not self.inf and math.isinf(_float(value)):
                wanted = wanted.replace("a number", "a finite number", 1)
            raise _Invalid(f"must be {wanted}, got {_show(value)}")
        return int(value) if self.integer else float(value)

    def _check_array(self, value: Any) -> np.ndarray:
        what = f"{self.describe().replace('a number', 'numbers', 1)}, one per triangle"
        array = np.asarray(value)
        if array.dtype.kind not in "iuf" or array.ndim != 1 or array.size == 0:
            raise _Invalid(f"must be a number or a 1-D array of {what}, got an array of {array.dtype} with shape {array.shape}")
        array = array.astype(np.float64)
        bad = np.flatnonzero(~self.admits(array))
        if bad.size:
            raise _Invalid(f"must be {what}; {bad.size} of {array.size} values are not, the first at index {bad[0]}: {_show(float(array[bad[0]]))}")
        array.setflags(write=False)
        return array


@dataclass(frozen=True)
class _Choice:
    """One of a fixed list of strings."""

    values: tuple[str, ...]

    def describe(self) -> str:
        return "one of " + ", ".join(f'"{v}"' for v in self.values)

    def check(self, value: Any, origin: _Origin) -> str:
        if not isinstance(value, str) or value not in self.values:
            raise _Invalid(f"must be {self.describe()}, got {_show(value)}")
        return value


@dataclass(frozen=True)
class _Distinct:
    """A list of distinct strings, each from a fixed list; stored as a tuple."""

    values: tuple[str, ...]

    def describe(self) -> str:
        return "a list of distinct values from " + ", ".join(f'"{v}"' for v in self.values)

    def check(self, value: Any, origin: _Origin) -> tuple[str, ...]:
        if (
            not isinstance(value, (list, tuple))
            or not all(isinstance(v, str) and v in self.values for v in value)
            or len(set(value)) != len(value)
        ):
            raise _Invalid(f"must be {self.describe()}, got {_show(value)}")
        return tuple(value)


@dataclass(frozen=True)
class _Vector:
    """A fixed number of numbers, each checked by ``item``; stored as a tuple of floats."""

    length: int
    item: _Number

    def describe(self) -> str:
        rule = self.item.describe().removeprefix("a number")
        return f"a list of {self.length} numbers" + (f", each{rule}" if rule else "")

    def check(self, value: Any, origin: _Origin) -> tuple[float, ...]:
        if isinstance(value, np.ndarray):
            value = value.tolist()
        if (
            not isinstance(value, (list, tuple))
            or len(value) != self.length
            or not all(_is_real(v) and self.item.admits(_float(v)) for v in value)
        ):
            raise _Invalid(f"must be {self.describe()}, got {_show(value)}")
        return tuple(float(v) for v in value)


def _path(value: Any, origin: _Origin, expected: str) -> Path:
    """``value`` (a string or, from Python, a path) as an absolute path resolved against the origin's base."""
    if isinstance(value, os.PathLike):
        value = os.fspath(value)
    if not isinstance(value, str) or not value:
        raise _Invalid(f"must be {expected}, got {_show(value)}")
    return Path(os.path.abspath(origin.base / Path(value).expanduser()))


def _existing_file(path: Path, origin: _Origin, expected: str) -> Path:
    """``path`` if it names an existing file, else _Invalid saying where it was looked for."""
    if not path.exists():
        raise _Invalid(f"file not found: {path} (a relative path is relative to {origin.base_text}); valid: {expected}")
    if not path.is_file():
        raise _Invalid(f"not a file: {path}; valid: {expected}")
    return path


@dataclass(frozen=True)
class _MeshSource:
    """``"phantom"`` or the path of an existing mesh file (stored as an absolute Path)."""

    def describe(self) -> str:
        return f'"{_PHANTOM}" or the path of a mesh file'

    def check(self, value: Any, origin: _Origin) -> str | Path:
        if isinstance(value, str) and value == _PHANTOM:
            return _PHANTOM
        return _existing_file(_path(value, origin, self.describe()), origin, self.describe())


@dataclass(frozen=True)
class _File:
    """The path of an existing file (stored as an absolute Path); with ``suffixes``, one of those
    file types (name endings, case-insensitive)."""

    what: str
    suffixes: tuple[str, ...] = ()

    def describe(self) -> str:
        kinds = f" ({', '.join(self.suffixes)})" if self.suffixes else ""
        return f"the path of {self.what}{kinds}"

    def check(self, value: Any, origin: _Origin) -> Path:
        path = _path(value, origin, self.describe())
        if self.suffixes and not path.name.lower().endswith(self.suffixes):
            raise _Invalid(f"unknown file type: {path.name}; valid: {self.describe()}")
        return _existing_file(path, origin, self.describe())


@dataclass(frozen=True)
class _Affine:
    """A 4 x 4 voxel index -> world matrix, a list of 4 rows (from Python also a (4, 4) array);
    stored as a tuple of 4 tuples of floats."""

    def describe(self) -> str:
        return "a 4 x 4 matrix, a list of 4 rows of 4 numbers (voxel index -> world [mm])"

    def check(self, value: Any, origin: _Origin) -> tuple[tuple[float, ...], ...]:
        if isinstance(value, np.ndarray):
            value = value.tolist()
        if not (
            isinstance(value, (list, tuple))
            and len(value) == 4
            and all(isinstance(row, (list, tuple)) and len(row) == 4 and all(_is_real(x) for x in row) for row in value)
        ):
            raise _Invalid(f"must be {self.describe()}, got {_show(value)}")
        matrix = np.array([[_float(x) for x in row] for row in value], dtype=np.float64)
        problem = _affine_problem(matrix)
        if problem:
            raise _Invalid(problem)
        return tuple(tuple(float(x) for x in row) for row in matrix)


@dataclass(frozen=True)
class _Integers:
    """A non-empty list of distinct integers; stored as a tuple of ints."""

    def describe(self) -> str:
        return "a non-empty list of distinct integers"

    def check(self, value: Any, origin: _Origin) -> tuple[int, ...]:
        if isinstance(value, np.ndarray):
            value = value.tolist()
        if (
            not isinstance(value, (list, tuple))
            or not value
            or not all(_is_integer(v) for v in value)
            or len(set(int(v) for v in value)) != len(value)
        ):
            raise _Invalid(f"must be {self.describe()}, got {_show(value)}")
        return tuple(int(v) for v in value)


@dataclass(frozen=True)
class _Folder:
    """A folder path (need not exist; stored as an absolute Path)."""

    def describe(self) -> str:
        return "a folder path (a string)"

    def check(self, value: Any, origin: _Origin) -> Path:
        return _path(value, origin, self.describe())


@dataclass(frozen=True)
class _Flag:
    """A boolean (TOML ``true`` / ``false``); numbers and strings are not booleans."""

    def describe(self) -> str:
        return "true or false"

    def check(self, value: Any, origin: _Origin) -> bool:
        if not isinstance(value, (bool, np.bool_)):
            raise _Invalid(f"must be {self.describe()}, got {_show(value)}")
        return bool(value)


@dataclass(frozen=True)
class _OrUnset:
    """What ``item`` accepts, or (from Python) None: the key not set, as :func:`_raw` gives it back."""

    item: Any

    def describe(self) -> str:
        return self.item.describe()

    def check(self, value: Any, origin: _Origin) -> Any:
        if value is None and origin.library:
            return None
        return self.item.check(value, origin)


def _key(default: Any, check: Any) -> Any:
    """A dataclass field that is a scene key: its default and its check."""
    return field(default=default, metadata={"check": check})


def _required(check: Any) -> Any:
    """A dataclass field that is a scene key without a default: it must be given."""
    return field(metadata={"check": check})


def _is_required(f: dataclasses.Field) -> bool:
    return f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING


def _cwd_origin(label: str, index: int, *, library: bool) -> _Origin:
    return _Origin(label, Path.cwd(), "the current directory", library, index)


def _is_field(value: Any) -> bool:
    from .fields import Field

    return isinstance(value, Field)
