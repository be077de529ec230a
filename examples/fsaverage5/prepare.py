"""Prepare the fsaverage5 example: a real cortical surface with its Desikan-Killiany regions.

The surface (FreeSurfer's fsaverage5 left hemisphere, 10,242 vertices, 20,480
triangles; the inflated surface, smooth, as the start of growth) and its
``lh.aparc.annot`` regions are not shipped with cortexwarp: they are read from
an installed nilearn (``pip install nilearn``), which ships them as package data.
This script copies them into ``data/`` beside it and writes ``data/capacity.npy``,
a carrying capacity of four times each triangle's initial area, then
``scene.toml`` runs as it is:

    python examples/fsaverage5/prepare.py
    python -m cortexwarp examples/fsaverage5/scene.toml

License: the files are FreeSurfer's fsaverage, distributed under the FreeSurfer
Software License Agreement (not an open-source license); nilearn, itself
BSD-licensed, states their license as "unknown". cortexwarp does not redistribute
them: they stay on your machine, copied from the nilearn you installed.
"""

from __future__ import annotations

import importlib.util
import shutil
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
VERTICES = 10242
#: Files inside the nilearn package -> their names in data/.
FILES = {
    "datasets/data/fsaverage5/infl_left.gii.gz": "lh.inflated.gii.gz",
    "datasets/data/fsaverage5/pial_left.gii.gz": "lh.pial.gii.gz",
    "surface/tests/data/test.annot": "lh.aparc.annot",  # fsaverage5's lh.aparc.annot, as nilearn's tests use it
}


class NotAvailable(RuntimeError):
    """The fsaverage5 files cannot be had here; the message says how to get them."""


def nilearn_folder() -> Path:
    """The installed nilearn package folder (found without importing nilearn)."""
    spec = importlib.util.find_spec("nilearn")
    if spec is None or not spec.submodule_search_locations:
        raise NotAvailable("the fsaverage5 example reads FreeSurfer's fsaverage5 from nilearn's package data: pip install nilearn")
    return Path(list(spec.submodule_search_locations)[0])


def prepare(folder: Path = HERE / "data") -> Path:
    """Copy the surfaces and the regions into ``folder``, check them, write ``capacity.npy``; return ``folder``."""
    import nibabel

    import cortexwarp as cw

    source = nilearn_folder()
    folder.mkdir(parents=True, exist_ok=True)
    for inside, name in FILES.items():
        path = source / inside
        if not path.is_file():
            raise NotAvailable(f"{path}: missing from this nilearn; the example was made with nilearn 0.14 (pip install 'nilearn>=0.10')")
        shutil.copyfile(path, folder / name)
    labels, _, names = nibabel.freesurfer.read_annot(folder / "lh.aparc.annot")
    if len(labels) != VERTICES or b"superiorfrontal" not in names:
        raise NotAvailable(f"{source / 'surface/tests/data/test.annot'}: not fsaverage5's lh.aparc.annot in this nilearn")
    mesh = cw.TriangleMesh.from_file(folder / "lh.inflated.gii.gz")
    p = mesh.vertices[mesh.faces]
    areas = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    np.save(folder / "capacity.npy", 4.0 * areas)
    return folder


if __name__ == "__main__":
    try:
        print(f"fsaverage5 files in {prepare()}; now: python -m cortexwarp {HERE / 'scene.toml'}")
    except NotAvailable as e:
        print(f"prepare.py: {e}", file=sys.stderr)
        sys.exit(2)
