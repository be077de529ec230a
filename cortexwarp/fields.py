"""Parameter fields: per-triangle model parameters from overlay files, region labels and smooth bumps.

A per-triangle key of ``[model]`` (``growth_rate``, ``carrying_capacity``) is a
number, or a field, a TOML table with exactly one base:

- ``{ value = 0.002 }``: one number everywhere (useful with ``bumps``);
- ``{ file = "m.npy" }``: one number per vertex or per triangle, from a ``.npy``
  array, a GIfTI shape/func overlay (``.gii``, ``.gii.gz``), a FreeSurfer
  surface overlay (``.mgh``, ``.mgz``) or FreeSurfer morph data (``lh.curv``,
  ``lh.thickness``, ``*.sulc``, ...); ``scale`` multiplies it;
- ``{ labels = "lh.aparc.annot", values = { superiorfrontal = 0.004 }, default = 0.002 }``:
  one number per region, from a FreeSurfer ``.annot`` or ``.label``, a GIfTI
  label file (``.label.gii``) or an integer ``.npy`` (one label per vertex or
  per triangle; its regions are named by their integers, ``values = { 3 = 0.004 }``).

``bumps = [{ center = [x, y, z], radius = r, amplitude = a }, ...]`` adds, for
any base, ``a * (1 + cos(pi d / r)) / 2`` to each triangle whose centroid lies at
distance d < r of ``center`` (the window of ``[mesh.perturb]``).

Per-vertex values become per-triangle ones as the mean of the triangle's three
vertices. A triangle takes the region its vertices share, by majority (the
region of its first vertex where all three differ); vertices outside every
region given a value take ``default``. A file with as many values as the mesh
has vertices is per vertex, else with as many as triangles per triangle.

:func:`parse_field` checks a field's table when the scene is read (keys, files,
region names, numbers); :meth:`Field.per_triangle` makes its (T,) values on a
mesh (lengths and the final range). Both raise :class:`FieldError`, whose
message the scene turns into its one-line problem.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import not_valid
from .surfaces import load_gifti

__all__ = [
    "Bump",
    "Field",
    "FieldError",
    "LabelFile",
    "parse_field",
    "read_labels",
    "read_overlay",
    "triangle_labels",
    "vertex_to_triangle",
]

#: Overlay formats by name ending; any other name is read as FreeSurfer morph data.
OVERLAY_KINDS = ".npy, .gii, .gii.gz, .mgh, .mgz or FreeSurfer morph data (lh.curv, lh.thickness, *.sulc, ...)"
_LABEL_KINDS = ".annot, .label, .label.gii or an integer .npy"

_BASES = ("value", "file", "labels")
_KEYS = ("value", "file", "labels", "values", "default", "scale", "bumps")
_BUMP_KEYS = ("center", "radius", "amplitude")
#: Region names listed in a message, at most.
_SHOWN = 12


class FieldError(ValueError):
    """A field that cannot be used; the message says what is wrong and what is valid."""


def _nibabel():
    from .errors import CortexwarpError
    from .optional import require

    try:
        return require("nibabel", "reading GIfTI and FreeSurfer files")
    except CortexwarpError as e:
        raise FieldError(str(e)) from None


def read_overlay(path: str | os.PathLike) -> np.ndarray:
    """(N,) float64 values of an overlay file: one per vertex or per triangle (formats in the module docstring)."""
    path = Path(path)
    name = path.name.lower()
    try:
        with _quiet():
            data = _read_overlay(path, name)
    except FieldError:
        raise
    except Exception as exc:
        raise FieldError(f"{not_valid(str(path), 'overlay', exc)}; overlays are {OVERLAY_KINDS}") from None
    return _checked_overlay(np.asarray(data), path)


def _read_overlay(path: Path, name: str) -> np.ndarray:
    """The raw values of an overlay file, by its name ending (read_overlay handles the errors)."""
    if name.endswith(".npy"):
        data = np.load(path, allow_pickle=False)
    elif name.endswith((".gii", ".gii.gz")):
        image = load_gifti(path)
        arrays = [d for d in image.darrays if d.intent not in (1008, 1009)]  # not POINTSET / TRIANGLE
        if len(arrays) != 1:
            raise FieldError(f"{path}: a GIfTI overlay needs exactly one data array, found {len(arrays)}")
        data = arrays[0].data
    elif name.endswith((".mgh", ".mgz")):
        data = np.asanyarray(_nibabel().load(path).dataobj)
    else:
        data = _nibabel().freesurfer.read_morph_data(path)
    return data


def _checked_overlay(data: np.ndarray, path: Path) -> np.ndarray:
    """(N,) float64 finite values of an overlay, else FieldError."""
    if data.dtype.kind not in "iuf":
        raise FieldError(f"{path}: an overlay holds numbers, got {data.dtype} values")
    data = np.squeeze(data)
    if data.ndim != 1:
        raise FieldError(f"{path}: an overlay holds one number per vertex or per triangle, got shape {np.shape(data)}")
    data = data.astype(np.float64)
    bad = np.flatnonzero(~np.isfinite(data))
    if bad.size:
        raise FieldError(f"{path}: {bad.size} values are NaN or infinite, the first at index {bad[0]}; valid: finite numbers")
    return data


@dataclass(frozen=True, eq=False)
class LabelFile:
    """Regions read from a label file.

    Attributes:
        labels: (N,) int64 region index of each vertex (or triangle), -1 outside every region;
            for a FreeSurfer ``.label``, None (see ``vertices``).
        names: the region names, ``names[i]`` for index i.
        vertices: for a ``.label`` file, the (K,) int64 vertices of its one region; else None.
    """

    labels: np.ndarray | None
    names: tuple[str, ...]
    vertices: np.ndarray | None = None

    def per_vertex(self, num_vertices: int, path: Path) -> np.ndarray:
        """(num_vertices,) region index of each vertex (a ``.label`` file's vertices must be in range)."""
        if self.vertices is None:
            return self.labels
        if self.vertices.size and (self.vertices.min() < 0 or self.vertices.max() >= num_vertices):
            raise FieldError(
                f"{path}: the label names vertex {int(self.vertices.max())}, but the mesh has {num_vertices} vertices"
            )
        labels = np.full(num_vertices, -1, dtype=np.int64)
        labels[self.vertices] = 0
        return labels


def _region_name(path: Path) -> str:
    """A ``.label`` file's region: its name without the hemisphere prefix and the ending (lh.V1.label -> V1)."""
    stem = path.name[: -len(".label")]
    for prefix in ("lh.", "rh."):
        if stem.startswith(prefix):
            return stem[len(prefix) :]
    return stem


def read_labels(path: str | os.PathLike) -> LabelFile:
    """The regions of a label file (formats in the module docstring)."""
    path = Path(path)
    name = path.name.lower()
    try:
        with _quiet():
            return _read_labels(path, name)
    except FieldError:
        raise
    except Exception as exc:
        raise FieldError(f"{not_valid(str(path), 'label', exc)}; label files are {_LABEL_KINDS}") from None


def _quiet():
    """Silence the numeric warnings a reader gives on a corrupt file (its error says enough)."""
    import contextlib
    import warnings

    stack = contextlib.ExitStack()
    stack.enter_context(warnings.catch_warnings())
    warnings.simplefilter("ignore", RuntimeWarning)
    stack.enter_context(np.errstate(all="ignore"))
    return stack


def _read_labels(path: Path, name: str) -> LabelFile:
    """The regions of a label file, by its name ending (read_labels handles the errors)."""
    if name.endswith(".annot"):
        labels, _ctab, names = _nibabel().freesurfer.read_annot(path)
        text = tuple(n.decode("utf-8", "replace") if isinstance(n, bytes) else str(n) for n in names)
        return LabelFile(np.asarray(labels, dtype=np.int64), text)
    if name.endswith(".label"):
        vertices = _nibabel().freesurfer.read_label(path)
        return LabelFile(None, (_region_name(path),), np.asarray(vertices, dtype=np.int64))
    if name.endswith((".gii", ".gii.gz")):
        image = load_gifti(path)
        if len(image.darrays) != 1:
            raise FieldError(f"{path}: a GIfTI label file needs exactly one data array, found {len(image.darrays)}")
        keys = np.asarray(image.darrays[0].data).reshape(-1)
        table = image.labeltable.get_labels_as_dict() if image.labeltable is not None else {}
        return _integer_labels(keys, path, {int(k): str(v) for k, v in table.items()})
    if name.endswith(".npy"):
        return _integer_labels(np.load(path, allow_pickle=False), path, {})
    raise FieldError(f"{path}: unknown label format; valid: {_LABEL_KINDS}")


def _integer_labels(keys: np.ndarray, path: Path, table: dict[int, str]) -> LabelFile:
    """Integer label keys as regions: named by ``table`` where it has them, else by the integer."""
    keys = np.asarray(keys)
    if keys.dtype.kind not in "iu" or keys.ndim != 1:
        raise FieldError(f"{path}: labels must be a 1-D array of integers, got {keys.dtype} with shape {keys.shape}")
    unique, index = np.unique(keys, return_inverse=True)
    names = tuple(table.get(int(k), str(int(k))) for k in unique)
    return LabelFile(index.astype(np.int64), names)


def vertex_to_triangle(values: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(T,) float64: each triangle's mean of its three vertices' ``values`` (V,)."""
    return np.asarray(values, dtype=np.float64)[np.asarray(faces)].mean(axis=1)


def _majority(labels: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(T,) the label two or three of a triangle's vertices share, else its first vertex's."""
    a, b, c = (labels[faces[:, k]] for k in range(3))
    return np.where((b == c) & (a != b), b, a)


def triangle_labels(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, tuple[str, ...]]:
    """(T,) int64 region index of each triangle of a mesh (-1 outside every region), and the region names.

    Labels per vertex go to triangles by majority (:func:`_majority`); a file with one label per
    triangle is used as is. Raises FieldError when the file's length fits neither.
    """
    path = Path(path)
    faces = np.asarray(faces)
    found = read_labels(path)
    labels = found.per_vertex(len(vertices), path)
    if len(labels) == len(vertices):
        return _majority(labels, faces), found.names
    if len(labels) == len(faces):
        return labels, found.names
    raise FieldError(_length_problem(path, len(labels), len(vertices), len(faces)))


def _length_problem(path: Path, n: int, num_vertices: int, num_triangles: int) -> str:
    return (
        f"{path.name} has {n} values, but the mesh has {num_vertices} vertices and {num_triangles} triangles; "
        "give one value per vertex or one per triangle"
    )


@dataclass(frozen=True)
class Bump:
    """A smooth bump added to a field: ``amplitude * (1 + cos(pi d / radius)) / 2`` within ``radius``."""

    center: tuple[float, float, float]
    """Centre [length], a point on or near the surface."""
    radius: float
    """Radius [length], > 0."""
    amplitude: float
    """Value added at the centre [the parameter's unit]; may be negative."""

    def weights(self, points: np.ndarray) -> np.ndarray:
        """(N,) the bump's window at ``points`` (N, 3): 1 at the centre, 0 from ``radius`` on."""
        d = np.linalg.norm(points - np.asarray(self.center), axis=1) / self.radius
        return np.where(d < 1.0, 0.5 * (1.0 + np.cos(np.pi * np.minimum(d, 1.0))), 0.0)


@dataclass(frozen=True)
class Field:
    """A per-triangle parameter field as a scene gives it (see the module docstring).

    Attributes:
        value: the constant base, or None.
        file: the overlay file (absolute), or None.
        labels: the label file (absolute), or None.
        values: (region name, value) pairs of a labels base.
        default: the value outside the listed regions (labels base).
        scale: factor applied to a file's values [1].
        bumps: bumps added to the base.
    """

    value: float | None = None
    file: Path | None = None
    labels: Path | None = None
    values: tuple[tuple[str, float], ...] = ()
    default: float | None = None
    scale: float = 1.0
    bumps: tuple[Bump, ...] = ()
    rule: Any = field(default=None, compare=False, repr=False)
    """The parameter's range: an object with ``admits(array)`` and ``describe()``."""

    def to_table(self) -> dict[str, Any]:
        """The field as the TOML table that gives it back (paths as absolute strings)."""
        out: dict[str, Any] = {}
        if self.value is not None:
            out["value"] = self.value
        if self.file is not None:
            out["file"] = str(self.file)
            if self.scale != 1.0:
                out["scale"] = self.scale
        if self.labels is not None:
            out["labels"] = str(self.labels)
            out["values"] = dict(self.values)
            out["default"] = self.default
        if self.bumps:
            out["bumps"] = [{"center": list(b.center), "radius": b.radius, "amplitude": b.amplitude} for b in self.bumps]
        return out

    def per_triangle(self, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
        """(T,) float64 values of the field on a mesh; FieldError for a wrong length or values out of range."""
        vertices = np.asarray(vertices, dtype=np.float64)
        faces = np.asarray(faces)
        if self.value is not None:
            values = np.full(len(faces), float(self.value))
        elif self.file is not None:
            data = read_overlay(self.file) * self.scale
            if len(data) == len(vertices):
                values = vertex_to_triangle(data, faces)
            elif len(data) == len(faces):
                values = data
            else:
                raise FieldError(_length_problem(self.file, len(data), len(vertices), len(faces)))
        else:
            regions, names = triangle_labels(self.labels, vertices, faces)
            given = dict(self.values)
            table = np.array([given.get(n, self.default) for n in names] + [self.default], dtype=np.float64)
            values = table[np.where(regions >= 0, regions, len(names))]
        if self.bumps:
            centroids = vertices[faces].mean(axis=1)
            for bump in self.bumps:
                values = values + bump.amplitude * bump.weights(centroids)
        if self.rule is not None:
            bad = np.flatnonzero(~self.rule.admits(values))
            if bad.size:
                raise FieldError(
                    f"must be {self.rule.describe()} on every triangle; {bad.size} of {len(values)} triangles are not, "
                    f"the first {bad[0]}: {values[bad[0]]:g}"
                )
        return values


def _number(value: Any, key: str, rule: Any = None) -> float:
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))
    if not ok or not np.isfinite(float(value)) or (rule is not None and not rule.admits(float(value))):
        what = rule.describe() if rule is not None else "a finite number"
        raise FieldError(f"{key} must be {what}, got {value!r}")
    return float(value)


def _file(value: Any, base: Path, key: str, kinds: str) -> Path:
    if isinstance(value, os.PathLike):
        value = os.fspath(value)
    if not isinstance(value, str) or not value:
        raise FieldError(f"{key} must be the path of a file ({kinds}), got {value!r}")
    path = Path(os.path.abspath(base / Path(value).expanduser()))
    if not path.is_file():
        raise FieldError(f"{key}: file not found: {path}; valid: {kinds}")
    return path


def _bumps(value: Any) -> tuple[Bump, ...]:
    if not isinstance(value, (list, tuple)) or not all(isinstance(b, Mapping) for b in value):
        raise FieldError("bumps must be a list of tables { center = [x, y, z], radius = r, amplitude = a }")
    out = []
    for i, table in enumerate(value):
        unknown = sorted(set(table) - set(_BUMP_KEYS))
        missing = [k for k in _BUMP_KEYS if k not in table]
        if unknown or missing:
            raise FieldError(
                f"bumps[{i}]: " + (f"unknown keys {', '.join(unknown)}" if unknown else f"missing {', '.join(missing)}")
                + f"; a bump has the keys {', '.join(_BUMP_KEYS)}"
            )
        center = table["center"]
        if not isinstance(center, (list, tuple, np.ndarray)) or len(center) != 3:
            raise FieldError(f"bumps[{i}].center must be a list of 3 numbers [length], got {center!r}")
        center = tuple(_number(c, f"bumps[{i}].center") for c in center)
        radius = _number(table["radius"], f"bumps[{i}].radius")
        if radius <= 0:
            raise FieldError(f"bumps[{i}].radius must be a number > 0 [length], got {table['radius']!r}")
        out.append(Bump(center, radius, _number(table["amplitude"], f"bumps[{i}].amplitude")))
    return tuple(out)


def parse_field(table: Mapping[str, Any], *, base: Path, rule: Any = None) -> Field:
    """A :class:`Field` from its TOML table; relative paths are relative to ``base``.

    ``rule`` (with ``admits`` and ``describe``) is the parameter's range: it checks
    ``value``, ``default`` and every region value now, and the values on the mesh later.
    Raises FieldError naming the first problem and what is valid.
    """
    unknown = sorted(set(table) - set(_KEYS))
    if unknown:
        raise FieldError(f"unknown key {unknown[0]!r} in the field; valid: {', '.join(_KEYS)}")
    bases = [k for k in _BASES if k in table]
    if len(bases) != 1:
        given = f"got {', '.join(bases)}" if bases else "got none"
        raise FieldError(f"a field needs exactly one of value, file or labels ({given})")
    base_key = bases[0]
    if base_key != "labels":
        stray = [k for k in ("values", "default") if k in table]
        if stray:
            raise FieldError(f"{stray[0]} goes with labels only")
    if base_key != "file" and "scale" in table:
        raise FieldError("scale goes with file only")
    bumps = _bumps(table["bumps"]) if "bumps" in table else ()
    if base_key == "value":
        return Field(value=_number(table["value"], "value", rule), bumps=bumps, rule=rule)
    if base_key == "file":
        path = _file(table["file"], base, "file", OVERLAY_KINDS)
        scale = _number(table.get("scale", 1.0), "scale")
        read_overlay(path)  # the file's own problems now, its length on the mesh
        return Field(file=path, scale=scale, bumps=bumps, rule=rule)
    path = _file(table["labels"], base, "labels", _LABEL_KINDS)
    if "default" not in table:
        raise FieldError("default is required with labels: the value outside the listed regions")
    default = _number(table["default"], "default", rule)
    given = table.get("values", {})
    if not isinstance(given, Mapping):
        raise FieldError(f"values must be a table {{ region = value, ... }}, got {given!r}")
    names = read_labels(path).names
    missing = [str(k) for k in given if str(k) not in names]
    if missing:
        shown = ", ".join(names[:_SHOWN]) + (f", ... ({len(names)} in all)" if len(names) > _SHOWN else "")
        raise FieldError(f"unknown regions {', '.join(missing)} in values; {path.name} has: {shown}")
    values = tuple((str(k), _number(v, f"values.{k}", rule)) for k, v in given.items())
    return Field(labels=path, values=values, default=default, bumps=bumps, rule=rule)
