"""Small holes a new user falls into: noise on stderr, a closed pipe, odd input files, meshes
that cannot give measures, and scenes whose parameters do not fit their resolution."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import cortexwarp as cw
from cortexwarp import cli
from cortexwarp.phantom_command import main as phantom_main

REPO = Path(__file__).resolve().parent.parent
TINY = ["-o", "mesh.phantom.subdivisions=1", "-o", "solver.frames=1", "-o", "solver.steps_per_frame=2"]


def test_a_cpu_run_prints_no_gpu_driver_notice():
    # Warp's native notice of a missing CUDA driver is noise on a CPU run (where a driver is
    # present there is no notice to see either way).
    code = "from cortexwarp.device import resolve_device; print(resolve_device('cpu'))"
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0 and result.stdout.strip() == "cpu"
    assert result.stderr == ""


def test_cortexwarp_check_prints_no_gpu_driver_notice(tmp_path):
    # `cortexwarp check` starts Warp through the exact test, not through a run.
    import trimesh

    mesh = tmp_path / "sphere.ply"
    trimesh.creation.icosphere(subdivisions=1, radius=10.0).export(mesh)
    code = f"from cortexwarp import cli; raise SystemExit(cli.main(['check', {str(mesh)!r}]))"
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert "self-intersecting   0 pairs" in result.stdout
    assert result.stderr == ""


def test_a_run_folder_named_in_another_script_draws_without_warnings(tmp_path, device, capsys, recwarn):
    out = tmp_path / "运行-रन"
    assert cli.main(["--device", device, "-q", "--out", str(out), *TINY]) == 0
    assert (out / "measures.png").is_file()
    assert capsys.readouterr().err == ""
    assert not [w for w in recwarn if "Glyph" in str(w.message)]


def test_a_closed_pipe_ends_the_command_quietly(tmp_path, device, monkeypatch, capsys):
    # `cortexwarp scene.toml | head -1`: head exits, the summary's next line hits a closed pipe.
    read, write = os.pipe()
    os.close(read)

    class Closed:
        def write(self, text):
            raise BrokenPipeError(32, "Broken pipe")

        def flush(self):
            pass

        def fileno(self):
            return write

    monkeypatch.setattr(sys, "stdout", Closed())
    try:
        code = cli.main(["--device", device, "--out", str(tmp_path / "R"), *TINY])
    finally:
        os.close(write)
    assert code == 1
    assert "Traceback" not in capsys.readouterr().err
    assert (tmp_path / "R" / "final.ply").is_file()  # the run itself completed


def test_a_pinched_vertex_is_refused():
    # Two tetrahedra that share only vertex 0: every edge is manifold, the vertex is not.
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [-1, 0, 0], [0, -1, 0], [0, 0, -1]], float)

    def tet(a, b, c, d):
        return [[a, c, b], [a, b, d], [a, d, c], [b, c, d]]

    with pytest.raises(cw.MeshError, match="non-manifold vertex 0: its triangles form 2 separate fans"):
        cw.TriangleMesh(v, np.array(tet(0, 1, 2, 3) + tet(0, 4, 5, 6)))
    cw.TriangleMesh(v[:4], np.array(tet(0, 1, 2, 3)))  # one tetrahedron is fine


def test_a_single_triangle_is_refused_before_anything_is_written(tmp_path, device):
    mesh = cw.TriangleMesh(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]]), np.array([[0, 1, 2]]))
    scene = cw.Scene(mesh=mesh, solver={"frames": 1, "steps_per_frame": 1})
    with pytest.raises(cw.CortexwarpError, match="every vertex .* lies on the boundary"):
        cw.run(scene, out=tmp_path / "R", device=device)
    assert not (tmp_path / "R").exists()


def test_a_scene_file_with_a_byte_order_mark_loads(tmp_path):
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf[solver]\nframes = 7\n")
    assert cw.load_scene(path).solver.frames == 7


def test_the_stored_scene_text_loads_and_a_mesh_path_is_a_scene_mesh(tmp_path):
    scene = cw.Scene(solver={"frames": 7}, model={"growth_rate": 0.004})
    again = cw.load_scene(scene.to_toml())
    assert again == scene and again.solver.frames == 7
    off = tmp_path / "t.off"
    off.write_text("OFF\n4 4 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 2 1\n3 0 1 3\n3 0 3 2\n3 1 2 3\n")
    assert cw.Scene(mesh=str(off)).build_mesh().num_triangles == 4


def test_override_problems_name_the_override_and_say_finite():
    with pytest.raises(cw.SceneError) as caught:
        cw.Scene().with_overrides(["solver.dt=inf", "model.density=-1"])
    assert sorted(caught.value.problems) == [
        "-o model.density: must be a number > 0, got -1",
        "-o solver.dt: must be a finite number > 0, got inf",
    ]


@pytest.mark.parametrize("subdivisions", [2, 5])
def test_the_phantom_scene_scales_k_with_the_resolution(tmp_path, subdivisions):
    # k is an area per triangle: the written scene keeps k / (initial mean triangle area) as at
    # the default resolution, so a coarse phantom grows (and folds) instead of shrinking.
    out = tmp_path / "p"
    assert phantom_main(["--out", str(out), "--subdivisions", str(subdivisions), "--format", "ply,npz", "-q"]) == 0
    scene = cw.load_scene(out / "scene.toml")
    mesh = scene.build_mesh()
    v, f = mesh.vertices, mesh.faces
    mean_area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).mean()
    default = cw.make_phantom(subdivisions=5)
    d = default.vertices[default.faces]
    default_ratio = 3.0 / (0.5 * np.linalg.norm(np.cross(d[:, 1] - d[:, 0], d[:, 2] - d[:, 0]), axis=1).mean())
    assert scene.model.carrying_capacity / mean_area == pytest.approx(default_ratio, rel=0.05)


def test_a_slow_setup_says_what_it_is_doing(tmp_path, device, monkeypatch, capsys):
    # A large mesh takes a while to load and check before frame 0: the command says so.
    from cortexwarp import runner

    monkeypatch.setattr(runner, "SLOW_SETUP", 0.0)
    cw.run(cw.Scene(mesh={"phantom": {"subdivisions": 1}}, solver={"frames": 1, "steps_per_frame": 1}),
           out=tmp_path / "R", device=device, quiet=False)
    err = capsys.readouterr().err
    assert "cortexwarp: loading and checking the mesh, building the model on the device: done in" in err
