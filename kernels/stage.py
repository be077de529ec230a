"""The constraints' part of the explicit step's vertex kernel (``kernels/explicit.py``).

A constraint (``cortexwarp/constraints.py``) may hand the vertex kernel a
per-vertex rule, a :class:`VertexRule`: the kernel then applies it to the
vertex's new position in the same thread, without a launch of its own. The
kernel takes one argument for the whole stage, of the ``wp.struct`` that
:func:`fused_stage` builds for the rules it fuses:

- ``constrained``: (V,) int32, set to 1 for each vertex a constraint moved or
  held since the constraints' reset (the ``constrained_vertices`` measure);
- ``moved``: (V,) int32, 1 for each vertex a constraint moved or held in the
  current step, else 0, written for every vertex where a constraint moves
  vertices after the kernel: the solver refreshes the rest state around these
  once the constraints are done;
- ``rules``: the rules' own arguments, one link per rule in step order (a
  chain of structs: ``data``, the rule's argument, and ``rest``, the next link).

The kernel knows no constraint by name: it calls :attr:`FusedStage.constrain`
(every fused rule's correction, in order) and :attr:`FusedStage.start`
(every fused rule's work at the final position).
"""

import functools
from typing import NamedTuple

import warp as wp


class VertexRule(NamedTuple):
    """What a constraint lets the explicit vertex kernel do for it, one vertex per thread.

    A rule's functions read one argument of type :attr:`data`, the constraint's own (its
    ``rule_arg``). ``w`` is the vertex's world in a batch (0 alone); positions are device
    positions [mm].
    """

    data: object
    """The Warp type of the rule's argument: a ``wp.struct``, or an array of them (one per world)."""
    constrain: wp.Function | None = None
    """``constrain(data, w, start, end, v) -> (end, v, flag)``: a vertex that was at ``start``
    before the step and is at ``end`` with velocity ``v`` after it, corrected; flag 1 if it was
    moved or held, else 0. A function of the vertex's own start and end alone: the kernel
    recomputes a neighbour's final position with it."""
    start: wp.Function | None = None
    """``start(data, i, w, start, end)``: work of vertex ``i`` at its final position ``end``
    once every fused rule has corrected it (flags and counters the constraint's ``apply`` reads)."""
    complete: bool = True
    """True if the rule is all the constraint does to the positions: fused, its ``apply`` has
    nothing left to do. False if its ``apply`` still runs after the kernel (and may move vertices)."""


class FusedStage(NamedTuple):
    """The vertex kernel's constraint stage, from :func:`fused_stage`."""

    type: object
    """The ``wp.struct`` the kernel's ``constraints`` argument has."""
    rules: tuple
    """The fused :class:`VertexRule` objects, in step order."""
    constrain: wp.Function | None
    """``constrain(rules, w, start, end, v) -> (end, v, flag)``: every fused correction in
    order (flag: any moved or held); None if no fused rule corrects."""
    start: wp.Function | None
    """``start(rules, i, w, start, end)``: every fused rule's final-position work; None if none has any."""
    marks: bool
    """Whether the kernel writes ``moved`` for every vertex: a constraint moves vertices after
    it, and it and the rest-state refresh read the marks."""
    redo_rest: bool
    """Whether the kernel redoes the plastic rest lengths around the vertices its rules moved:
    nothing moves vertices after it, so no later refresh does."""

    def arg(self, constrained: wp.array | None, moved: wp.array | None, values: tuple = ()):
        """The kernel's argument: the marks arrays and each fused rule's argument (``values``, in step order)."""
        s = self.type()
        if constrained is not None:
            s.constrained = constrained
            s.moved = moved
        if self.rules:
            s.rules = _link_value(self.type.vars["rules"].type, values)
        return s


def _struct(name: str, fields: dict):
    cls = type(name, (), {"__annotations__": fields, "__module__": __name__, "__qualname__": name})
    return wp.struct(cls, module="unique")


def _link_value(link_type, values: tuple):
    link = link_type()
    link.data = values[0]
    if len(values) > 1:
        link.rest = _link_value(link_type.vars["rest"].type, values[1:])
    return link


@functools.cache
def _link(rules: tuple) -> tuple:
    """(struct, constrain, start) of the chain of ``rules``: the first rule's argument and the
    rest's link, and the functions that apply the first rule, then the rest's."""
    head, tail = rules[0], (_link(rules[1:]) if len(rules) > 1 else None)
    fields = {"data": head.data}
    if tail is not None:
        fields["rest"] = tail[0]
    Link = _struct(f"VertexRules{len(rules)}", fields)
    HEAD_CONSTRAIN, HEAD_START = head.constrain, head.start
    TAIL_CONSTRAIN = tail[1] if tail is not None else None
    TAIL_START = tail[2] if tail is not None else None

    constrain = None
    if HEAD_CONSTRAIN is not None or TAIL_CONSTRAIN is not None:

        @wp.func
        def constrain(s: Link, w: int, start: wp.vec3, end: wp.vec3, v: wp.vec3):
            p = end
            vel = v
            flag = int(0)
            if wp.static(HEAD_CONSTRAIN is not None):
                p, vel, flag = wp.static(HEAD_CONSTRAIN)(s.data, w, start, p, vel)
            if wp.static(TAIL_CONSTRAIN is not None):
                p, vel, more = wp.static(TAIL_CONSTRAIN)(s.rest, w, start, p, vel)
                flag = flag | more
            return p, vel, flag

    start = None
    if HEAD_START is not None or TAIL_START is not None:

        @wp.func
        def start(s: Link, i: int, w: int, x_start: wp.vec3, x_end: wp.vec3):
            if wp.static(HEAD_START is not None):
                wp.static(HEAD_START)(s.data, i, w, x_start, x_end)
            if wp.static(TAIL_START is not None):
                wp.static(TAIL_START)(s.rest, i, w, x_start, x_end)

    return Link, constrain, start


@functools.cache
def fused_stage(rules: tuple = (), *, marks: bool = False, redo_rest: bool = False) -> FusedStage:
    """The stage of a vertex kernel that fuses ``rules`` (:class:`VertexRule`, in step order);
    ``marks`` and ``redo_rest`` as in :class:`FusedStage`. No rules and no marks: a step
    without constraints, whose argument is never read."""
    fields = {"constrained": wp.array(dtype=wp.int32), "moved": wp.array(dtype=wp.int32)}
    constrain = start = None
    if rules:
        link, constrain, start = _link(tuple(rules))
        fields["rules"] = link
    name = f"FusedConstraints{len(rules)}"
    return FusedStage(_struct(name, fields), tuple(rules), constrain, start, bool(marks), bool(redo_rest) and constrain is not None)
