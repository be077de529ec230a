"""The initial surface of a scene: the phantom, a mesh file, a frame of another run, or a
mesh given in Python, with ``[mesh.perturb]`` applied.

:meth:`cortexwarp.Scene.build_mesh` calls :func:`build_mesh`. The surface files are
read by :mod:`cortexwarp.surfaces` and validated by :class:`cortexwarp.TriangleMesh`;
the phantom is :mod:`cortexwarp.phantom`.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from .errors import SceneError
from .scene_schema import MeshParams, ModelParams, PhantomParams, _triangle_count_problems
from .scene_validate import _PHANTOM, _Origin

__all__ = ["build_mesh"]


def build_mesh(given: MeshParams | Any, model: ModelParams, label: str):
    """The initial surface of a scene's ``[mesh]`` (``given``: its MeshParams, or a ready
    TriangleMesh) as a :class:`~cortexwarp.TriangleMesh`, built anew on each call.

    ``label`` prefixes problem lines (the scene file, ``<scene>``). Raises MeshError for a
    bad file, SceneError when a per-triangle array of ``model`` does not match the
    triangle count.
    """
    from .mesh import TriangleMesh

    if isinstance(given, MeshParams) and given.frame is not None and not _is_run_frames(given.source):
        where = _Origin(label, Path.cwd(), "", True, 0)
        raise SceneError([where.problem("mesh.frame", "applies only to a run's frames.h5 as mesh.source; remove it")])
    if not isinstance(given, MeshParams):
        mesh = given
    elif given.source == _PHANTOM:
        from .phantom import make_phantom

        mesh = make_phantom(**{f.name: getattr(given.phantom, f.name) for f in dataclasses.fields(PhantomParams)})
        if given.scale != 1.0:
            mesh = TriangleMesh(mesh.vertices * given.scale, mesh.faces, name=f"{mesh.name} * {given.scale:g}")
    elif _is_run_frames(given.source):
        from .mesh import run_frame

        mesh, _ = run_frame(given.source, given.frame, scale=given.scale)
    else:
        mesh = TriangleMesh.from_file(given.source, scale=given.scale)
    origin = _Origin(label, Path.cwd(), "", True, 0)
    perturb = given.perturb if isinstance(given, MeshParams) else None
    if perturb is not None:
        from .mesh import perturb_patch

        try:
            mesh = perturb_patch(mesh, center=perturb.center, radius=perturb.radius, depth=perturb.depth)
        except ValueError as e:
            raise SceneError([origin.problem("mesh.perturb", str(e))]) from None
    problems = _triangle_count_problems(model, len(mesh.faces), lambda key: origin)
    if problems:
        raise SceneError(problems)
    return mesh


def _is_run_frames(source: Any) -> bool:
    """Whether a mesh source names a run's ``frames.h5`` (an HDF5 file: restart from one of its frames)."""
    return isinstance(source, Path) and source.suffix.lower() == ".h5"
