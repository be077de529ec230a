"""The fsaverage5 example end to end at reduced length: a real surface, regional growth from its atlas labels."""

from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path

import h5py
import nibabel as nib
import numpy as np
import pytest

import cortexwarp as cw
from cortexwarp.fields import triangle_labels

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "fsaverage5"


def _prepare_module():
    spec = importlib.util.spec_from_file_location("fsaverage5_prepare", EXAMPLE / "prepare.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_fsaverage5_example_runs_with_frontal_growth(tmp_path):
    prepare = _prepare_module()
    if importlib.util.find_spec("nilearn") is None:
        with pytest.raises(prepare.NotAvailable, match="pip install nilearn"):
            prepare.prepare(tmp_path / "data")
        pytest.skip("nilearn is not installed (it is in the test extra)")
    shutil.copy(EXAMPLE / "scene.toml", tmp_path / "scene.toml")
    data = prepare.prepare(tmp_path / "data")
    scene = cw.load_scene(tmp_path / "scene.toml", overrides=["solver.frames=1", "solver.steps_per_frame=5", 'output.formats=["gifti"]'])
    result = cw.run(scene, out=tmp_path / "run", device="cpu")
    assert result.status == "completed" and result.measures["self_intersections"] == 0
    with h5py.File(result.out / "frames.h5", "r") as h5:
        growth = h5["mesh/growth_rate"][()]
        faces = h5["mesh/faces"][()]
        positions = h5["frames/positions"][()]
    assert faces.shape == (20480, 3)
    regions, names = triangle_labels(data / "lh.aparc.annot", positions[0], faces)
    frontal = {"superiorfrontal", "rostralmiddlefrontal", "caudalmiddlefrontal", "parsopercularis", "parstriangularis",
               "parsorbitalis", "lateralorbitofrontal", "medialorbitofrontal", "frontalpole", "precentral", "paracentral"}  # fmt: skip
    expected = np.where(np.isin(regions, [names.index(n) for n in frontal]), 0.004, 0.002).astype(np.float32)
    assert np.array_equal(growth, expected)
    assert 0.2 < np.mean(growth == np.float32(0.004)) < 0.5  # the frontal lobe is a real part of the hemisphere
    final = nib.load(result.out / "final.surf.gii").get_arrays_from_intent("NIFTI_INTENT_POINTSET")[0].data
    assert np.allclose(final, positions[-1], atol=1e-4)
