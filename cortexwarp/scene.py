"""Scenes: what to simulate, read from a TOML file or given from Python.

A scene has the sections ``[mesh]`` (with ``[mesh.phantom]``), ``[model]``,
``[solver]`` and ``[output]``, and the optional constraint sections ``[skull]``
(with ``[skull.ellipsoid]`` and ``[skull.inner_ellipsoid]``) and
``[self_intersection]``; ``docs/scene-format.md`` is the full reference.
The schema is strict: unknown sections and keys, wrong types and values out of
range are all collected and raised together as one :class:`SceneError`, one
line per problem, ``"<file>: <dotted.key>: <what is wrong; what is valid>"``.

This module holds :class:`Scene` and :func:`load_scene`; the work is split by job:
the sections and their registry in :mod:`cortexwarp.scene_schema`, the checks of
single values in :mod:`cortexwarp.scene_validate`, the resolution of layers
(file, overrides, Python) in :mod:`cortexwarp.overrides`, the TOML reader and
writer in :mod:`cortexwarp.toml_io` and the initial mesh in
:mod:`cortexwarp.scene_mesh`.
"""

from __future__ import annotations

import dataclasses
import inspect
import os
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .errors import SceneError
from .overrides import _parse_overrides, _Resolver
from .scene_mesh import build_mesh
from .scene_schema import (
    _FIELD_KEYS,
    _SECTIONS,
    EllipsoidParams,
    MeshParams,
    ModelParams,
    OutputParams,
    PhantomParams,
    SelfIntersectionParams,
    SkullParams,
    SolverParams,
    _raw,
    _top_sections,
    _triangle_count_problems,
)
from .scene_validate import _PHANTOM, _cwd_origin, _is_field, _Origin, _show
from .toml_io import read_toml, toml_text

__all__ = [
    "Scene",
    "load_scene",
    "MeshParams",
    "PhantomParams",
    "ModelParams",
    "SolverParams",
    "OutputParams",
    "SkullParams",
    "EllipsoidParams",
    "SelfIntersectionParams",
]


class Scene:
    """A resolved scene: every section validated, every default filled in.

    ``Scene()`` is the built-in default scene (the phantom with the paper's
    parameters). Give sections as keyword arguments, each a dict of the same
    keys as the TOML section (or the section's parameter object); ``mesh`` may
    also be a ready :class:`~cortexwarp.TriangleMesh`, used as is, or a surface file's
    path (``mesh="brain.ply"``, as ``mesh.source``). ``model``'s
    ``growth_rate`` and ``carrying_capacity`` may be (T,) numpy arrays, one
    value per triangle. Problems raise :class:`SceneError`, prefixed ``<scene>``.
    Relative paths are relative to the folder of ``path`` if given, else to the
    current directory. ``path`` (the scene file, if any) also gives the name.

    Attributes:
        mesh: :class:`MeshParams`, or the ready TriangleMesh given.
        model: :class:`ModelParams`.
        solver: :class:`SolverParams`.
        output: :class:`OutputParams`.
        skull: :class:`SkullParams`, or None when ``[skull]`` is not given (no skull constraint).
        self_intersection: :class:`SelfIntersectionParams`, or None when ``[self_intersection]``
            is not given (no self-intersection constraint; so is ``enabled = false``).
        path: the scene file, or None.

    Two scenes are equal when all their sections are; path and name are not compared.
    """

    mesh: Any
    model: ModelParams
    solver: SolverParams
    output: OutputParams
    skull: SkullParams | None
    self_intersection: SelfIntersectionParams | None
    path: Path | None

    def __init__(self, *, path: str | os.PathLike | None = None, **sections: Any):
        if path is None:
            origin = _cwd_origin("<scene>", 0, library=True)
        else:
            path = Path(path)
            origin = _Origin("<scene>", Path(os.path.abspath(path)).parent, "the folder of the scene file", True, 0)
        layer: dict[str, Any] = {}
        problems: list[str] = []
        ready = None
        for name, value in sections.items():
            if value is None:
                continue
            cls = _SECTIONS.get(name) if "." not in name else None
            if isinstance(value, Mapping) or (cls is not None and isinstance(value, cls)):
                layer[name] = value
            elif name == "mesh" and _is_triangle_mesh(value):
                ready = value
            elif name == "mesh" and isinstance(value, (str, os.PathLike)):
                layer[name] = {"source": os.fspath(value)}  # a surface file, as mesh.source
            elif cls is None:
                layer[name] = value  # reported as an unknown section
            else:
                extra = " or a TriangleMesh" if name == "mesh" else ""
                problems.append(origin.problem(name, f"must be a dict of [{name}] keys, a {cls.__name__}{extra}, got {_show(value)}"))
        resolver = _Resolver()
        resolver.problems.extend(problems)
        resolver.add(layer, origin)
        self._setup(path, "<scene>", resolver, ready)

    def _setup(self, path: Path | None, label: str, resolver: _Resolver, ready: Any) -> None:
        """Build every section from ``resolver``; raise SceneError with all problems."""
        if ready is not None and "mesh" in resolver.tables:
            if "mesh.source" in resolver.entries:
                ready = None
            else:
                key = next((d for d in resolver.entries if d.startswith("mesh.")), "mesh")
                resolver.problems.append(
                    resolver.tables["mesh"][-1].problem(key, "the scene's mesh is a TriangleMesh given in Python; set mesh.source to replace it")
                )
        resolver.set_aside_phantom()
        resolver.set_aside_default_beta()
        before = len(resolver.problems)
        built = {"mesh": resolver.build("mesh")}
        mesh_ok = len(resolver.problems) == before
        built.update((name, resolver.build(name)) for name in _top_sections() if name != "mesh")
        if ready is not None:
            built["mesh"] = ready
            count = len(ready.faces)
        elif built["mesh"].source == _PHANTOM and mesh_ok:
            count = 20 * 4 ** built["mesh"].phantom.subdivisions
        else:
            count = None  # a file: checked by build_mesh
        if count is not None:
            resolver.problems.extend(_triangle_count_problems(built["model"], count, resolver.origin_of))
        if resolver.problems:
            raise SceneError(resolver.problems)
        self.path = path
        self._label = label
        for name, params in built.items():
            setattr(self, name, params)

    @classmethod
    def _resolve(cls, path: Path | None, label: str, resolver: _Resolver, ready: Any = None) -> Scene:
        scene = cls.__new__(cls)
        scene._setup(path, label, resolver, ready)
        return scene

    @property
    def name(self) -> str:
        """The scene file's stem, or ``"default"``."""
        return self.path.stem if self.path is not None else "default"

    def build_mesh(self):
        """The initial surface as a :class:`~cortexwarp.TriangleMesh` (built anew on each call).

        The phantom from :func:`cortexwarp.make_phantom` scaled by ``mesh.scale``,
        the mesh file read with that scale, or the ready mesh given. Raises
        MeshError for a bad file, SceneError when a per-triangle array does not
        match the triangle count.
        """
        return build_mesh(self.mesh, self.model, self._label)

    def model_fields(self, mesh) -> dict[str, Any]:
        """``growth_rate`` and ``carrying_capacity`` for ``mesh``: the number or (T,) array given,
        or a field (:mod:`cortexwarp.fields`) evaluated on the mesh as a (T,) float64 array.

        Raises SceneError, one line per field that does not fit the mesh (length, range).
        """
        from .fields import FieldError

        label = _Origin(self._label, Path.cwd(), "", True, 0)
        out: dict[str, Any] = {}
        problems = []
        for name in _FIELD_KEYS:
            value = getattr(self.model, name)
            if _is_field(value):
                try:
                    value = value.per_triangle(mesh.vertices, mesh.faces)
                except FieldError as e:
                    problems.append(label.problem(f"model.{name}", str(e)))
            out[name] = value
        if problems:
            raise SceneError(problems)
        return out

    def with_overrides(self, overrides: Any) -> Scene:
        """A new scene with ``overrides`` applied (as in :func:`load_scene`; relative paths
        are relative to the current directory)."""
        resolver = _Resolver()
        base = _Origin(self._label, Path.cwd(), "the current directory", True, 0)
        resolver.add({name: _raw(p, name) for name, p in self._sections().items() if dataclasses.is_dataclass(p)}, base)
        layer, problems = _parse_overrides(overrides)
        resolver.problems.extend(problems)
        resolver.add(layer, _cwd_origin("-o", 1, library=isinstance(overrides, Mapping)))
        ready = None if isinstance(self.mesh, MeshParams) else self.mesh
        return Scene._resolve(self.path, self._label, resolver, ready)

    def _sections(self) -> dict[str, Any]:
        return {name: getattr(self, name) for name in _top_sections()}

    def to_dict(self) -> dict[str, Any]:
        """The resolved scene as a nested dict of plain values.

        Paths are absolute strings; ``output.dir`` is None when not set; tuples are
        lists; a per-triangle array is the string ``"<array of T values in [lo, hi]>"``;
        a ready TriangleMesh is ``{"source": "<TriangleMesh NAME: V vertices, T triangles>"}``;
        ``[mesh.phantom]`` is left out when the source is a file, and sections that are
        None (``skull``, ``self_intersection``, ``skull.ellipsoid``, ... not given) are left out.
        """
        out: dict[str, Any] = {}
        for name, params in self._sections().items():
            if params is None:
                continue
            if dataclasses.is_dataclass(params):
                out[name] = _plain(_raw(params, name))
            else:
                out[name] = {"source": f"<TriangleMesh {params.name}: {len(params.vertices)} vertices, {len(params.faces)} triangles>"}
        return out

    def to_toml(self) -> str:
        """The resolved scene as TOML text; :func:`load_scene` of it gives an equal scene
        (unless it holds per-triangle arrays or a ready mesh, which TOML cannot carry)."""
        return toml_text(self.to_dict(), f"# cortexwarp scene {self.name!r}, resolved: every key, defaults filled in")

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Scene):
            return NotImplemented
        return all(_same(a, b) for a, b in zip(self._sections().values(), other._sections().values()))

    def __repr__(self) -> str:
        body = ", ".join(f"{name}={value!r}" for name, value in self._sections().items())
        return f"Scene(name={self.name!r}, {body})"


def _signature() -> inspect.Signature:
    """Scene's signature as the registry gives it: one keyword per top-level section, then path."""
    kw = inspect.Parameter.KEYWORD_ONLY
    params = [inspect.Parameter("self", inspect.Parameter.POSITIONAL_OR_KEYWORD)]
    params += [inspect.Parameter(name, kw, default=None) for name in _top_sections()]
    params.append(inspect.Parameter("path", kw, default=None))
    return inspect.Signature(params)


Scene.__init__.__signature__ = _signature()  # type: ignore[attr-defined]


def _is_triangle_mesh(value: Any) -> bool:
    from .mesh import TriangleMesh

    return isinstance(value, TriangleMesh)


def _same(a: Any, b: Any) -> bool:
    """Equality of section values, arrays compared element-wise."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.shape == b.shape and bool(np.all(a == b))
    if dataclasses.is_dataclass(a) and not isinstance(a, type):
        return type(a) is type(b) and all(_same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    if hasattr(a, "vertices") and hasattr(a, "faces"):
        return a is b or (
            hasattr(b, "vertices") and _same(np.asarray(a.vertices), np.asarray(b.vertices)) and _same(np.asarray(a.faces), np.asarray(b.faces))
        )
    return bool(a == b)


def _plain(value: Any) -> Any:
    """A value of :func:`_raw`'s dict as plain data: paths as strings, tuples as lists, arrays summarized."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return f"<array of {value.size} values in [{value.min():g}, {value.max():g}]>"
    if _is_field(value):
        return value.to_table()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    return value


def load_scene(path: str | os.PathLike, *, overrides: Any = None) -> Scene:
    """Read, validate and resolve a TOML scene file.

    Args:
        path: the scene file; relative paths inside it are relative to its folder. A
            string holding a line break is the scene's TOML text itself (as ``frames.h5``
            stores it in its ``scene`` attribute); its relative paths are relative to the
            current directory.
        overrides: ``{"model.growth_rate": 0.004}`` (values as given) or a list of
            ``"model.growth_rate=0.004"`` strings as ``-o`` gives them (each value
            parsed as a TOML value, else taken as a string). Applied over the
            file, validated the same way; relative paths are relative to the
            current directory.

    Raises:
        SceneError: listing every problem of the file and the overrides.
    """
    resolver = _Resolver()
    if isinstance(path, str) and "\n" in path:
        try:
            data = tomllib.loads(path.removeprefix("\ufeff"))
        except tomllib.TOMLDecodeError as e:
            raise SceneError([f"<scene text>: invalid TOML: {e}"]) from None
        resolver.add(data, _cwd_origin("<scene text>", 0, library=False))
        if overrides is not None:
            layer, problems = _parse_overrides(overrides)
            resolver.problems.extend(problems)
            resolver.add(layer, _cwd_origin("-o", 1, library=isinstance(overrides, Mapping)))
        return Scene._resolve(None, "<scene text>", resolver)
    path = Path(path)
    label = str(path)
    try:
        data = read_toml(path, "scene")
    except SceneError as e:
        resolver.problems.extend(e.problems)
    else:
        resolver.add(data, _Origin(label, Path(os.path.abspath(path)).parent, "the folder of the scene file", False, 0))
    if overrides is not None:
        layer, problems = _parse_overrides(overrides)
        resolver.problems.extend(problems)
        resolver.add(layer, _cwd_origin("-o", 1, library=isinstance(overrides, Mapping)))
    return Scene._resolve(path, label, resolver)
