"""Scene files: schema, defaults, errors, overrides, paths, round trip, library scenes."""

from __future__ import annotations

import inspect
import math
from pathlib import Path

import numpy as np
import pytest

from cortexwarp.errors import SceneError
from cortexwarp.scene import EllipsoidParams, ModelParams, Scene, SelfIntersectionParams, SkullParams, SolverParams, load_scene

REPO = Path(__file__).resolve().parents[1]
PHANTOM_TOML = REPO / "scenes" / "phantom.toml"

# A closed tetrahedron with outward faces, as an OFF file.
TETRA_OFF = """OFF
4 4 0
0 0 0
1 0 0
0 1 0
0 0 1
3 0 2 1
3 0 1 3
3 0 3 2
3 1 2 3
"""


def write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
    return path


def problems_of(call) -> list[str]:
    with pytest.raises(SceneError) as info:
        call()
    assert str(info.value) == "\n".join(info.value.problems)
    return info.value.problems


# --------------------------------------------------------------------------- defaults


def test_defaults_are_the_papers_parameters():
    s = Scene()
    assert s.name == "default" and s.path is None
    assert (s.mesh.source, s.mesh.scale) == ("phantom", 1.0)
    p = s.mesh.phantom
    assert (p.shape, p.subdivisions, p.radii, p.amplitude, p.seed) == ("fetal", 5, (36.5, 28.75, 23.75), 0.03, 0)
    e = Scene(mesh={"phantom": {"shape": "ellipsoid"}}).mesh.phantom  # radii and amplitude follow the shape
    assert (e.shape, e.subdivisions, e.radii, e.amplitude, e.seed) == ("ellipsoid", 5, (34.0, 27.0, 23.0), 0.06, 0)
    given = Scene(mesh={"phantom": {"shape": "ellipsoid", "radii": [3, 2, 1], "amplitude": 0}}).mesh.phantom
    assert (given.radii, given.amplitude) == ((3.0, 2.0, 1.0), 0.0)
    m = s.model
    assert (
        m.elastic_stiffness,
        m.elastic_relaxation_time,
        m.bending_stiffness,
        m.bending_relaxation_time,
        m.growth_rate,
        m.carrying_capacity,
        m.density,
        m.damping,
    ) == (1.0, 1000.0, 5.0, 1000.0, 0.002, 3.0, 1.0, 0.5)
    v = s.solver
    assert (v.integrator, v.beta, v.gamma, v.dt, v.frames, v.steps_per_frame) == ("newmark-explicit", 0.0, 0.5, 0.05, 200, 100)
    assert (v.newton_tolerance, v.newton_max_iterations, v.cg_tolerance, v.cg_max_iterations) == (1e-6, 8, 1e-4, 100)
    assert (v.max_energy_growth, v.max_step_displacement, v.adaptive) == (10.0, 0.5, False)
    assert type(v.beta) is float and type(v.max_energy_growth) is float and v.adaptive is False
    o = s.output
    assert (o.dir, o.mesh_every, o.formats, o.checkpoint_every) == (None, 10, ("vtu",), 20)


def test_phantom_toml_is_the_default_scene_and_spells_out_every_key():
    scene = load_scene(PHANTOM_TOML)
    assert scene == Scene()
    assert scene.name == "phantom"
    import tomllib

    text = tomllib.loads(PHANTOM_TOML.read_text())
    resolved = Scene().to_dict()
    for section in ("mesh", "model", "solver", "output"):
        given = {k for k, v in text[section].items() if not isinstance(v, dict)}
        expected = {k for k, v in resolved[section].items() if not isinstance(v, dict) and v is not None}
        assert given == expected, section
    assert set(text["mesh"]["phantom"]) == set(resolved["mesh"]["phantom"])


def test_scene_equality_sees_every_section():
    assert Scene(model={"damping": 0.4}) != Scene()
    assert Scene(mesh={"phantom": {"seed": 1}}) != Scene()
    assert Scene(output={"formats": ["ply"]}) != Scene()
    assert Scene(model={"damping": 0.5}) == Scene()


def test_signature_lists_the_sections():
    params = inspect.signature(Scene).parameters
    assert list(params) == ["mesh", "model", "solver", "output", "skull", "self_intersection", "path"]
    assert all(p.kind is inspect.Parameter.KEYWORD_ONLY and p.default is None for p in params.values())


def test_int_accepted_for_float_and_converted(tmp_path):
    f = write(tmp_path / "s.toml", "[model]\nelastic_stiffness = 2\ndamping = 0\n[solver]\ngamma = 1\n")
    s = load_scene(f)
    assert type(s.model.elastic_stiffness) is float and s.model.elastic_stiffness == 2.0
    assert type(s.model.damping) is float and s.solver.gamma == 1.0


def test_inf_relaxation_times(tmp_path):
    f = write(tmp_path / "s.toml", "[model]\nelastic_relaxation_time = inf\nbending_relaxation_time = +inf\n")
    s = load_scene(f)
    assert s.model.elastic_relaxation_time == math.inf and s.model.bending_relaxation_time == math.inf


# --------------------------------------------------------------------------- errors


BAD_FILE = """\
[mesh]
scale = 0

[mesh.phantom]
subdivisions = 3.0
radii = [34, 27]
amplitude = 0.5
seed = -1

[model]
growth_rat = 0.1
growth_rate = "fast"
elastic_stiffness = -1
elastic_relaxation_time = 0
bending_relaxation_time = -inf
carrying_capacity = inf
density = true
damping = nan

[solver]
integrator = "runge-kutta"
gamma = 0.4
dt = 0
frames = 0
steps_per_frame = 2.5

[output]
dir = 3
mesh_every = 0
formats = ["vtu", "vtu"]

[modle]
x = 1
"""


def test_every_problem_of_a_file_is_reported_at_once(tmp_path):
    f = write(tmp_path / "bad.toml", BAD_FILE)
    problems = problems_of(lambda: load_scene(f))
    expected = [
        "mesh.scale: must be a number > 0, got 0",
        "mesh.phantom.subdivisions: must be an integer in [0, 9], got 3.0",
        "mesh.phantom.radii: must be a list of 3 numbers, each > 0, got [34, 27]",
        "mesh.phantom.amplitude: must be a number in [0, 0.3], got 0.5",
        "mesh.phantom.seed: must be an integer >= 0, got -1",
        'model.growth_rat: unknown key; did you mean "growth_rate"?',
        'model.growth_rate: must be a number >= 0, got "fast"',
        "model.elastic_stiffness: must be a number >= 0, got -1",
        "model.elastic_relaxation_time: must be a number > 0 or inf, got 0",
        "model.bending_relaxation_time: must be a number > 0 or inf, got -inf",
        "model.carrying_capacity: must be a finite number > 0, got inf",
        "model.density: must be a number > 0, got true",
        "model.damping: must be a number >= 0, got nan",
        'solver.integrator: must be one of "newmark-explicit", "newmark-implicit", got "runge-kutta"',
        "solver.gamma: must be a number in [0.5, 1], got 0.4",
        "solver.dt: must be a number > 0, got 0",
        "solver.frames: must be an integer >= 1, got 0",
        "solver.steps_per_frame: must be an integer >= 1, got 2.5",
        "output.dir: must be a folder path (a string), got 3",
        "output.mesh_every: must be an integer >= 1, got 0",
        'output.formats: must be a list of distinct values from "vtu", "ply", "gifti", "freesurfer", got ["vtu", "vtu"]',
        'modle: unknown section; did you mean "model"?',
    ]
    assert sorted(problems) == sorted(f"{f}: {line}" for line in expected)


@pytest.mark.parametrize(
    "key, good, bad",
    [
        ("mesh.scale", [1e-9, 2, 1000.0], [0, -1, "inf", "nan", "true", '"2"']),
        ("mesh.phantom.subdivisions", [0, 9], [-1, 10, 2.0, "true"]),
        ("mesh.phantom.amplitude", [0, 0.3], [-0.01, 0.31]),
        ("mesh.phantom.radii", ["[1, 2, 3.5]"], ["[1, 2, 0]", "[1, 2, 3, 4]", "1", '["a", 1, 2]']),
        ("mesh.phantom.seed", [0, 12345], [-1, 1.5]),
        ("mesh.phantom.radii", ["[1, 2, 3]"], [f"[1, 2, 1{'0' * 400}]"]),
        ("model.elastic_relaxation_time", ["1" + "0" * 300], ["1" + "0" * 400]),
        ("model.elastic_stiffness", [0, 1e6], [-1e-9, "inf"]),
        ("model.elastic_relaxation_time", [1e-6, "inf"], [0, -1, "nan"]),
        ("model.bending_stiffness", [0, 5], [-1, "inf"]),
        ("model.bending_relaxation_time", [1, "inf"], [0]),
        ("model.growth_rate", [0, 0.01], [-0.001, "inf", "[0.1, 0.2]"]),
        ("model.carrying_capacity", [1e-6, 3], [0, "inf"]),
        ("model.density", [1e-3, 2], [0, "inf"]),
        ("model.damping", [0, 10], [-0.1, "inf"]),
        ("solver.gamma", [0.5, 0.75, 1], [0.49, 1.01]),
        ("solver.dt", [1e-4], [0, -0.1, "inf"]),
        ("solver.frames", [1, 5000], [0, 1.0]),
        ("solver.newton_tolerance", [1e-12, 1, 0.5], [0, -1e-6, "inf", "nan", "true", '"1e-6"']),
        ("solver.newton_max_iterations", [1, 50], [0, -1, 8.0, "true"]),
        ("solver.cg_tolerance", [1e-12, 0.1], [0, -1, "inf"]),
        ("solver.cg_max_iterations", [1, 1000], [0, 100.0, '"100"']),
        ("solver.max_energy_growth", [1.000001, 2, 1e6], [1, 0.5, 0, "inf", "nan"]),
        ("solver.max_step_displacement", [1e-3, 0.5, 3], [0, -0.5, "inf"]),
        ("solver.adaptive", ["true", "false"], [1, 0, '"true"', "[true]", "0.0"]),
        ("solver.steps_per_frame", [1, 3], [0, "false"]),
        ("output.mesh_every", [1, 7], [0, -3, 1.5]),
        ("output.checkpoint_every", [0, 1, 25], [-1, 2.5, "true"]),
        ("output.formats", ['["ply"]', '["ply", "vtu"]', "[]"], ['["obj"]', '"vtu"', '["ply", "ply"]']),
        ("output.dir", ['"runs/x"'], ['""', "3", "[1]"]),
    ],
)
def test_ranges_and_types(tmp_path, key, good, bad):
    section, _, name = key.rpartition(".")
    for i, value in enumerate(good + bad):
        f = write(tmp_path / f"s{i}.toml", f"[{section}]\n{name} = {value}\n")
        if i < len(good):
            load_scene(f)
        else:
            problems = problems_of(lambda: load_scene(f))
            assert len(problems) == 1 and problems[0].startswith(f"{f}: {key}: must be "), problems


EXPLICIT_BETA = 'must be 0 for integrator "newmark-explicit", got {}; use integrator = "newmark-implicit" for beta > 0'
IMPLICIT_BETA = 'must be a number in (0, 0.5] for integrator "newmark-implicit", got {}'


def test_beta_must_be_zero_for_the_explicit_integrator(tmp_path):
    f = write(tmp_path / "s.toml", '[solver]\nintegrator = "newmark-explicit"\nbeta = 0.25\n')
    assert problems_of(lambda: load_scene(f)) == [f"{f}: solver.beta: " + EXPLICIT_BETA.format("0.25")]
    g = write(tmp_path / "g.toml", "[solver]\nbeta = -0.1\n")  # the integrator left at its default
    assert problems_of(lambda: load_scene(g)) == [f"{g}: solver.beta: " + EXPLICIT_BETA.format("-0.1")]
    assert load_scene(write(tmp_path / "z.toml", "[solver]\nbeta = 0\n")).solver.beta == 0.0


def test_beta_default_follows_the_integrator(tmp_path):
    assert SolverParams().beta == 0.0
    assert SolverParams(integrator="newmark-implicit").beta == 0.25
    assert SolverParams(integrator="newmark-implicit", beta=0.5).beta == 0.5
    f = write(tmp_path / "s.toml", '[solver]\nintegrator = "newmark-implicit"\n')
    s = load_scene(f)
    assert (s.solver.integrator, s.solver.beta, s.solver.gamma) == ("newmark-implicit", 0.25, 0.5)
    assert type(s.solver.beta) is float
    # The resolved scene names the value in effect, not "the default".
    assert s.to_dict()["solver"]["beta"] == 0.25 and "\nbeta = 0.25\n" in s.to_toml()
    assert Scene().to_dict()["solver"]["beta"] == 0.0 and "\nbeta = 0.0\n" in Scene().to_toml()
    assert s == Scene(solver={"integrator": "newmark-implicit", "beta": 0.25}) != Scene()
    assert Scene(solver={"integrator": "newmark-implicit", "beta": None}).solver.beta == 0.25  # None: not set
    assert Scene(solver=SolverParams(integrator="newmark-implicit")) == s


def test_implicit_beta_and_gamma_ranges(tmp_path):
    for i, (beta, gamma) in enumerate([(0.25, 0.5), (0.5, 1), (1e-9, 0.5), (0.1, 0.9), (0.5, 0.5), (0.3, 0.6)]):
        f = write(tmp_path / f"ok{i}.toml", f'[solver]\nintegrator = "newmark-implicit"\nbeta = {beta}\ngamma = {gamma}\n')
        v = load_scene(f).solver
        assert (v.beta, v.gamma) == (beta, gamma)
    for i, beta in enumerate(["0", "0.0", "-0.25", "0.5000001", "1", "inf", "nan"]):
        f = write(tmp_path / f"b{i}.toml", f'[solver]\nintegrator = "newmark-implicit"\nbeta = {beta}\n')
        (problem,) = problems_of(lambda: load_scene(f))
        if beta in ("inf", "nan"):  # not a finite number at all, whatever the integrator
            wanted = "a finite number" if beta == "inf" else "a number"
            assert problem == f"{f}: solver.beta: must be {wanted}, got {beta}"
        else:
            assert problem == f"{f}: solver.beta: " + IMPLICIT_BETA.format(beta)
    for i, gamma in enumerate([0.49, 1.01]):
        f = write(tmp_path / f"g{i}.toml", f'[solver]\nintegrator = "newmark-implicit"\ngamma = {gamma}\n')
        assert problems_of(lambda: load_scene(f)) == [f"{f}: solver.gamma: must be a number in [0.5, 1], got {gamma}"]
    f = write(tmp_path / "t.toml", '[solver]\nintegrator = "newmark-implicit"\nbeta = "quarter"\n')
    assert problems_of(lambda: load_scene(f)) == [f'{f}: solver.beta: must be a number, got "quarter"']


def test_new_solver_keys_messages_and_conversion(tmp_path):
    f = write(
        tmp_path / "s.toml",
        "[solver]\nnewton_tolerance = 0\nnewton_max_iterations = 0\ncg_tolerance = -1e-7\ncg_max_iterations = 2.5\n"
        'max_energy_growth = 1\nmax_step_displacement = 0\nadaptive = "yes"\n',
    )
    assert sorted(problems_of(lambda: load_scene(f))) == sorted(
        f"{f}: solver.{line}"
        for line in [
            "newton_tolerance: must be a number > 0, got 0",
            "newton_max_iterations: must be an integer >= 1, got 0",
            "cg_tolerance: must be a number > 0, got -1e-07",
            "cg_max_iterations: must be an integer >= 1, got 2.5",
            "max_energy_growth: must be a number > 1, got 1",
            "max_step_displacement: must be a number > 0, got 0",
            'adaptive: must be true or false, got "yes"',
        ]
    )
    g = write(tmp_path / "g.toml", "[solver]\nnewton_tolerance = 1\nmax_energy_growth = 3\nmax_step_displacement = 1\nadaptive = true\n")
    v = load_scene(g).solver
    assert (v.newton_tolerance, v.max_energy_growth, v.max_step_displacement, v.adaptive) == (1.0, 3.0, 1.0, True)
    assert all(type(x) is float for x in (v.newton_tolerance, v.max_energy_growth, v.max_step_displacement))
    # From Python: a numpy boolean is a boolean, an integer is not.
    s = Scene(solver={"adaptive": np.bool_(True), "cg_max_iterations": np.int32(7)})
    assert s.solver.adaptive is True and s.solver.cg_max_iterations == 7 and type(s.solver.cg_max_iterations) is int
    (problem,) = problems_of(lambda: Scene(solver={"adaptive": 1}))
    assert problem == "<scene>: solver.adaptive: must be true or false, got 1"


def test_implicit_keys_are_accepted_with_the_explicit_integrator():
    keys = {"newton_tolerance": 1e-3, "newton_max_iterations": 2, "cg_tolerance": 1e-4, "cg_max_iterations": 5}
    s = Scene(solver=keys)
    assert s.solver.integrator == "newmark-explicit" and s.solver.beta == 0.0
    assert {k: getattr(s.solver, k) for k in keys} == keys


def test_overriding_the_integrator_switches_the_beta_default(tmp_path):
    # scenes/phantom.toml spells out beta = 0.0, the explicit default: it follows the integrator.
    assert "\nbeta = 0.0 " in PHANTOM_TOML.read_text()
    s = load_scene(PHANTOM_TOML, overrides=["solver.integrator=newmark-implicit"])
    assert (s.solver.integrator, s.solver.beta) == ("newmark-implicit", 0.25)
    assert load_scene(PHANTOM_TOML, overrides={"solver.integrator": "newmark-implicit"}).solver.beta == 0.25
    implicit = Scene().with_overrides(["solver.integrator=newmark-implicit"])
    assert implicit == s and implicit.solver.beta == 0.25
    assert implicit.with_overrides({"solver.integrator": "newmark-explicit"}) == Scene()
    # A beta given with the override, or one that is not its integrator's default, is kept and checked.
    assert load_scene(PHANTOM_TOML, overrides=["solver.integrator=newmark-implicit", "solver.beta=0.3"]).solver.beta == 0.3
    (problem,) = problems_of(lambda: load_scene(PHANTOM_TOML, overrides=["solver.integrator=newmark-implicit", "solver.beta=0"]))
    assert problem == "-o solver.beta: " + IMPLICIT_BETA.format("0")
    chosen = Scene(solver={"integrator": "newmark-implicit", "beta": 0.3})
    (problem,) = problems_of(lambda: chosen.with_overrides({"solver.integrator": "newmark-explicit"}))
    assert problem == "<scene>: solver.beta: " + EXPLICIT_BETA.format("0.3")
    f = write(tmp_path / "b.toml", "[solver]\nbeta = 0.25\n")  # invalid alone, valid with the implicit integrator
    assert load_scene(f, overrides=["solver.integrator=newmark-implicit"]).solver.beta == 0.25
    # An override naming the integrator the file already has changes nothing.
    g = write(tmp_path / "g.toml", '[solver]\nintegrator = "newmark-implicit"\nbeta = 0.4\n')
    assert load_scene(g, overrides=["solver.integrator=newmark-implicit"]).solver.beta == 0.4


def test_unknown_names_without_a_close_match_list_the_valid_ones(tmp_path):
    f = write(tmp_path / "s.toml", "[model]\nzzz = 1\n[qqq]\na = 1\n")
    problems = problems_of(lambda: load_scene(f))
    assert f"{f}: model.zzz: unknown key; valid: " + ", ".join(ModelParams.__dataclass_fields__) in problems
    assert f"{f}: qqq: unknown section; valid: mesh, model, solver, output, skull, self_intersection" in problems


def test_did_you_mean_for_subsections_and_non_tables(tmp_path):
    f = write(tmp_path / "s.toml", "model = 3\n[mesh.phantm]\nseed = 1\n[solver.dt]\nx = 1\n")
    problems = problems_of(lambda: load_scene(f))
    assert sorted(problems) == sorted(
        [
            f"{f}: model: must be a table ([model]), got 3",
            f'{f}: mesh.phantm: unknown key; did you mean "phantom"?',
            f"{f}: solver.dt: must be a number > 0, got a table",
        ]
    )


def test_toml_syntax_error_names_the_line(tmp_path):
    f = write(tmp_path / "s.toml", "[model]\ndamping = 0.5\ngrowth_rate = = 1\n")
    (problem,) = problems_of(lambda: load_scene(f))
    assert problem.startswith(f"{f}: invalid TOML: ") and "line 3" in problem


def test_missing_unreadable_and_non_utf8_files(tmp_path):
    missing = tmp_path / "none.toml"
    assert problems_of(lambda: load_scene(missing)) == [f"{missing}: scene file not found"]
    assert problems_of(lambda: load_scene(tmp_path)) == [f"{tmp_path}: is a folder, not a scene file"]
    latin = tmp_path / "latin.toml"
    latin.write_bytes(b'[output]\ndir = "r\xe9sultats"\n')
    (problem,) = problems_of(lambda: load_scene(latin))
    assert problem.startswith(f"{latin}: not UTF-8 text")


def test_missing_file_and_bad_overrides_are_reported_together(tmp_path):
    missing = tmp_path / "none.toml"
    problems = problems_of(lambda: load_scene(missing, overrides=["model.dampin=1"]))
    assert problems == [f"{missing}: scene file not found", '-o model.dampin: unknown key; did you mean "damping"?']


def test_mesh_source_must_exist_relative_to_the_scene_file(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    f = write(tmp_path / "scenes" / "s.toml", '[mesh]\nsource = "brain.off"\n')
    write(tmp_path / "brain.off", TETRA_OFF)  # in the current directory, not next to the scene
    (problem,) = problems_of(lambda: load_scene(f))
    assert problem.startswith(f"{f}: mesh.source: file not found: {tmp_path / 'scenes' / 'brain.off'} ")
    assert "relative to the folder of the scene file" in problem
    write(tmp_path / "scenes" / "brain.off", TETRA_OFF)
    assert load_scene(f).mesh.source == tmp_path / "scenes" / "brain.off"
    f2 = write(tmp_path / "scenes" / "dir.toml", '[mesh]\nsource = "."\n')
    (problem,) = problems_of(lambda: load_scene(f2))
    assert problem.startswith(f"{f2}: mesh.source: not a file: ")


def test_paths_resolve_against_the_scene_file(tmp_path, monkeypatch):
    other = tmp_path / "elsewhere"
    other.mkdir()
    monkeypatch.chdir(other)
    write(tmp_path / "data" / "brain.off", TETRA_OFF)
    f = write(
        tmp_path / "scenes" / "run.toml",
        '[mesh]\nsource = "../data/brain.off"\nscale = 2\n[output]\ndir = "out/a"\n',
    )
    s = load_scene(f)
    assert s.mesh.source == tmp_path / "data" / "brain.off" and s.mesh.source.is_absolute()
    assert s.output.dir == tmp_path / "scenes" / "out" / "a"
    assert s.name == "run"
    # An absolute path stays as it is.
    g = write(tmp_path / "abs.toml", f'[mesh]\nsource = "{tmp_path / "data" / "brain.off"}"\n')
    assert load_scene(g).mesh.source == tmp_path / "data" / "brain.off"


def test_phantom_options_with_a_file_source(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write(tmp_path / "brain.off", TETRA_OFF)
    f = write(tmp_path / "s.toml", '[mesh]\nsource = "brain.off"\n[mesh.phantom]\nsubdivisions = 3\n')
    (problem,) = problems_of(lambda: load_scene(f))
    assert problem.startswith(f'{f}: mesh.phantom: only valid with mesh.source = "phantom"')
    # Replacing the phantom from the command line sets the file's phantom options aside ...
    s = load_scene(PHANTOM_TOML, overrides=["mesh.source=brain.off"])
    assert s.mesh.source == tmp_path / "brain.off"
    assert "phantom" not in s.to_dict()["mesh"]
    # ... but phantom options given with a file source on the command line are a problem.
    problems = problems_of(lambda: load_scene(PHANTOM_TOML, overrides=["mesh.source=brain.off", "mesh.phantom.seed=2"]))
    assert len(problems) == 1 and problems[0].startswith('-o mesh.phantom: only valid with mesh.source = "phantom"')


# --------------------------------------------------------------------------- overrides


def test_override_values_are_parsed_as_toml(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write(tmp_path / "brain.off", TETRA_OFF)
    s = load_scene(
        PHANTOM_TOML,
        overrides=[
            "model.growth_rate=0.004",
            "model.elastic_relaxation_time=inf",
            "solver.frames=3",
            "model.density=2",
            "output.formats=[\"vtu\", \"ply\"]",
            "output.dir=runs/x",
            "mesh.source=brain.off",
            "solver.integrator=\"newmark-explicit\"",
            " model.damping = 1e-1 ",
        ],
    )
    assert s.model.growth_rate == 0.004
    assert s.model.elastic_relaxation_time == math.inf
    assert s.solver.frames == 3 and type(s.solver.frames) is int
    assert s.model.density == 2.0
    assert s.output.formats == ("vtu", "ply")
    assert s.output.dir == tmp_path / "runs" / "x"  # relative to the current directory
    assert s.mesh.source == tmp_path / "brain.off"
    assert s.model.damping == 0.1
    # Untouched keys keep the file's values.
    assert s.model.bending_stiffness == 5.0 and s.solver.dt == 0.05


def test_override_errors():
    problems = problems_of(
        lambda: load_scene(
            PHANTOM_TOML,
            overrides=[
                "model.growth_rat=0.004",
                "model.growth_rate=fast",
                "solver.frames=2.0",
                "modl.damping=1",
                "damping=1",
                "solver.dt",
                "model..x=1",
                "output.formats=[vtu]",
                "solver.gamma=true",
            ],
        )
    )
    assert sorted(problems) == sorted(
        [
            '-o model.growth_rat: unknown key; did you mean "growth_rate"?',
            '-o model.growth_rate: must be a number >= 0, got "fast"',
            "-o solver.frames: must be an integer >= 1, got 2.0",
            '-o modl: unknown section; did you mean "model"?',
            "-o damping: expected a dotted key section.key, e.g. model.growth_rate",
            "-o solver.dt: expected KEY=VALUE, e.g. -o model.growth_rate=0.004",
            "-o model..x: expected a dotted key section.key, e.g. model.growth_rate",
            '-o output.formats: must be a list of distinct values from "vtu", "ply", "gifti", "freesurfer", got "[vtu]"',
            "-o solver.gamma: must be a number in [0.5, 1], got true",
        ]
    )


def test_file_and_override_problems_together(tmp_path):
    f = write(tmp_path / "s.toml", "[model]\ndamping = -1\n")
    problems = problems_of(lambda: load_scene(f, overrides={"solver.dt": 0, "model.damping": 0.1}))
    # The override replaces the file's bad damping, so only the dt problem is left.
    assert problems == ["-o solver.dt: must be a number > 0, got 0"]
    problems = problems_of(lambda: load_scene(f, overrides={"solver.dt": 0}))
    assert sorted(problems) == sorted([f"{f}: model.damping: must be a number >= 0, got -1", "-o solver.dt: must be a number > 0, got 0"])


def test_dict_overrides_and_the_last_override_wins():
    s = load_scene(PHANTOM_TOML, overrides={"model.growth_rate": 0.004, "mesh.phantom.subdivisions": 2})
    assert s.model.growth_rate == 0.004 and s.mesh.phantom.subdivisions == 2
    s = load_scene(PHANTOM_TOML, overrides=["solver.frames=2", "solver.frames=7"])
    assert s.solver.frames == 7
    # A dict value is used as given, not parsed.
    (problem,) = problems_of(lambda: load_scene(PHANTOM_TOML, overrides={"solver.frames": "7"}))
    assert problem == '-o solver.frames: must be an integer >= 1, got "7"'
    with pytest.raises(TypeError):
        load_scene(PHANTOM_TOML, overrides="solver.frames=7")


def test_with_overrides_gives_a_new_scene(tmp_path, monkeypatch):
    base = load_scene(PHANTOM_TOML)
    s = base.with_overrides(["model.growth_rate=0.004", "solver.frames=5"])
    assert base == Scene() and s.name == "phantom"
    assert s.model.growth_rate == 0.004 and s.solver.frames == 5
    assert s == Scene(model={"growth_rate": 0.004}, solver={"frames": 5})
    (problem,) = problems_of(lambda: base.with_overrides({"solver.framez": 5}))
    assert problem == '-o solver.framez: unknown key; did you mean "frames"?'
    monkeypatch.chdir(tmp_path)
    write(tmp_path / "m.off", TETRA_OFF)
    t = base.with_overrides({"mesh.source": "m.off"})
    assert t.mesh.source == tmp_path / "m.off"
    assert t.with_overrides({"mesh.source": "phantom"}) == Scene()


# --------------------------------------------------------------------------- round trip


def test_to_dict_is_the_resolved_scene():
    d = Scene().to_dict()
    assert d["mesh"] == {
        "source": "phantom",
        "scale": 1.0,
        "phantom": {"shape": "fetal", "subdivisions": 5, "radii": [36.5, 28.75, 23.75], "amplitude": 0.03, "seed": 0},
        "frame": None,
    }
    assert d["output"] == {"dir": None, "mesh_every": 10, "formats": ["vtu"], "checkpoint_every": 20}
    assert list(d) == ["mesh", "model", "solver", "output"]


@pytest.mark.parametrize("where", ["same folder", "other folder"])
def test_to_toml_round_trip(tmp_path, monkeypatch, where):
    monkeypatch.chdir(tmp_path)
    write(tmp_path / 'we"ird\\dir' / "b.off", TETRA_OFF)
    scene = Scene(
        mesh={"source": 'we"ird\\dir/b.off', "scale": 0.5},
        model={"elastic_relaxation_time": math.inf, "growth_rate": 1e-5, "carrying_capacity": 7, "damping": 0},
        solver={"gamma": 0.6, "dt": 0.001, "frames": 3, "steps_per_frame": 11},
        output={"dir": "out", "mesh_every": 2, "formats": ["ply", "vtu"]},
    )
    text = scene.to_toml()
    assert "elastic_relaxation_time = inf" in text and "[mesh.phantom]" not in text
    folder = tmp_path if where == "same folder" else tmp_path / "x" / "y"
    again = load_scene(write(folder / "resolved.toml", text))
    assert again == scene
    assert again.to_dict() == scene.to_dict()
    assert again.output.dir == tmp_path / "out"
    # The default scene round trips too (no output.dir written).
    assert load_scene(write(tmp_path / "d.toml", Scene().to_toml())) == Scene()


def test_to_toml_round_trip_of_the_implicit_solver_keys(tmp_path):
    solver = {
        "integrator": "newmark-implicit",
        "gamma": 0.6,
        "newton_tolerance": 1e-9,
        "newton_max_iterations": 3,
        "cg_tolerance": 1e-10,
        "cg_max_iterations": 250,
        "max_energy_growth": 1.5,
        "max_step_displacement": 0.05,
        "adaptive": True,
    }
    scene = Scene(solver=solver)
    text = scene.to_toml()
    assert "\nbeta = 0.25\n" in text and "\nadaptive = true\n" in text and "\nnewton_tolerance = 1e-09\n" in text
    again = load_scene(write(tmp_path / "resolved.toml", text))
    assert again == scene and again.to_dict() == scene.to_dict()
    assert again.to_dict()["solver"] == {**solver, "beta": 0.25, "dt": 0.05, "frames": 200, "steps_per_frame": 100}
    # A resolved scene can be run with the other integrator: its spelled-out default beta follows.
    explicit = load_scene(tmp_path / "resolved.toml", overrides=["solver.integrator=newmark-explicit"])
    assert explicit.solver.beta == 0.0 and explicit.solver.adaptive is True


# --------------------------------------------------------------------------- library scenes


def test_library_scene_validates_like_a_file():
    problems = problems_of(lambda: Scene(model={"growth_rat": 1, "density": "heavy"}, solver={"beta": 0.5}, tissue={}))
    assert sorted(problems) == sorted(
        [
            '<scene>: model.growth_rat: unknown key; did you mean "growth_rate"?',
            '<scene>: model.density: must be a number > 0, got "heavy"',
            "<scene>: solver.beta: " + EXPLICIT_BETA.format("0.5"),
            "<scene>: tissue: unknown section; valid: mesh, model, solver, output, skull, self_intersection",
        ]
    )
    (problem,) = problems_of(lambda: Scene(model=3))
    assert problem == "<scene>: model: must be a dict of [model] keys, a ModelParams, got 3"


def test_library_scene_accepts_parameter_objects_and_numpy_scalars():
    model = ModelParams(growth_rate=0.004)
    assert Scene(model=model).model == model
    s = Scene(model={"damping": np.float32(0.25)}, solver={"frames": np.int64(4)}, mesh={"phantom": {"radii": np.array([3, 2, 1])}})
    assert s.model.damping == 0.25 and s.solver.frames == 4 and type(s.solver.frames) is int
    assert s.mesh.phantom.radii == (3.0, 2.0, 1.0)
    (problem,) = problems_of(lambda: Scene(model=ModelParams(damping=-1.0)))
    assert problem == "<scene>: model.damping: must be a number >= 0, got -1.0"


def test_library_paths_resolve_against_path_argument(tmp_path):
    write(tmp_path / "a" / "m.off", TETRA_OFF)
    s = Scene(mesh={"source": "m.off"}, output={"dir": Path("o")}, path=tmp_path / "a" / "exp.toml")
    assert s.mesh.source == tmp_path / "a" / "m.off" and s.output.dir == tmp_path / "a" / "o"
    assert s.name == "exp"


def test_per_triangle_arrays():
    t = 20  # the phantom at subdivisions 0
    rate = np.linspace(0.0, 0.01, t)
    cap = np.full(t, 4, dtype=np.int32)
    s = Scene(mesh={"phantom": {"subdivisions": 0}}, model={"growth_rate": rate, "carrying_capacity": cap})
    assert s.model.growth_rate.dtype == np.float64 and np.array_equal(s.model.growth_rate, rate)
    assert s.model.carrying_capacity.dtype == np.float64 and np.all(s.model.carrying_capacity == 4.0)
    with pytest.raises(ValueError):
        s.model.growth_rate[0] = 1.0  # read-only: the scene cannot change behind its back
    rate[0] = 5.0
    assert s.model.growth_rate[0] == 0.0  # a copy was taken
    assert s.to_dict()["model"]["growth_rate"] == "<array of 20 values in [0, 0.01]>"
    same = {"growth_rate": s.model.growth_rate.copy(), "carrying_capacity": np.full(t, 4.0)}
    assert s == Scene(mesh={"phantom": {"subdivisions": 0}}, model=same)
    assert s != Scene(mesh={"phantom": {"subdivisions": 0}}, model={**same, "growth_rate": same["growth_rate"] * 2})
    assert s != Scene(mesh={"phantom": {"subdivisions": 0}}, model={**same, "carrying_capacity": 4.0})
    # with_overrides keeps the arrays.
    assert np.array_equal(s.with_overrides({"solver.frames": 2}).model.growth_rate, s.model.growth_rate)


def test_per_triangle_array_problems():
    phantom0 = {"phantom": {"subdivisions": 0}}
    bad = np.full(20, 1.0)
    bad[[3, 7]] = [-1.0, np.nan]
    problems = problems_of(
        lambda: Scene(mesh=phantom0, model={"growth_rate": bad, "carrying_capacity": np.array([1.0, np.inf] * 10)})
    )
    assert sorted(problems) == sorted(
        [
            "<scene>: model.growth_rate: must be numbers >= 0, one per triangle; 2 of 20 values are not, the first at index 3: -1.0",
            "<scene>: model.carrying_capacity: must be numbers > 0, one per triangle; 10 of 20 values are not, the first at index 1: inf",
        ]
    )
    (problem,) = problems_of(lambda: Scene(mesh=phantom0, model={"growth_rate": np.full(21, 0.001)}))
    assert problem == (
        "<scene>: model.growth_rate: has 21 values, but the mesh has 20 triangles; give one value per triangle or a single number"
    )
    (problem,) = problems_of(lambda: Scene(mesh=phantom0, model={"growth_rate": np.ones((20, 1))}))
    assert problem.startswith("<scene>: model.growth_rate: must be a number or a 1-D array")
    (problem,) = problems_of(lambda: Scene(mesh=phantom0, model={"growth_rate": np.array([True] * 20)}))
    assert problem.startswith("<scene>: model.growth_rate: must be a number or a 1-D array")
    # Other keys take no arrays.
    (problem,) = problems_of(lambda: Scene(model={"density": np.ones(20480)}))
    assert problem == "<scene>: model.density: must be a number > 0, got an array of shape (20480,)"


# --------------------------------------------------------------------------- building the mesh


def test_build_mesh_from_a_file_with_scale(tmp_path):
    pytest.importorskip("cortexwarp.mesh")
    f = write(tmp_path / "t.off", TETRA_OFF)
    mesh = Scene(mesh={"source": str(f), "scale": 3}).build_mesh()
    assert mesh.faces.shape == (4, 3)
    assert np.allclose(np.sort(np.abs(mesh.vertices).sum(axis=1)), [0, 3, 3, 3])
    rate = np.full(5, 0.001)
    scene = Scene(mesh={"source": str(f)}, model={"growth_rate": rate})  # the length is checked when built
    (problem,) = problems_of(scene.build_mesh)
    assert problem == "<scene>: model.growth_rate: has 5 values, but the mesh has 4 triangles; give one value per triangle or a single number"


def test_build_mesh_phantom_and_ready_mesh():
    pytest.importorskip("cortexwarp.mesh")
    from cortexwarp.mesh import TriangleMesh
    from cortexwarp.phantom import make_phantom

    reference = make_phantom(subdivisions=1, radii=(5.0, 4.0, 3.0), amplitude=0.1, seed=3)
    scene = Scene(mesh={"scale": 2, "phantom": {"subdivisions": 1, "radii": [5, 4, 3], "amplitude": 0.1, "seed": 3}})
    mesh = scene.build_mesh()
    assert len(mesh.faces) == 20 * 4**1
    assert np.array_equal(mesh.faces, reference.faces) and np.allclose(mesh.vertices, 2 * reference.vertices)

    ready = TriangleMesh(reference.vertices, reference.faces)
    s = Scene(mesh=ready, model={"growth_rate": np.full(80, 0.003)})
    assert s.build_mesh() is ready and s.mesh is ready
    assert s.to_dict()["mesh"]["source"].endswith(f"{len(ready.vertices)} vertices, 80 triangles>")
    (problem,) = problems_of(lambda: Scene(mesh=ready, model={"growth_rate": np.full(81, 0.003)}))
    assert problem.startswith("<scene>: model.growth_rate: has 81 values, but the mesh has 80 triangles")
    assert s.with_overrides({"solver.frames": 3}).mesh is ready
    (problem,) = problems_of(lambda: s.with_overrides({"mesh.scale": 2}))
    assert problem == "-o mesh.scale: the scene's mesh is a TriangleMesh given in Python; set mesh.source to replace it"
    assert s.with_overrides({"mesh.source": "phantom", "model.growth_rate": 0.002}) == Scene()


# --------------------------------------------------------------------------- constraint sections

PHANTOM_SKULL_TOML = REPO / "scenes" / "phantom-skull.toml"
BALL = {"center": [0, 0, 0], "radii": [40, 40, 40]}
BALL_TOML = "{center = [0, 0, 0], radii = [40, 40, 40]}"
IDENTITY = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
ROTATED = [[0, -0.5, 0, -4], [0.5, 0, 0, 2.5], [0, 0, 2, 0], [0, 0, 0, 1]]  # 90 degrees about z, anisotropic


def test_constraint_sections_are_none_unless_given(tmp_path):
    for scene in (Scene(), load_scene(PHANTOM_TOML), load_scene(write(tmp_path / "e.toml", ""))):
        assert scene.skull is None and scene.self_intersection is None
        assert "skull" not in scene.to_dict() and "self_intersection" not in scene.to_dict()
        assert "[skull" not in scene.to_toml() and "[self_intersection]" not in scene.to_toml()
    s = Scene(skull={"ellipsoid": BALL}, self_intersection={})
    assert s != Scene()
    k = s.skull
    assert isinstance(k, SkullParams) and k.ellipsoid == EllipsoidParams(center=(0.0, 0.0, 0.0), radii=(40.0, 40.0, 40.0))
    assert (k.mask, k.affine, k.labels, k.surface, k.inner_ellipsoid, k.margin, k.fit) == (None, None, None, None, None, 0.0, "error")
    assert s.self_intersection == SelfIntersectionParams() == SelfIntersectionParams(enabled=True, thickness=0.0, max_passes=8, clearance=None)
    # A section given with enabled = false is still there (and the constraint is off).
    off = load_scene(write(tmp_path / "off.toml", "[self_intersection]\nenabled = false\n")).self_intersection
    assert off is not None and off.enabled is False
    assert Scene(skull=None, self_intersection=None) == Scene()


def test_ellipsoids_as_subtables_or_inline_tables(tmp_path):
    sub = write(tmp_path / "sub.toml", "[skull.ellipsoid]\ncenter = [1, 2, 3]\nradii = [30, 20.5, 10]\n[skull.inner_ellipsoid]\ncenter = [1, 2, 3]\nradii = [3, 2, 1]\n")
    inline = write(
        tmp_path / "inline.toml",
        "[skull]\nellipsoid = {center = [1, 2, 3], radii = [30, 20.5, 10]}\ninner_ellipsoid = {center = [1, 2, 3], radii = [3, 2, 1]}\n",
    )
    a, b = load_scene(sub).skull, load_scene(inline).skull
    assert a == b and a.ellipsoid.radii == (30.0, 20.5, 10.0) and a.inner_ellipsoid.center == (1.0, 2.0, 3.0)
    # Either shape alone is a skull section; the inner one is the ventricles without a skull.
    assert load_scene(write(tmp_path / "in.toml", "[skull.inner_ellipsoid]\ncenter = [0, 0, 0]\nradii = [1, 1, 1]\n")).skull.ellipsoid is None


def test_skull_and_self_intersection_problems_are_reported_at_once(tmp_path):
    f = write(
        tmp_path / "bad.toml",
        '[skull]\nmargin = -1\nfit = "squeeze"\nlabels = [1, 1]\naffine = [[1, 0], [0, 1]]\nmask = "seg.png"\n'
        'surface = "none.ply"\nmargn = 1\n'
        "[skull.ellipsoid]\nradii = [1, 0, 1]\n"
        "[skull.inner_ellipsoid]\ncenter = [0, 0]\n"
        '[self_intersection]\nenabled = "yes"\nthickness = -0.1\nmax_passes = 0\nmax_pass = 3\n',
    )
    assert sorted(problems_of(lambda: load_scene(f))) == sorted(
        f"{f}: {line}"
        for line in [
            "skull.margin: must be a number >= 0, got -1",
            'skull.fit: must be one of "error", "shrink", got "squeeze"',
            "skull.labels: must be a non-empty list of distinct integers, got [1, 1]",
            "skull.affine: must be a 4 x 4 matrix, a list of 4 rows of 4 numbers (voxel index -> world [mm]), got [[1, 0], [0, 1]]",
            "skull.mask: unknown file type: seg.png; valid: the path of a voxel mask file (.npy, .npz, .h5, .hdf5, .nii, .nii.gz, .mgz, .mgh)",
            f"skull.surface: file not found: {tmp_path / 'none.ply'} (a relative path is relative to the folder of the scene file); "
            "valid: the path of a closed surface file",
            'skull.margn: unknown key; did you mean "margin"?',
            "skull.ellipsoid.center: required: give a list of 3 numbers",
            "skull.ellipsoid.radii: must be a list of 3 numbers, each > 0, got [1, 0, 1]",
            "skull.inner_ellipsoid.center: must be a list of 3 numbers, got [0, 0]",
            "skull.inner_ellipsoid.radii: required: give a list of 3 numbers, each > 0",
            'self_intersection.enabled: must be true or false, got "yes"',
            "self_intersection.thickness: must be a number >= 0, got -0.1",
            "self_intersection.max_passes: must be an integer >= 1, got 0",
            'self_intersection.max_pass: unknown key; did you mean "max_passes"?',
        ]
    )


@pytest.mark.parametrize(
    "key, good, bad",
    [
        ("margin", [0, 0.25, 3], [-0.1, "inf", "nan", "true", '"1"']),
        ("fit", ['"error"', '"shrink"'], ['"grow"', "1", "true"]),
        ("ellipsoid.center", ["[0, 0, 0]", "[-1.5, 2, 1e3]"], ["[0, 0]", "[0, 0, inf]", '["0", 0, 0]', "0"]),
        ("ellipsoid.radii", ["[1, 2, 3]", "[1e-3, 1e-3, 1e-3]"], ["[1, 2, 0]", "[1, 2, -3]", "[1, 2, inf]", "[1, 2]"]),
    ],
)
def test_skull_ranges_and_types(tmp_path, key, good, bad):
    base = {"ellipsoid.center": "[0, 0, 0]", "ellipsoid.radii": "[5, 5, 5]"}
    base[key] = None
    for i, value in enumerate(good + bad):
        lines = [f"{k} = {v}" for k, v in {**base, key: value}.items()]
        scalars = "\n".join(line for line in lines if not line.startswith("ellipsoid."))
        shape = "\n".join(line.removeprefix("ellipsoid.") for line in lines if line.startswith("ellipsoid."))
        f = write(tmp_path / f"s{i}.toml", f"[skull]\n{scalars}\n[skull.ellipsoid]\n{shape}\n")
        if i < len(good):
            load_scene(f)
        else:
            problems = problems_of(lambda: load_scene(f))
            assert len(problems) == 1 and problems[0].startswith(f"{f}: skull.{key}: must be "), problems


@pytest.mark.parametrize(
    "key, good, bad",
    [
        ("enabled", ["true", "false"], ["1", '"true"', "[true]"]),
        ("thickness", [0, 0.5, 2], [-0.5, "inf", "nan", "false"]),
        ("max_passes", [1, 8, 100], [0, -1, 2.5, "true", '"8"']),
        ("clearance", [0, 1.0e-3, 1], [-1.0e-3, "inf", "nan", "true", '"1e-3"']),
    ],
)
def test_self_intersection_ranges_and_types(tmp_path, key, good, bad):
    for i, value in enumerate(good + bad):
        f = write(tmp_path / f"s{i}.toml", f"[self_intersection]\n{key} = {value}\n")
        if i < len(good):
            assert load_scene(f).self_intersection is not None
        else:
            problems = problems_of(lambda: load_scene(f))
            assert len(problems) == 1 and problems[0].startswith(f"{f}: self_intersection.{key}: must be "), problems


def test_skull_cross_checks(tmp_path):
    for name in ("seg.npy", "seg.npz", "seg.h5", "seg.hdf5", "seg.nii", "seg.nii.gz", "SEG.NPY", "skull.off"):
        write(tmp_path / name, "stand-in: the scene checks the name and that the file exists")
    cases = [
        ("[skull]", "skull: no forbidden region; give one of mask, surface or ellipsoid, and/or inner_ellipsoid"),
        ('[skull]\nmargin = 1\nfit = "shrink"', "skull: no forbidden region; give one of mask, surface or ellipsoid, and/or inner_ellipsoid"),
        ('[skull]\nmask = "seg.npz"\nsurface = "skull.off"', "skull.surface: cannot be given with skull.mask: the skull is one of mask, surface or ellipsoid"),
        (
            '[skull]\nsurface = "skull.off"\nellipsoid = {center = [0, 0, 0], radii = [1, 1, 1]}',
            "skull.ellipsoid: cannot be given with skull.surface: the skull is one of mask, surface or ellipsoid",
        ),
        (
            '[skull]\nmask = "seg.npy"',
            "skull.affine: required with a .npy mask; give a 4 x 4 matrix, a list of 4 rows of 4 numbers (voxel index -> world [mm])",
        ),
        (f'[skull]\nmask = "seg.npz"\naffine = {IDENTITY}', "skull.affine: only valid with a .npy mask; a .npz mask carries its own affine"),
        (f'[skull]\nmask = "seg.nii.gz"\naffine = {IDENTITY}', "skull.affine: only valid with a .npy mask; a .nii.gz mask carries its own affine"),
        (f'[skull]\nsurface = "skull.off"\naffine = {IDENTITY}', "skull.affine: only valid with a .npy mask, but there is no mask"),
        ('[skull]\nsurface = "skull.off"\nlabels = [1, 2]', "skull.labels: only valid with a mask (skull.mask)"),
    ]
    for i, (text, expected) in enumerate(cases):
        f = write(tmp_path / f"c{i}.toml", text + "\n")
        assert problems_of(lambda: load_scene(f)) == [f"{f}: {expected}"], text
    # All of the skull's cross-key problems come at once.
    f = write(tmp_path / "all.toml", f'[skull]\nmask = "seg.h5"\nsurface = "skull.off"\nellipsoid = {BALL_TOML}\naffine = {IDENTITY}\n')
    assert sorted(problems_of(lambda: load_scene(f))) == sorted(
        [
            f"{f}: skull.surface: cannot be given with skull.mask: the skull is one of mask, surface or ellipsoid",
            f"{f}: skull.ellipsoid: cannot be given with skull.mask: the skull is one of mask, surface or ellipsoid",
            f"{f}: skull.affine: only valid with a .npy mask; a .h5 mask carries its own affine",
        ]
    )
    # The valid combinations.
    npy = load_scene(write(tmp_path / "npy.toml", f'[skull]\nmask = "SEG.NPY"\naffine = {ROTATED}\nlabels = [2, 5]\nmargin = 0.5\n')).skull
    assert npy.mask == tmp_path / "SEG.NPY" and npy.labels == (2, 5) and type(npy.labels[0]) is int
    assert npy.affine == tuple(tuple(float(x) for x in row) for row in ROTATED) and type(npy.affine[0][0]) is float
    for name in ("seg.npz", "seg.h5", "seg.hdf5", "seg.nii", "seg.nii.gz"):
        s = load_scene(write(tmp_path / "m.toml", f'[skull]\nmask = "{name}"\ninner_ellipsoid = {BALL_TOML}\n')).skull
        assert s.mask == tmp_path / name and s.affine is None and s.inner_ellipsoid.radii == (40.0, 40.0, 40.0)
    surface = load_scene(write(tmp_path / "s.toml", '[skull]\nsurface = "skull.off"\n')).skull
    assert surface.surface == tmp_path / "skull.off" and surface.mask is None


def test_skull_affine_values(tmp_path):
    write(tmp_path / "seg.npy", "stand-in")
    bad = {
        "[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]": "must have the last row 0 0 0 1, got 0 0 1 1",
        "[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1]]": "must have an invertible 3 x 3 part",
        "[[1, 2, 0, 0], [2, 4, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]": "must have an invertible 3 x 3 part",
        "[[1, 0, 0, nan], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]": "must be finite",
        "[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, true, 1]]": "must be a 4 x 4 matrix",
        "[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]": "must be a 4 x 4 matrix",
        "[1, 0, 0, 0]": "must be a 4 x 4 matrix",
    }
    for i, (value, expected) in enumerate(bad.items()):
        f = write(tmp_path / f"a{i}.toml", f'[skull]\nmask = "seg.npy"\naffine = {value}\n')
        (problem,) = problems_of(lambda: load_scene(f))
        assert problem.startswith(f"{f}: skull.affine: {expected}"), (value, problem)
    # From Python, a (4, 4) array; the same checks.
    s = Scene(skull={"mask": tmp_path / "seg.npy", "affine": np.array(ROTATED), "labels": np.array([3, 1])})
    assert s.skull.affine[0] == (0.0, -0.5, 0.0, -4.0) and s.skull.labels == (3, 1)
    (problem,) = problems_of(lambda: Scene(skull={"mask": tmp_path / "seg.npy", "affine": np.zeros((4, 4))}))
    assert problem == "<scene>: skull.affine: must have the last row 0 0 0 1, got 0 0 0 0"


def test_mask_and_surface_paths_resolve_against_the_scene_file(tmp_path, monkeypatch):
    other = tmp_path / "elsewhere"
    other.mkdir()
    monkeypatch.chdir(other)
    write(tmp_path / "data" / "seg.npz", "stand-in")
    write(tmp_path / "data" / "skull.off", TETRA_OFF)
    f = write(tmp_path / "scenes" / "s.toml", '[skull]\nmask = "../data/seg.npz"\n')
    assert load_scene(f).skull.mask == tmp_path / "data" / "seg.npz"
    g = write(tmp_path / "scenes" / "g.toml", '[skull]\nmask = "seg.npz"\n')  # not next to the scene
    (problem,) = problems_of(lambda: load_scene(g))
    assert problem.startswith(f"{g}: skull.mask: file not found: {tmp_path / 'scenes' / 'seg.npz'} (a relative path is relative to the folder of the scene file)")
    h = write(tmp_path / "scenes" / "h.toml", '[skull]\nsurface = "../data"\n')
    (problem,) = problems_of(lambda: load_scene(h))
    assert problem.startswith(f"{h}: skull.surface: not a file: {tmp_path / 'data'}")
    # Overrides are relative to the current directory.
    write(other / "here.off", TETRA_OFF)
    s = load_scene(h, overrides=["skull.surface=here.off"])
    assert s.skull.surface == other / "here.off"
    # From Python: relative to the path argument's folder.
    assert Scene(skull={"surface": "../data/skull.off"}, path=tmp_path / "scenes" / "x.toml").skull.surface == tmp_path / "data" / "skull.off"


def test_constraint_overrides(tmp_path):
    s = load_scene(PHANTOM_SKULL_TOML, overrides=["skull.margin=1", "self_intersection.enabled=false", "skull.ellipsoid.radii=[40, 32, 28]"])
    base = load_scene(PHANTOM_SKULL_TOML)
    assert (s.skull.margin, s.self_intersection.enabled, s.skull.ellipsoid.radii) == (1.0, False, (40.0, 32.0, 28.0))
    assert s.skull.ellipsoid.center == base.skull.ellipsoid.center and s.skull.inner_ellipsoid == base.skull.inner_ellipsoid
    assert type(s.skull.margin) is float
    # Overrides add a constraint to a scene without one, in either form.
    t = load_scene(PHANTOM_TOML, overrides=["skull.ellipsoid={center = [0, 0, 0], radii = [40, 40, 40]}", "self_intersection.enabled=true"])
    assert t.skull.ellipsoid.radii == (40.0, 40.0, 40.0) and t.self_intersection == SelfIntersectionParams()
    u = Scene().with_overrides({"skull.inner_ellipsoid.center": [0, 0, 0], "skull.inner_ellipsoid.radii": [1, 2, 3]})
    assert u.skull.inner_ellipsoid.radii == (1.0, 2.0, 3.0) and u.skull.ellipsoid is None
    assert base.with_overrides(["skull.margin=1", "self_intersection.enabled=false"]) == s.with_overrides(["skull.ellipsoid.radii=[45.2, 36.9, 32.1]"])
    problems = problems_of(lambda: load_scene(PHANTOM_SKULL_TOML, overrides=["skull.margin=-1", "self_intersection.max_passes=0", "skull.elipsoid.radii=[1, 1, 1]"]))
    assert sorted(problems) == sorted(
        [
            "-o skull.margin: must be a number >= 0, got -1",
            "-o self_intersection.max_passes: must be an integer >= 1, got 0",
            '-o skull.elipsoid: unknown key; did you mean "ellipsoid"?',
        ]
    )
    # A key alone makes a skull section without a forbidden region.
    assert problems_of(lambda: load_scene(PHANTOM_TOML, overrides=["skull.margin=1"])) == [
        "-o skull: no forbidden region; give one of mask, surface or ellipsoid, and/or inner_ellipsoid"
    ]


def test_constraint_sections_round_trip(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write(tmp_path / "data" / "seg.npy", "stand-in")
    scene = Scene(
        skull={"mask": "data/seg.npy", "affine": ROTATED, "labels": [4, 2], "inner_ellipsoid": BALL, "margin": 0.75, "fit": "shrink"},
        self_intersection={"enabled": False, "thickness": 0.2, "max_passes": 3, "clearance": 0.004},
    )
    d = scene.to_dict()
    assert d["skull"] == {
        "mask": str(tmp_path / "data" / "seg.npy"),
        "affine": [[float(x) for x in row] for row in ROTATED],
        "labels": [4, 2],
        "surface": None,
        "inner_ellipsoid": {"center": [0.0, 0.0, 0.0], "radii": [40.0, 40.0, 40.0]},
        "margin": 0.75,
        "fit": "shrink",
    }
    assert d["self_intersection"] == {"enabled": False, "thickness": 0.2, "initial": "error", "max_passes": 3, "clearance": 0.004}
    unset = Scene(self_intersection={}).to_dict()["self_intersection"]["clearance"]
    assert unset is None and "clearance" not in Scene(self_intersection={}).to_toml()  # derived from the mesh
    assert list(d) == ["mesh", "model", "solver", "output", "skull", "self_intersection"]
    import json

    assert json.loads(json.dumps(d)) == d
    text = scene.to_toml()
    assert "[skull.ellipsoid]" not in text and "[skull.inner_ellipsoid]" in text and "surface" not in text
    again = load_scene(write(tmp_path / "x" / "y" / "resolved.toml", text))
    assert again == scene and again.to_dict() == d
    assert again.with_overrides({}) == scene and scene.with_overrides(["solver.frames=2"]).skull == scene.skull
    shapes = Scene(skull={"ellipsoid": {"center": [0.1, -2, 3], "radii": [30, 20, 10]}, "inner_ellipsoid": BALL})
    assert load_scene(write(tmp_path / "shapes.toml", shapes.to_toml())) == shapes
    assert shapes != Scene(skull={"ellipsoid": {"center": [0.1, -2, 3], "radii": [30, 20, 10]}})


def test_library_constraint_sections_take_parameter_objects():
    ellipsoid = EllipsoidParams(center=(0.0, 0.0, 0.0), radii=(9.0, 8.0, 7.0))
    skull = SkullParams(ellipsoid=ellipsoid, margin=0.5)
    assert Scene(skull=skull).skull == skull
    assert Scene(skull={"ellipsoid": ellipsoid, "margin": 0.5}).skull == skull
    assert Scene(self_intersection=SelfIntersectionParams(thickness=0.1)).self_intersection.thickness == 0.1
    (problem,) = problems_of(lambda: Scene(skull=SkullParams(margin=0.5)))
    assert problem == "<scene>: skull: no forbidden region; give one of mask, surface or ellipsoid, and/or inner_ellipsoid"
    (problem,) = problems_of(lambda: Scene(skull=SkullParams(ellipsoid=EllipsoidParams(center=(0, 0, 0), radii=(1, -1, 1)))))
    assert problem == "<scene>: skull.ellipsoid.radii: must be a list of 3 numbers, each > 0, got [1, -1, 1]"
    (problem,) = problems_of(lambda: Scene(self_intersection=3))
    assert problem == "<scene>: self_intersection: must be a dict of [self_intersection] keys, a SelfIntersectionParams, got 3"


def test_phantom_skull_scene_starts_inside_the_skull_and_outside_the_ventricles(tmp_path):
    scene = load_scene(PHANTOM_SKULL_TOML)
    assert scene.name == "phantom-skull"
    assert scene.self_intersection == SelfIntersectionParams(enabled=True)
    skull = scene.skull
    assert skull.ellipsoid is not None and skull.inner_ellipsoid is not None and skull.mask is None and skull.surface is None
    # The rest is the default scene.
    assert (scene.mesh, scene.model, scene.solver) == (Scene().mesh, Scene().model, Scene().solver)
    vertices = scene.build_mesh().vertices
    assert np.allclose(skull.ellipsoid.center, vertices.mean(axis=0), atol=0.01)

    def level(shape):
        """sqrt(sum(((x - c) / r)²)) per vertex: < 1 inside, > 1 outside."""
        return np.sqrt((((vertices - np.array(shape.center)) / np.array(shape.radii)) ** 2).sum(axis=1))

    # With q = level < 1, the ball of radius (1 - q) min(radii) about the vertex lies inside the
    # ellipsoid; with q > 1, the ball of radius (q - 1) min(radii) misses it: lower bounds of the
    # distance to the forbidden side, to be compared with the margin.
    outer, inner = level(skull.ellipsoid), level(skull.inner_ellipsoid)
    assert outer.max() < 1 and inner.min() > 1
    gap_to_skull = (1 - outer.max()) * min(skull.ellipsoid.radii)
    gap_to_ventricles = (inner.min() - 1) * min(skull.inner_ellipsoid.radii)
    assert gap_to_skull > skull.margin + 1.0 and gap_to_ventricles > skull.margin + 5.0
    # A few mm, not a loose box: the phantom reaches past 80 % of the skull's radii.
    assert outer.max() > 0.8
    assert load_scene(write(tmp_path / "resolved.toml", scene.to_toml())) == scene
