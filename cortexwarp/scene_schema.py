"""The scene schema: one frozen dataclass per section, and the registry ``_SECTIONS``.

The registry maps a dotted section name to its parameter dataclass. Each
dataclass field is one key: its default is the key's default, its
``metadata["check"]`` (:mod:`cortexwarp.scene_validate`) validates and converts
a value, and the docstring under it gives unit and meaning. A section ``"a.b"``
is the field ``b`` of section ``"a"``. A key without a default is required. A
section named in ``_OPTIONAL`` is None unless given (in the file, the Python
call or an override); every other section is always built. Adding a section is
adding a dataclass and its registry entry; ``docs/scene-format.md`` is the
reference of every key. The section classes are public as :mod:`cortexwarp.scene` names.

Units: length is the unit of the mesh coordinates (millimetres for the
phantom), time is the model's time unit (one step advances it by ``dt``) and
mass is ``density`` times area.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .masks import MASK_SUFFIXES, _mask_suffix
from .phantom import PHANTOM_SHAPES, SHAPE_DEFAULTS
from .scene_validate import (
    _PHANTOM,
    _Affine,
    _Choice,
    _Distinct,
    _File,
    _Flag,
    _Folder,
    _Integers,
    _MeshSource,
    _Number,
    _OrUnset,
    _Vector,
    _key,
    _required,
    _show,
)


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

    pressure: float = _key(0.0, _Number())
    """P, pressure inside the closed surface, force P * A_t * n_t on each triangle
    [force/length²]; negative pulls inward; 0: none."""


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
