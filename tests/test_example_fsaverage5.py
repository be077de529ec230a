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


@pytest.fixture(scope="module")
def example(tmp_path_factory):
    """A copy of the example's scene with its data prepared beside it."""
    folder = tmp_path_factory.mktemp("fsaverage5")
    prepare = _prepare_module()
    if importlib.util.find_spec("nilearn") is None:
        with pytest.raises(prepare.NotAvailable, match="pip install nilearn"):
            prepare.prepare(folder / "data")
        pytest.skip("nilearn is not installed (it is in the test extra)")
    shutil.copy(EXAMPLE / "scene.toml", folder / "scene.toml")
    prepare.prepare(folder / "data")
    return folder


def test_fsaverage5_example_runs_with_frontal_growth(example, tmp_path):
    data = example / "data"
    scene = cw.load_scene(example / "scene.toml", overrides=["solver.frames=1", "solver.steps_per_frame=5", 'output.formats=["gifti"]'])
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
    final = nib.load(result.out / "final.surf.gii").get_arrays_from_intent("NIFTI_INTENT_POINTSET")[0]
    assert np.allclose(final.data, positions[-1], atol=1e-4)
    assert final.meta["AnatomicalStructurePrimary"] == "CortexLeft"  # kept from the input, for Connectome Workbench


def test_repair_of_a_real_surface_with_hundreds_of_crossings(example):
    """The pial surface with 0.5 mm of noise: hundreds of crossing pairs in its sulci, as surfaces
    from other pipelines have them; the repair leaves none (float64 test) and moves only some vertices."""
    from constraint_checks import intersecting_pairs as exact_pairs

    from cortexwarp.repair import repair_self_intersections

    pial = cw.TriangleMesh.from_file(example / "data" / "lh.pial.gii.gz")
    noisy = pial.vertices + np.random.default_rng(1).normal(0.0, 0.5, pial.vertices.shape)
    assert len(exact_pairs(noisy, pial.faces)) > 100
    result = repair_self_intersections(cw.TriangleMesh(noisy, pial.faces))
    assert len(exact_pairs(result.mesh.vertices, pial.faces)) == 0
    shift = np.linalg.norm(result.mesh.vertices - noisy, axis=1)
    assert shift.max() <= result.max_displacement and result.vertices_moved == np.count_nonzero(shift)
    assert result.vertices_moved < 0.25 * len(noisy)
