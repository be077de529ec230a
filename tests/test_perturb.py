"""[mesh.perturb]: a smooth patch of the initial surface pushed inward along the normal."""

import numpy as np
import pytest
import trimesh

import cortexwarp as cw
from cortexwarp.mesh import perturb_patch


def sphere(radius=10.0):
    s = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    return cw.TriangleMesh(s.vertices, s.faces, name="sphere")


def test_the_patch_moves_inward_by_the_smooth_bump_and_nothing_else_moves():
    mesh = sphere()
    centre, radius, depth = np.array([10.0, 0.0, 0.0]), 4.0, 1.5
    out = perturb_patch(mesh, center=centre, radius=radius, depth=depth)
    x0, x = mesh.vertices, out.vertices
    d = np.linalg.norm(x0 - centre, axis=1)
    # On a sphere the area-weighted normal is radial to within the mesh's faceting: compare radially.
    inward = np.linalg.norm(x0, axis=1) - np.linalg.norm(x, axis=1)
    expected = np.where(d < radius, depth * 0.5 * (1 + np.cos(np.pi * d / radius)), 0.0)
    np.testing.assert_allclose(inward, expected, atol=2e-3 * depth)
    assert np.array_equal(x[d >= radius], x0[d >= radius])
    assert inward.max() == pytest.approx(depth, rel=1e-3)  # the vertex at the centre goes the full depth
    np.testing.assert_array_equal(out.faces, mesh.faces)


def test_from_a_scene_after_the_scale_and_reported_in_the_resolved_scene():
    section = {"center": [0.0, 0.0, 20.0], "radius": 5.0, "depth": 1.0}
    scene = cw.Scene(mesh={"phantom": {"subdivisions": 3}, "scale": 1.0, "perturb": section})
    plain = cw.Scene(mesh={"phantom": {"subdivisions": 3}}).build_mesh()
    moved = np.linalg.norm(scene.build_mesh().vertices - plain.vertices, axis=1)
    assert 0 < (moved > 0).sum() < 0.1 * plain.num_vertices
    assert "[mesh.perturb]" in scene.to_toml()
    assert cw.Scene().mesh.perturb is None and "[mesh.perturb]" not in cw.Scene().to_toml()


def test_a_patch_that_misses_the_surface_is_a_scene_error():
    scene = cw.Scene(mesh={"perturb": {"center": [500.0, 0.0, 0.0], "radius": 5.0, "depth": 1.0}})
    with pytest.raises(cw.SceneError) as caught:
        scene.build_mesh()
    text = str(caught.value)
    assert "mesh.perturb" in text and "no vertex lies within radius 5" in text and "\n" not in text


def test_all_keys_are_required_and_checked():
    with pytest.raises(cw.SceneError) as caught:
        cw.Scene(mesh={"perturb": {"center": [0.0, 0.0], "radius": -1.0}})
    text = str(caught.value)
    for key in ("mesh.perturb.center", "mesh.perturb.radius", "mesh.perturb.depth"):
        assert key in text
