"""Scenes: what to simulate, read from a TOML file or given from Python.

A scene has the sections ``[mesh]`` (with ``[mesh.phantom]``), ``[model]``,
``[solver]`` and ``[output]``, and the optional constraint sections ``[skull]``
(with ``[skull.ellipsoid]`` and ``[skull.inner_ellipsoid]``) and
``[self_intersection]``; ``docs/scene-format.md`` is the full reference.
The schema is strict: unknown sections and keys, wrong types and values out of
range are all collected and raised together as one :class:`SceneError`, one
line per problem, ``"<file>: <dotted.key>: <what is wrong; what is valid>"``.

The schema is the registry ``_SECTIONS`` (dotted section name -> parameter
dataclass). Each dataclass field is one key: its default is the key's default,
its ``metadata["check"]`` validates and converts a value, and the docstring
under it gives unit and meaning. A section ``"a.b"`` is the field ``b`` of
section ``"a"``. A key without a default is required. A section named in
``_OPTIONAL`` is None unless given (in the file, the Python call or an
override); every other section is always built. Adding a section is adding a
dataclass and its registry entry.

Units: length is the unit of the mesh coordinates (millimetres for the
phantom), time is the model's time unit (one step advances it by ``dt``) and
mass is ``density`` times area.
"""

from __future__ import annotations

import dataclasses
import difflib
import inspect
import math
import numbers
import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import SceneError
from .masks import MASK_SUFFIXES, _affine_problem, _mask_suffix
from .phantom import PHANTOM_SHAPES, SHAPE_DEFAULTS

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

#: ``mesh.source`` value that selects the built-in phantom instead of a file.
_PHANTOM = "phantom"


# ---------------------------------------------------------------------------
# Checks: each validates one value and returns it converted, or raises _Invalid.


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


# ---------------------------------------------------------------------------
# The sections.


@dataclass(frozen=True)
class PhantomParams:
    """``[mesh.phantom]``: the built-in phantom (see :func:`cortexwarp.make_phantom`).

    ``radii`` and ``amplitude`` not given (None) take the shape's defaults
    (:data:`cortexwarp.phantom.SHAPE_DEFAULTS`) when the object is made, so a
    built PhantomParams always holds numbers.
    """

    shape: str = _key("fetal", _Choice(PHANTOM_SHAPES))
    """``"fetal"``: the cortical plate of a fetal brain at about 22-26 gestational weeks
    (``docs/phantom.md``); ``"ellipsoid"``: an ellipsoid with a smooth radial variation."""

    subdivisions: int = _key(5, _Number(lo=0, hi=9, integer=True))
    """Icosphere subdivision level; the phantom has ``20 * 4**subdivisions`` triangles (5: 20,480)."""

    radii: tuple[float, float, float] | None = _key(None, _OrUnset(_Vector(3, _Number(lo=0, lo_open=True))))
    """Size along front-back, left-right, bottom-top [mm]: for ``"fetal"`` half the length, width
    and height (default (36.5, 28.75, 23.75)), for ``"ellipsoid"`` the semi-axes (default (34, 27, 23))."""

    amplitude: float | None = _key(None, _OrUnset(_Number(lo=0, hi=0.3)))
    """Relative size of the seed's smooth radial shape variation [1] (0: none);
    default 0.03 for ``"fetal"``, 0.06 for ``"ellipsoid"``."""

    seed: int = _key(0, _Number(lo=0, integer=True))
    """Seed of the random shape variation; equal seeds give identical meshes."""

    def __post_init__(self) -> None:
        defaults = SHAPE_DEFAULTS.get(self.shape)
        for name in ("radii", "amplitude"):
            if getattr(self, name) is None and defaults is not None:
                object.__setattr__(self, name, defaults[name])


@dataclass(frozen=True)
class PerturbParams:
    """``[mesh.perturb]``: push a smooth patch of the initial surface inward along the normal.

    Each vertex within ``radius`` of ``center`` moves by ``depth * w(d / radius)`` against its
    area-weighted normal, d its distance to ``center`` and w(r) = (1 + cos(pi r)) / 2 (1 at the
    centre, 0 with zero slope at the rim). Applied after ``mesh.scale``. All keys are required.
    """

    center: tuple[float, float, float] = _required(_Vector(3, _Number()))
    """Centre of the patch [length], a point on or near the surface."""

    radius: float = _required(_Number(lo=0, lo_open=True))
    """Radius of the patch [length]."""

    depth: float = _required(_Number(lo=0))
    """How far the centre of the patch is pushed in [length]."""


@dataclass(frozen=True)
class MeshParams:
    """``[mesh]``: the initial surface, stress-free at t = 0."""

    source: str | Path = _key(_PHANTOM, _MeshSource())
    """``"phantom"`` (the built-in phantom) or the absolute path of a mesh file
    (in a scene file: relative to that file's folder)."""

    scale: float = _key(1.0, _Number(lo=0, lo_open=True))
    """Factor multiplying every coordinate of the mesh [1]."""

    phantom: PhantomParams = field(default_factory=PhantomParams)
    """Options of the phantom (used only when ``source`` is ``"phantom"``)."""

    perturb: PerturbParams | None = None
    """A smooth patch pushed inward (``[mesh.perturb]``), for any source; None: none."""

    frame: int | None = _key(None, _OrUnset(_Number(lo=0, integer=True)))
    """With a run's ``frames.h5`` as ``source``: the frame to start from (0 is that run's
    initial mesh); not set: its last frame. The rest state comes from that run's
    checkpoint of the frame where it has one, else it is measured on the frame (see
    ``docs/outputs.md``, *Restart from a frame of another run*)."""


@dataclass(frozen=True)
class ModelParams:
    """``[model]``: the folding model's constants (``docs/model.md``).

    ``growth_rate`` and ``carrying_capacity`` are a float, a field
    (:class:`cortexwarp.fields.Field`: a table naming an overlay file, region
    labels or bumps, evaluated on the mesh by :meth:`Scene.model_fields`), or from
    Python a read-only (T,) float64 array with one value per triangle. The
    stiffnesses, relaxation times, density and damping are one number each.
    """

    elastic_stiffness: float = _key(1.0, _Number(lo=0))
    """K_c, stiffness of the edge springs [force per unit strain]; 0 switches them off."""

    elastic_relaxation_time: float = _key(1000.0, _Number(lo=0, lo_open=True, inf=True))
    """tau_ce, time constant of the edges' plastic relaxation [time]; inf: no plasticity."""

    bending_stiffness: float = _key(5.0, _Number(lo=0))
    """K_b, stiffness of the bending (flap) springs [force per unit strain]; 0 switches them off."""

    bending_relaxation_time: float = _key(1000.0, _Number(lo=0, lo_open=True, inf=True))
    """tau_cb, time constant of the flaps' plastic relaxation [time]; inf: no plasticity."""

    growth_rate: float | np.ndarray = _key(0.002, _Number(lo=0, per_triangle=True))
    """m, Malthusian parameter of the logistic growth of each triangle's rest area [1/time]; 0: no growth."""

    carrying_capacity: float | np.ndarray = _key(3.0, _Number(lo=0, lo_open=True, per_triangle=True))
    """k, the rest area each triangle grows toward [length²]."""

    density: float = _key(1.0, _Number(lo=0, lo_open=True))
    """rho, mass per unit rest area [mass/length²]; vertex mass m_i = rho * A_i."""

    damping: float = _key(0.5, _Number(lo=0))
    """c, mass-proportional damping, force -c * m_i * v_i [1/time]; 0: undamped."""


@dataclass(frozen=True)
class _Integrator:
    """A time integrator's Newmark ``beta``: its default and the values it may take."""

    default_beta: float
    beta: _Number
    hint: str = ""

    def beta_problem(self, name: str, beta: float, given: Any) -> str | None:
        """Why ``beta`` (``given`` before conversion) is not valid for the integrator ``name``, or None."""
        if self.beta.admits(beta):
            return None
        return f'must be {self.beta.describe()} for integrator "{name}", got {_show(given)}{self.hint}'


#: Integrators by name, each with its ``beta`` rule.
_INTEGRATORS: dict[str, _Integrator] = {
    "newmark-explicit": _Integrator(0.0, _Number(lo=0, hi=0), '; use integrator = "newmark-implicit" for beta > 0'),
    "newmark-implicit": _Integrator(0.25, _Number(lo=0, hi=0.5, lo_open=True)),
}


@dataclass(frozen=True)
class SolverParams:
    """``[solver]``: time integration, run length, the implicit solve and the stability monitor.

    ``beta`` left unset (None) takes the integrator's default: 0 for
    ``"newmark-explicit"``, 1/4 for ``"newmark-implicit"``; in a scene it is
    always the float in effect. The ``newton_*`` and ``cg_*`` keys apply to
    ``"newmark-implicit"`` only and are ignored by the explicit integrator.
    """

    integrator: str = _key("newmark-explicit", _Choice(tuple(_INTEGRATORS)))
    """Time integrator: ``"newmark-explicit"`` (Newmark with beta = 0) or
    ``"newmark-implicit"`` (Newmark with beta > 0, a Newton solve per step)."""

    beta: float | None = _key(None, _OrUnset(_Number()))
    """Newmark beta [1]: must be 0 for ``"newmark-explicit"``, in (0, 1/2] for
    ``"newmark-implicit"``; None: the integrator's default (0, 1/4)."""

    gamma: float = _key(0.5, _Number(lo=0.5, hi=1))
    """Newmark gamma [1]; 1/2 is second-order accurate and undamped, more adds numerical damping."""

    dt: float = _key(0.05, _Number(lo=0, lo_open=True))
    """Time step [time]."""

    frames: int = _key(200, _Number(lo=1, integer=True))
    """Number of output frames after the initial one."""

    steps_per_frame: int = _key(100, _Number(lo=1, integer=True))
    """Steps between two frames (a frame is the paper's "iteration")."""

    newton_tolerance: float = _key(1e-6, _Number(lo=0, lo_open=True))
    """Relative residual at which a step's Newton solve stops [1]:
    ||M a - F|| <= newton_tolerance * (||F_spring|| + ||M a||), 2-norms over all vertices."""

    newton_max_iterations: int = _key(8, _Number(lo=1, integer=True))
    """Most Newton iterations per step; a solve that has not converged by then is a failure."""

    cg_tolerance: float = _key(1e-4, _Number(lo=0, lo_open=True))
    """Relative residual at which each linear (preconditioned CG) solve of a Newton iteration stops [1]."""

    cg_max_iterations: int = _key(100, _Number(lo=1, integer=True))
    """Most CG iterations per linear solve."""

    max_energy_growth: float = _key(10.0, _Number(lo=1, lo_open=True))
    """Stability monitor [1]: the run stops when the kinetic energy at the end of a frame exceeds
    this factor times max(its value at the end of the previous frame, an energy floor)."""

    max_step_displacement: float = _key(0.5, _Number(lo=0, lo_open=True))
    """Stability monitor [1]: the run stops when a vertex moves more than this fraction of the
    shortest initial edge in one step."""

    adaptive: bool = _key(False, _Flag())
    """Adaptive sub-stepping: halve the step when the monitor or the Newton solve fails, grow it
    back toward ``dt`` after successes; False: a failure stops the run."""

    def __post_init__(self) -> None:
        integrator = _INTEGRATORS.get(self.integrator)
        if self.beta is None and integrator is not None:
            object.__setattr__(self, "beta", integrator.default_beta)

    def _cross_check(self, given: Any) -> list[tuple[str, str]]:
        """Problems between keys, as (key, message); ``given(key)`` is a value as given."""
        problem = _INTEGRATORS[self.integrator].beta_problem(self.integrator, self.beta, given("beta"))
        return [("beta", problem)] if problem else []


@dataclass(frozen=True)
class OutputParams:
    """``[output]``: the run folder and its mesh snapshots."""

    dir: Path | None = _key(None, _OrUnset(_Folder()))
    """Run folder (absolute); None: ``runs/<scene name>`` in the current directory
    (in a scene file a relative path is relative to that file's folder)."""

    mesh_every: int = _key(10, _Number(lo=1, integer=True))
    """Frames between two mesh snapshots."""

    formats: tuple[str, ...] = _key(("vtu",), _Distinct(("vtu", "ply", "gifti", "freesurfer")))
    """Snapshot formats: ``"vtu"`` (ParaView series), ``"ply"``, ``"gifti"`` (GIfTI surfaces and
    per-vertex overlays for Freeview and Connectome Workbench) and ``"freesurfer"`` (a FreeSurfer
    surface and morph files of the last frame); empty: no snapshots."""

    checkpoint_every: int = _key(20, _Number(lo=0, integer=True))
    """Frames between two checkpoints (``checkpoints/frame_NNNNN.npz``, what ``--resume``
    continues from); the last frame always gets one; 0: none."""


@dataclass(frozen=True)
class EllipsoidParams:
    """``[skull.ellipsoid]`` / ``[skull.inner_ellipsoid]``: an ellipsoid with its axes along x, y, z.

    Its inside is the points p with sum(((p - center) / radii)²) <= 1. Both keys are required.
    """

    center: tuple[float, float, float] = _required(_Vector(3, _Number()))
    """Centre [length]."""

    radii: tuple[float, float, float] = _required(_Vector(3, _Number(lo=0, lo_open=True)))
    """Semi-axes along x, y, z [length]."""


#: ``skull.fit`` values: what an initial mesh that breaks the skull rule means.
_FITS = ("error", "shrink")


@dataclass(frozen=True)
class SkullParams:
    """``[skull]``: forbidden space that no vertex may enter (``docs/model.md``, *Constraints*).

    The skull is one of ``mask``, ``surface`` or ``ellipsoid``; ``inner_ellipsoid``
    adds a forbidden inner region, with any of them or alone. ``affine`` goes
    with a ``.npy`` mask (and only there), ``labels`` with a mask.
    """

    mask: Path | None = _key(None, _OrUnset(_File("a voxel mask file", MASK_SUFFIXES)))
    """Voxel image (absolute path; in a scene file relative to that file's folder): its non-zero
    voxels (or those of ``labels``) are forbidden, and so is everything outside the image."""

    affine: tuple[tuple[float, ...], ...] | None = _key(None, _OrUnset(_Affine()))
    """4 x 4 matrix, voxel index (i, j, k, 1) -> world [length]; required for a ``.npy`` mask
    (the other formats carry their own), None otherwise."""

    labels: tuple[int, ...] | None = _key(None, _OrUnset(_Integers()))
    """Label values of the mask whose voxels are forbidden; None: every non-zero voxel."""

    surface: Path | None = _key(None, _OrUnset(_File("a closed surface file")))
    """Closed surface, the skull's inner side (absolute path; any mesh format): outside it is forbidden."""

    ellipsoid: EllipsoidParams | None = None
    """Analytic skull: outside the ellipsoid is forbidden."""

    inner_ellipsoid: EllipsoidParams | None = None
    """Analytic forbidden inner region (ventricles): inside the ellipsoid is forbidden."""

    margin: float = _key(0.0, _Number(lo=0))
    """Distance from the forbidden region at which vertices are kept [length]."""

    fit: str = _key("error", _Choice(_FITS))
    """``"error"``: an initial mesh with vertices in forbidden space is an input error;
    ``"shrink"``: the initial mesh is scaled about its centroid until it fits."""

    def _cross_check(self, given: Any) -> list[tuple[str, str]]:
        """Problems between keys, as (key, message); key "" is the section itself."""
        problems = []
        skulls = [key for key in ("mask", "surface", "ellipsoid") if getattr(self, key) is not None]
        for key in skulls[1:]:
            problems.append((key, f"cannot be given with skull.{skulls[0]}: the skull is one of mask, surface or ellipsoid"))
        if not skulls and self.inner_ellipsoid is None:
            problems.append(("", "no forbidden region; give one of mask, surface or ellipsoid, and/or inner_ellipsoid"))
        suffix = _mask_suffix(self.mask) if self.mask is not None else None
        if suffix == ".npy" and self.affine is None:
            problems.append(("affine", f"required with a .npy mask; give {_Affine().describe()}"))
        elif suffix is None and self.affine is not None:
            problems.append(("affine", "only valid with a .npy mask, but there is no mask"))
        elif suffix != ".npy" and self.affine is not None:
            problems.append(("affine", f"only valid with a .npy mask; a {suffix} mask carries its own affine"))
        if self.labels is not None and self.mask is None:
            problems.append(("labels", "only valid with a mask (skull.mask)"))
        return problems


@dataclass(frozen=True)
class SelfIntersectionParams:
    """``[self_intersection]``: no two triangles that share no vertex may intersect."""

    enabled: bool = _key(True, _Flag())
    """Whether the rule is enforced; a given section is on unless it says ``enabled = false``."""

    thickness: float = _key(0.0, _Number(lo=0))
    """Range of the repulsion between non-adjacent parts of the surface [length]; 0: none."""

    initial: str = _key("error", _Choice(("error", "repair")))
    """An initial mesh that intersects itself: ``"error"`` refuses it; ``"repair"`` untangles it by
    local smoothing first (:func:`cortexwarp.repair.repair_self_intersections`) and reports what moved."""

    max_passes: int = _key(8, _Number(lo=1, integer=True))
    """Correction passes per step; then every moved vertex of a triangle pair that still
    intersects is put back to its position at the previous step."""

    clearance: float | None = _key(None, _OrUnset(_Number(lo=0)))
    """Least distance between two triangles that share no vertex [length]; None: 1/100 of the
    initial mesh's shortest edge (:mod:`cortexwarp.constraints` derives it and checks its range);
    0: touching is the only contact forbidden."""


#: The schema: dotted section name -> parameter dataclass, in the order sections are written.
_SECTIONS: dict[str, type] = {
    "mesh": MeshParams,
    "mesh.phantom": PhantomParams,
    "mesh.perturb": PerturbParams,
    "model": ModelParams,
    "solver": SolverParams,
    "output": OutputParams,
    "skull": SkullParams,
    "skull.ellipsoid": EllipsoidParams,
    "skull.inner_ellipsoid": EllipsoidParams,
    "self_intersection": SelfIntersectionParams,
}

#: Sections that are None unless given; the others are built, from defaults if need be.
_OPTIONAL: frozenset[str] = frozenset({"mesh.perturb", "skull", "skull.ellipsoid", "skull.inner_ellipsoid", "self_intersection"})


def _top_sections() -> list[str]:
    return [name for name in _SECTIONS if "." not in name]


# ---------------------------------------------------------------------------
# Resolution: layers of raw values (file, overrides) -> parameter objects.


def _unknown(name: str, valid: list[str], what: str) -> str:
    close = difflib.get_close_matches(name, valid, n=1)
    if close:
        return f'unknown {what}; did you mean "{close[0]}"?'
    return f"unknown {what}; valid: " + ", ".join(valid)


class _Resolver:
    """Collects the values of every layer, then builds the sections and their problems."""

    def __init__(self) -> None:
        self.entries: dict[str, tuple[Any, _Origin]] = {}
        self.history: dict[str, list[tuple[Any, _Origin]]] = {}
        self.tables: dict[str, list[_Origin]] = {}
        self.problems: list[str] = []
        self.layers: list[_Origin] = []

    def add(self, data: Mapping[str, Any], origin: _Origin) -> None:
        """Add one layer: a nested mapping {section: {key: value}}."""
        self.layers.append(origin)
        top = _top_sections()
        for name, table in data.items():
            if name not in top:
                self.problems.append(origin.problem(name, _unknown(name, top, "section")))
            else:
                self._add_table(name, table, origin)

    def _add_table(self, section: str, table: Any, origin: _Origin) -> None:
        if origin.library and isinstance(table, _SECTIONS[section]):
            table = _raw(table, section)
        if not isinstance(table, Mapping):
            self.problems.append(origin.problem(section, f"must be a table ([{section}]), got {_show(table)}"))
            return
        self.tables.setdefault(section, []).append(origin)
        keys = [f.name for f in dataclasses.fields(_SECTIONS[section])]
        for key, value in table.items():
            dotted = f"{section}.{key}"
            if dotted in _SECTIONS:
                self._add_table(dotted, value, origin)
            elif key in keys:
                self.entries[dotted] = (value, origin)
                self.history.setdefault(dotted, []).append((value, origin))
            else:
                self.problems.append(origin.problem(dotted, _unknown(key, keys, "key")))

    def set_aside_phantom(self) -> None:
        """With a file as mesh source, drop [mesh.phantom] given before that source
        (an override replacing the phantom); [mesh.phantom] given with or after it is a problem."""
        if "mesh.source" not in self.entries:
            return
        source, source_origin = self.entries["mesh.source"]
        if not isinstance(source, (str, os.PathLike)) or source == _PHANTOM:
            return
        later = [o for o in self.tables.get("mesh.phantom", []) if o.index >= source_origin.index]
        if later:
            self.problems.append(
                later[0].problem(
                    "mesh.phantom",
                    f'only valid with mesh.source = "{_PHANTOM}", but mesh.source is the file {_show(os.fspath(source))}; '
                    "remove the phantom options",
                )
            )
        self.tables.pop("mesh.phantom", None)
        for dotted in [d for d in self.entries if d.startswith("mesh.phantom.")]:
            del self.entries[dotted]

    def set_aside_default_beta(self) -> None:
        """Drop a beta that is the default of its integrator when a later layer sets the
        integrator (``-o solver.integrator=...`` on a file that spells the default beta out),
        so that beta follows the integrator; any other beta is kept and checked."""
        if "solver.beta" not in self.entries or "solver.integrator" not in self.entries:
            return
        beta, beta_origin = self.entries["solver.beta"]
        if self.entries["solver.integrator"][1].index <= beta_origin.index:
            return
        earlier = [value for value, origin in self.history["solver.integrator"] if origin.index <= beta_origin.index]
        name = earlier[-1] if earlier else SolverParams.integrator
        integrator = _INTEGRATORS.get(name) if isinstance(name, str) else None
        if integrator is not None and _is_real(beta) and beta == integrator.default_beta:
            del self.entries["solver.beta"]

    def build(self, section: str) -> Any:
        """The parameter object of ``section``: given values checked, defaults for the rest;
        None for an optional section not given, or one whose required keys are missing."""
        if section in _OPTIONAL and section not in self.tables:
            return None
        cls = _SECTIONS[section]
        values: dict[str, Any] = {}
        before = len(self.problems)
        missing = False
        for f in dataclasses.fields(cls):
            dotted = f"{section}.{f.name}"
            if dotted in _SECTIONS:
                values[f.name] = self.build(dotted)
            elif dotted in self.entries:
                value, origin = self.entries[dotted]
                try:
                    values[f.name] = f.metadata["check"].check(value, origin)
                except _Invalid as e:
                    self.problems.append(origin.problem(dotted, str(e)))
                    missing |= _is_required(f)
            elif _is_required(f):
                self.problems.append(self.origin_of(dotted).problem(dotted, f"required: give {f.metadata['check'].describe()}"))
                missing = True
        if missing:
            return None
        params = cls(**values)
        if len(self.problems) == before and hasattr(params, "_cross_check"):

            def given(key: str) -> Any:
                return self.entries.get(f"{section}.{key}", (getattr(params, key),))[0]

            for key, message in params._cross_check(given):
                dotted = f"{section}.{key}" if key else section
                self.problems.append(self.origin_of(dotted).problem(dotted, message))
        return params

    def origin_of(self, dotted: str) -> _Origin:
        """Origin of a key: where it was given, else where its section was last given, else the last layer."""
        if dotted in self.entries:
            return self.entries[dotted][1]
        return self.tables.get(dotted.rsplit(".", 1)[0], self.layers)[-1]


def _raw(params: Any, section: str) -> dict[str, Any]:
    """The parameter object of ``section`` as a nested dict of its values (building it from this
    gives it back); sub-sections that are None, and ``[mesh.phantom]`` when the mesh source is a
    file, are left out."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(params):
        value = getattr(params, f.name)
        dotted = f"{section}.{f.name}"
        if dotted not in _SECTIONS:
            out[f.name] = value
        elif value is not None and not (isinstance(params, MeshParams) and params.source != _PHANTOM):
            out[f.name] = _raw(value, dotted)
    return out


def _parse_overrides(overrides: Any) -> tuple[dict[str, Any], list[str]]:
    """Overrides as one nested layer, and the problems of their syntax.

    ``overrides`` is a mapping {"section.key": value} (values used as given) or
    a sequence of ``"section.key=value"`` strings (value parsed as TOML, else
    taken as a string).
    """
    if isinstance(overrides, Mapping):
        items = [(str(k), v) for k, v in overrides.items()]
        problems: list[str] = []
    elif isinstance(overrides, (list, tuple)) and all(isinstance(o, str) for o in overrides):
        items, problems = [], []
        for text in overrides:
            key, sep, value = text.partition("=")
            if not sep:
                problems.append(f"-o {text.strip()}: expected KEY=VALUE, e.g. -o model.growth_rate=0.004")
            else:
                items.append((key.strip(), _parse_value(value.strip())))
    else:
        raise TypeError("overrides must be a dict {'section.key': value} or a list of 'section.key=value' strings")
    layer: dict[str, Any] = {}
    for key, value in items:
        parts = key.split(".")
        if len(parts) < 2 or not all(parts):
            problems.append(f"-o {key}: expected a dotted key section.key, e.g. model.growth_rate")
            continue
        table = layer
        for part in parts[:-1]:
            if not isinstance(table.get(part), dict):
                table[part] = {}
            table = table[part]
        table[parts[-1]] = value
    return layer, problems


def _parse_value(text: str) -> Any:
    """A command-line value as a TOML value (number, inf, string, list, ...), else the raw text."""
    try:
        parsed = tomllib.loads("v = " + text)
    except tomllib.TOMLDecodeError:
        return text
    return parsed["v"] if len(parsed) == 1 else text


#: The keys of ``[model]`` that may vary per triangle: a number, a (T,) array from Python, or a field.
_FIELD_KEYS = ("growth_rate", "carrying_capacity")


def _triangle_count_problems(model: ModelParams, num_triangles: int, origin_of) -> list[str]:
    """Problems of per-triangle arrays whose length is not the mesh's triangle count."""
    problems = []
    for name in _FIELD_KEYS:
        value = getattr(model, name)
        if isinstance(value, np.ndarray) and value.size != num_triangles:
            problems.append(
                origin_of(f"model.{name}").problem(
                    f"model.{name}",
                    f"has {value.size} values, but the mesh has {num_triangles} triangles; "
                    "give one value per triangle or a single number",
                )
            )
    return problems


# ---------------------------------------------------------------------------
# The scene.


def _cwd_origin(label: str, index: int, *, library: bool) -> _Origin:
    return _Origin(label, Path.cwd(), "the current directory", library, index)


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
        from .mesh import TriangleMesh

        if isinstance(self.mesh, MeshParams) and self.mesh.frame is not None and not _is_run_frames(self.mesh.source):
            where = _Origin(self._label, Path.cwd(), "", True, 0)
            raise SceneError([where.problem("mesh.frame", "applies only to a run's frames.h5 as mesh.source; remove it")])
        if not isinstance(self.mesh, MeshParams):
            mesh = self.mesh
        elif self.mesh.source == _PHANTOM:
            from .phantom import make_phantom

            mesh = make_phantom(**{f.name: getattr(self.mesh.phantom, f.name) for f in dataclasses.fields(PhantomParams)})
            if self.mesh.scale != 1.0:
                mesh = TriangleMesh(mesh.vertices * self.mesh.scale, mesh.faces, name=f"{mesh.name} * {self.mesh.scale:g}")
        elif _is_run_frames(self.mesh.source):
            from .mesh import run_frame

            mesh, _ = run_frame(self.mesh.source, self.mesh.frame, scale=self.mesh.scale)
        else:
            mesh = TriangleMesh.from_file(self.mesh.source, scale=self.mesh.scale)
        label = _Origin(self._label, Path.cwd(), "", True, 0)
        perturb = self.mesh.perturb if isinstance(self.mesh, MeshParams) else None
        if perturb is not None:
            from .mesh import perturb_patch

            try:
                mesh = perturb_patch(mesh, center=perturb.center, radius=perturb.radius, depth=perturb.depth)
            except ValueError as e:
                raise SceneError([label.problem("mesh.perturb", str(e))]) from None
        problems = _triangle_count_problems(self.model, len(mesh.faces), lambda key: label)
        if problems:
            raise SceneError(problems)
        return mesh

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
        lines = [f"# cortexwarp scene {self.name!r}, resolved: every key, defaults filled in"]
        _emit(self.to_dict(), "", lines)
        return "\n".join(lines) + "\n"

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


def _is_field(value: Any) -> bool:
    from .fields import Field

    return isinstance(value, Field)


def _is_run_frames(source: Any) -> bool:
    """Whether a mesh source names a run's ``frames.h5`` (an HDF5 file: restart from one of its frames)."""
    return isinstance(source, Path) and source.suffix.lower() == ".h5"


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


# ---------------------------------------------------------------------------
# TOML text for the nested dict of a scene: tables of scalars and lists.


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


# ---------------------------------------------------------------------------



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
