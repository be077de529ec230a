"""Contact as users get it: the clearance of [self_intersection] and the skull, checked on every
frame a run writes (float32 absolute coordinates) by the float64 checkers of
tests/constraint_checks.py."""

from pathlib import Path

import h5py
import numpy as np
import pytest
import trimesh

import cortexwarp as cw
from cortexwarp.constraints import CLEARANCE_OF_SHORTEST_EDGE, clearance_for
from constraint_checks import ellipsoid_inside, ellipsoid_outside, intersecting_pairs, mask_violations, pairs_closer_than
from test_skull import extent, fast_growth

PAPER = Path(__file__).resolve().parent.parent / "scenes" / "paper"
OFFSET = np.array([60.0, 50.0, 40.0])
"""Where the contact scenes sit [mm]: absolute coordinates of a brain's size, whose float32
rounding (up to 3.8e-6 mm) is far coarser than that of the device's coordinates about the centroid."""


def two_spheres(gap: float = 0.2, radius: float = 5.0) -> cw.TriangleMesh:
    """Two icospheres (320 triangles each) side by side along x, ``gap`` apart, around OFFSET."""
    s = trimesh.creation.icosphere(subdivisions=2, radius=radius)
    shift = radius + gap / 2
    vertices = np.vstack([s.vertices - [shift, 0, 0], s.vertices + [shift, 0, 0]]) + OFFSET
    return cw.TriangleMesh(vertices, np.vstack([s.faces, s.faces + len(s.vertices)]), name="two-spheres")


def written_frames(out: Path) -> tuple[np.ndarray, dict]:
    """(F, V, 3) float64 of the float32 positions in ``frames.h5``, and its per-frame measures."""
    with h5py.File(out / "frames.h5") as f:
        return f["frames/positions"][:].astype(np.float64), {k: f["measures"][k][:] for k in f["measures"]}


def clearance_of(scene, mesh) -> float:
    return clearance_for(scene.self_intersection, mesh, "test")


def assert_frames_keep_the_clearance(frames, faces, clearance, measures):
    """No written frame has an intersecting pair, or one closer than the clearance (up to 1 %: the
    device's float32 distance and the rounding of the written coordinates), and the run's own
    measure agrees frame by frame."""
    for k, x in enumerate(frames):
        assert len(intersecting_pairs(x, faces)) == 0, f"frame {k}"
        near, gaps = pairs_closer_than(x, faces, 0.99 * clearance)
        assert len(near) == 0, (k, near[:3].tolist(), gaps[:3].tolist())
    assert not measures["self_intersections"].any()


def test_the_frame_measures_are_those_of_the_written_coordinates(device):
    # A corner of B 1e-7 mm above A, as the device holds them (about the centroid): apart there,
    # but touching once written, where the absolute float32 coordinates round to 3.8e-6 mm.
    # The frame's measure must count what the file holds, as the float64 checker sees it.
    a = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    b = np.array([[0.2, 0.2, 1.0], [0.6, 0.2, 1.6], [0.2, 0.6, 1.6]])
    mesh = cw.TriangleMesh(np.vstack([a, b]) + OFFSET, np.array([[0, 1, 2], [3, 4, 5]]), name="graze")
    sim = cw.Simulation(cw.Scene(mesh=mesh, self_intersection={}), device=device)
    x = sim.device_state.x.numpy()
    x[3:, 2] -= np.float32(1.0 - 1.0e-7)
    sim.device_state.x.assign(x)
    assert len(intersecting_pairs(x.astype(np.float64), sim.faces)) == 0
    written = sim.positions().astype(np.float32)  # as the writer stores them
    assert len(intersecting_pairs(written.astype(np.float64), sim.faces)) == 1
    assert sim.measures()["self_intersections"] == 1


def test_contact_far_from_the_origin_keeps_the_clearance_in_every_written_frame(device, tmp_path):
    # Two spheres growing into each other, 100 times the paper's rate, around OFFSET. Without a
    # clearance the rule lets them touch on the device, and the written frames intersect (what
    # the issue found in the paper's runs); with the default clearance every written frame keeps it.
    def run(section):
        scene = cw.Scene(
            mesh=two_spheres(), model={"growth_rate": 0.05, "carrying_capacity": 4.0},
            solver={"frames": 10, "steps_per_frame": 20}, output={"formats": []}, self_intersection=section,
        )
        out = tmp_path / f"run-{len(section)}"
        cw.run(scene, out=out, device=device)
        return scene, (*written_frames(out),)

    _, (frames, measures) = run({"clearance": 0})
    faces = two_spheres().faces
    crossed = [len(intersecting_pairs(x, faces)) for x in frames]
    assert max(crossed) > 0
    np.testing.assert_array_equal(measures["self_intersections"], crossed)  # counted as written
    scene, (frames, measures) = run({})
    clearance = clearance_of(scene, two_spheres())
    assert clearance == pytest.approx(CLEARANCE_OF_SHORTEST_EDGE * 1.0, rel=0.5)  # 1 % of the ~1.4 mm edges
    assert_frames_keep_the_clearance(frames, faces, clearance, measures)
    assert measures["constrained_vertices"].max() > 0 and measures["correction_passes"].sum() > 0  # in contact
    _, gaps = pairs_closer_than(frames[-1], faces, 2.0 * clearance)
    assert len(gaps) > 0  # pressed into contact: pairs held just past the clearance


def test_a_skull_far_from_the_origin_keeps_its_margin_in_every_written_frame(device, tmp_path):
    # The ellipsoid phantom around OFFSET growing fast into a tight outer ellipsoid and around an
    # inner one, with a margin, and pressed against itself: every written vertex keeps the margin
    # up to the rounding of its coordinates, and no written pair comes closer than the clearance.
    base = cw.make_phantom(subdivisions=2, shape="ellipsoid")
    mesh = cw.TriangleMesh(base.vertices + OFFSET, base.faces, name="phantom")
    c, r = extent(mesh)
    margin = 0.3
    skull = {"ellipsoid": {"center": list(c), "radii": list(1.04 * r)}, "inner_ellipsoid": {"center": list(c), "radii": list(0.3 * r)}, "margin": margin}
    scene = cw.Scene(
        mesh=mesh, model=fast_growth(mesh), solver={"frames": 6, "steps_per_frame": 100}, output={"formats": []},
        skull=skull, self_intersection={},
    )
    cw.run(scene, out=tmp_path / "run", device=device)
    frames, measures = written_frames(tmp_path / "run")
    rounding = 2.0**-24 * np.abs(frames).max() * np.sqrt(3.0)  # the most a written vertex moved
    for x in frames:
        assert not ellipsoid_outside(x, c, 1.04 * r - margin + 2 * rounding).any()
        assert not ellipsoid_inside(x, c, 0.3 * r + margin - 2 * rounding).any()
    assert not measures["skull_violations"].any() and measures["constrained_vertices"].max() > 0.2 * mesh.num_vertices
    assert_frames_keep_the_clearance(frames, mesh.faces, clearance_of(scene, mesh), measures)


@pytest.mark.parametrize("name", sorted(p.stem for p in PAPER.glob("*.toml")))
def test_the_paper_scenes_keep_the_clearance_in_every_written_frame(device, tmp_path, name):
    # Each paper scene on the 1,280-triangle phantom (the carrying capacity scaled with its
    # triangles, 16 times the paper's), growing 20 times faster, so that it presses into its
    # skull within 12 frames.
    reduced = ["mesh.phantom.subdivisions=3", "solver.frames=12", "solver.steps_per_frame=50", "output.formats=[]"]
    paper = cw.load_scene(PAPER / f"{name}.toml").model
    faster = [f"model.growth_rate={20 * paper.growth_rate}", f"model.carrying_capacity={16 * paper.carrying_capacity}"]
    scene = cw.load_scene(PAPER / f"{name}.toml", overrides=[*reduced, *faster])
    out = tmp_path / name
    cw.run(scene, out=out, device=device)
    frames, measures = written_frames(out)
    mesh = scene.build_mesh()
    if scene.self_intersection is not None:
        assert_frames_keep_the_clearance(frames, mesh.faces, clearance_of(scene, mesh), measures)
    if scene.skull is not None:
        from cortexwarp.masks import load_mask

        mask = load_mask(scene.skull.mask, affine=scene.skull.affine, labels=scene.skull.labels)
        assert all(not mask_violations(x, mask.forbidden, mask.affine).any() for x in frames)
        assert not measures["skull_violations"].any()
        assert measures["constrained_vertices"].max() > 0


def test_a_clearance_out_of_range_or_broken_by_the_initial_mesh_is_an_input_error(device):
    # Edges of about 1.4 mm at coordinates up to 65 mm: the clearance must lie in about
    # [2.5e-4, 0.037] mm; the default is 1 % of the shortest edge.
    for clearance, bound in ((1.0e-6, "at least 64 float32 rounding units"), (0.1, "at most 0.05 of half its mean edge")):
        with pytest.raises(cw.CortexwarpError) as caught:
            cw.Simulation(cw.Scene(mesh=two_spheres(), self_intersection={"clearance": clearance}), device=device)
        text = str(caught.value)
        assert "self_intersection.clearance" in text and bound in text and "\n" not in text
    with pytest.raises(cw.MeshError) as caught:
        cw.Simulation(cw.Scene(mesh=two_spheres(gap=0.015), self_intersection={"clearance": 0.02}), device=device)
    text = str(caught.value)
    assert "closer than self_intersection.clearance = 0.02 mm" in text and "two-spheres" in text
    cw.Simulation(cw.Scene(mesh=two_spheres(gap=0.015), self_intersection={}), device=device)  # 0.015 is above the default
