"""``cortexwarp check MESH [--scale S] [--repair OUT]``: what a surface is, before a run.

The report: vertices, triangles, closed or not, components and their genus,
self-intersecting pairs (the run's exact test), shortest and longest edge, area,
bounding box, the explicit step's estimated stable dt at the paper's parameters
(:mod:`cortexwarp.stability`, the model's defaults on this mesh), and what to do
about each problem found. ``--repair OUT`` untangles self-intersections by local
smoothing (:mod:`cortexwarp.repair`) and writes the repaired mesh, in the format
OUT's name says (:func:`cortexwarp.surfaces.write_surface`).

Exit status: 0 the mesh can be simulated as it is (or ``--repair`` wrote a copy
without self-intersections), 1 the report lists problems, 2 a file that cannot be read as a
simulation mesh (the one line says why) or a repair that failed.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, field

import numpy as np

from .errors import CortexwarpError, print_error

__all__ = ["MeshReport", "inspect_mesh", "main"]

#: The explicit step of the paper's scenes [time].
PAPER_DT = 0.05


@dataclass
class MeshReport:
    """Facts about a :class:`~cortexwarp.TriangleMesh` and the problems a run would meet.

    Lengths in the mesh's units (mm), areas in their squares, ``stable_dt`` in model time.
    """

    name: str
    vertices: int
    triangles: int
    boundary_edges: int
    components: list[dict]
    """Per connected component: ``triangles``, ``closed``, ``genus``, ``boundaries`` (boundary loops)."""
    self_intersections: int
    first_pairs: list[tuple[int, int]]
    near_pairs: int
    """Pairs that do not intersect but lie closer than ``clearance`` (the run's default rule)."""
    clearance: float
    shortest_edge: float
    longest_edge: float
    area: float
    bounds: tuple[tuple[float, float, float], tuple[float, float, float]]
    stable_dt: float
    notes: list[str] = field(default_factory=list)

    @property
    def closed(self) -> bool:
        return self.boundary_edges == 0

    def problems(self) -> list[str]:
        """One line per problem, each with what to do about it."""
        out = []
        if self.self_intersections:
            listed = ", ".join(f"({t}, {u})" for t, u in self.first_pairs)
            out.append(
                f"{self.self_intersections} pairs of triangles intersect (first: {listed}): a run with [self_intersection] "
                'refuses it; set [self_intersection] initial = "repair", or write a repaired copy with --repair OUT'
            )
        if self.near_pairs:
            out.append(
                f"{self.near_pairs} more pairs lie closer than the default self_intersection.clearance "
                f"{self.clearance:.3g}: a run with [self_intersection] refuses them; set a smaller clearance, "
                'initial = "repair", or --repair OUT'
            )
        if self.stable_dt < PAPER_DT:
            out.append(
                f"the estimated stable dt {self.stable_dt:.3g} is below the paper's {PAPER_DT:g} (short edges for their "
                "stiffness): set solver.dt below it, use solver.integrator = \"newmark-implicit\", or scale the mesh "
                "(mesh.scale) to millimetres"
            )
        return out

    def remarks(self) -> list[str]:
        """What a run does with this mesh that a researcher should know (not problems)."""
        out = []
        if not self.closed:
            out.append(
                f"open surface ({self.boundary_edges} boundary edges): its boundary vertices move freely and have no "
                "curvature (NaN); close the "
                "holes (FreeSurfer surfaces of a hemisphere are closed; a cut medial wall is not)"
            )
        if len(self.components) > 1:
            out.append(
                f"{len(self.components)} components: they are simulated together, each growing on its own (regions from "
                "labels give each its growth), kept apart by [self_intersection]; each gets its own measures "
                "(component<c>_area, ...) beside the whole mesh's"
            )
        return out

    def text(self) -> str:
        """The report as lines a researcher reads."""
        lo, hi = self.bounds
        closed = "yes" if self.closed else f"no ({self.boundary_edges} boundary edges)"
        lines = [
            f"mesh: {self.name}",
            f"  vertices            {self.vertices}",
            f"  triangles           {self.triangles}",
            f"  closed              {closed}",
            f"  components          {len(self.components)}",
        ]
        for i, c in enumerate(self.components[:10]):
            kind = "closed" if c["closed"] else f"open, {c['boundaries']} boundary loops"
            lines.append(f"    {i}: {c['triangles']} triangles, genus {c['genus']}, {kind}")
        if len(self.components) > 10:
            lines.append(f"    ... ({len(self.components)} in all)")
        lines += [
            f"  self-intersecting   {self.self_intersections} pairs of triangles",
            f"  too close           {self.near_pairs} more pairs, closer than {self.clearance:.3g} (the default self_intersection.clearance)",
            f"  shortest edge       {self.shortest_edge:.4g}",
            f"  longest edge        {self.longest_edge:.4g}",
            f"  area                {self.area:.6g}",
            f"  bounding box        [{', '.join(f'{v:.4g}' for v in lo)}] to [{', '.join(f'{v:.4g}' for v in hi)}]",
            f"  stable dt           {self.stable_dt:.4g} (explicit step at the paper's parameters; the paper's dt is {PAPER_DT:g})",
        ]
        lines += [f"  note: {note}" for note in self.notes + self.remarks()]
        problems = self.problems()
        lines.append("problems:" if problems else "no problems: the mesh can be simulated as it is")
        lines += [f"  - {p}" for p in problems]
        return "\n".join(lines)


def _components(mesh) -> list[dict]:
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    t = mesh.topology
    V = mesh.num_vertices
    e = t.edges
    graph = csr_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(V, V))
    count, label = connected_components(graph, directed=False)
    boundary = t.edge_triangles[:, 1] < 0
    b = e[boundary]
    loops_graph = csr_matrix((np.ones(len(b)), (b[:, 0], b[:, 1])), shape=(V, V))
    _, loop_label = connected_components(loops_graph, directed=False)
    out = []
    for c in range(count):
        vertices = int(np.count_nonzero(label == c))
        edges = int(np.count_nonzero(label[e[:, 0]] == c))
        triangles = int(np.count_nonzero(label[mesh.faces[:, 0]] == c))
        on_boundary = b[label[b[:, 0]] == c]
        loops = len(np.unique(loop_label[on_boundary.reshape(-1)])) if len(on_boundary) else 0
        euler = vertices - edges + triangles
        out.append({"triangles": triangles, "closed": loops == 0, "boundaries": loops, "genus": (2 - euler - loops) // 2})
    return sorted(out, key=lambda c: -c["triangles"])


def _stable_dt(mesh) -> float:
    from .model import Model
    from .scene import ModelParams
    from .device import resolve_device
    from .stability import estimate_stable_dt

    model = Model.from_mesh(mesh, ModelParams(), resolve_device("cpu"))
    return estimate_stable_dt(model, model.state())


def inspect_mesh(mesh, *, device: str = "cpu") -> MeshReport:
    """The :class:`MeshReport` of a :class:`~cortexwarp.TriangleMesh`."""
    from .repair import default_clearance, intersecting_pairs

    x = mesh.vertices
    e = mesh.topology.edges
    lengths = np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1)
    p = x[mesh.faces]
    area = float(0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).sum())
    pairs = intersecting_pairs(x, mesh.faces, device=device)
    try:
        clearance = default_clearance()(mesh, x)
    except CortexwarpError:
        clearance = 0.0  # outside the rule's range: the run says so itself
    near = len(intersecting_pairs(x, mesh.faces, clearance=clearance, device=device)) - len(pairs) if clearance else 0
    return MeshReport(
        name=mesh.name,
        vertices=mesh.num_vertices,
        triangles=mesh.num_triangles,
        boundary_edges=int(np.count_nonzero(mesh.topology.edge_triangles[:, 1] < 0)),
        components=_components(mesh),
        self_intersections=len(pairs),
        first_pairs=[(int(t), int(u)) for t, u in pairs[:5]],
        near_pairs=near,
        clearance=clearance,
        shortest_edge=float(lengths.min()),
        longest_edge=float(lengths.max()),
        area=area,
        bounds=(tuple(float(v) for v in x.min(axis=0)), tuple(float(v) for v in x.max(axis=0))),
        stable_dt=_stable_dt(mesh),
        notes=list(mesh.notes),
    )


class _Parser(argparse.ArgumentParser):
    """Bad arguments raise CortexwarpError (one line, exit 2) instead of printing the usage."""

    def error(self, message: str):
        raise CortexwarpError(f"check: {message} (see 'cortexwarp check --help')")


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="cortexwarp check",
        description="Report on a surface before a run: size, closed, components and genus, self-intersections, "
        "edges, area, bounding box, the estimated stable dt, and what to do about each problem.",
        epilog="exit status: 0 no problems (or --repair wrote a copy without self-intersections), 1 problems listed, "
        "2 a file that cannot be read as a simulation mesh or a repair that failed",
    )
    parser.add_argument("mesh", metavar="MESH", help="surface file (any format a scene's mesh.source takes)")
    parser.add_argument("--scale", type=float, default=1.0, metavar="S", help="factor on every coordinate, as mesh.scale (default 1)")
    parser.add_argument("--repair", metavar="OUT", help="untangle self-intersections locally and write the mesh to OUT (.gii, .ply, ...)")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``cortexwarp check`` with ``argv``; return the exit status."""
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    try:
        args = _parser().parse_args(argv)
        if not (math.isfinite(args.scale) and args.scale > 0):
            raise CortexwarpError(f"check: --scale must be a positive number, got {args.scale:g}")
        from .mesh import TriangleMesh

        mesh = TriangleMesh.from_file(args.mesh, scale=args.scale)
        report = inspect_mesh(mesh)
        print(report.text())
        if args.repair is None:
            return 1 if report.problems() else 0
        from .repair import repair_self_intersections
        from .surfaces import write_surface

        result = repair_self_intersections(mesh)
        try:
            written = write_surface(args.repair, result.mesh.vertices / args.scale, result.mesh.faces)
        except ValueError as e:
            raise CortexwarpError(f"check: --repair: {e}") from None
        except OSError as e:
            raise CortexwarpError(f"check: --repair: cannot write {args.repair}: {e.strerror or e}") from None
        print(f"repair: {result.summary()}; written to {written}" + (" (in the file's units)" if args.scale != 1 else ""))
        return 0
    except CortexwarpError as e:
        print_error(e)
        return e.exit_code
